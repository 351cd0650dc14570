"""Export in the GKNet release's Cornell layout (its ``cornell`` dataset), and read it back.

What the release's Cornell loader reads (ivalab/GraspKpNet at 95221f2: ``gknet/datasets/dataset/
cornell.py`` class ``CORNELL`` and ``gknet/datasets/sample/dbmctdet_cornell.py`` class
``DbMCTDet_CornellDataset``), and what this export writes there::

    DIR/Cornell/rgd_5_5_5_corner_p_full/data/ImageSets/{train,val,test}.txt   one image name a line
    DIR/Cornell/rgd_5_5_5_corner_p_full/data/Images/<name>.png               RG-D image
    DIR/Cornell/rgd_5_5_5_corner_p_full/data/Annotations/<name>.txt          one grasp a line

The release is run with ``--dataset_dir DIR`` (``opts.py``: ``opt.data_dir = opt.dataset_dir``;
``cornell.py`` lines 187-194 join ``Cornell/rgd_5_5_5_corner_p_full/data``, ``Images``,
``Annotations`` and ``ImageSets/<split>.txt``).

- Split files (``cornell.py`` ``readimageset``, lines 199-212): each line, up to its ``\\n``, is
  an image name; LF endings (a CR would stay in the name). The name is the sample key: the
  loader opens ``Images/<name>.png`` and ``Annotations/<name>.txt`` (``dbmctdet_cornell.py``
  lines 59-61) and skips the names of its ``zero_anno_list``, which all end in
  ``_rgd_preprocessed_<n>`` (the release's augmented crops), never a store key such as
  ``pcd0100``. The split is our object-wise :func:`gkdata.splits.split_of`, as gknet trains;
  all three files are written (empty for a split without samples). The release itself opens
  ``train`` and ``test`` only (its ``scripts/train.py`` validates on ``test``).
- Images: what ``cv2.imread`` gives its loader (line 79), as the gknet-coco export writes them
  (:func:`gkdata.export.gknet_coco.rgd_png_array`): 3-channel 8-bit PNGs, red and green the
  image's, blue the depth by gknet's RG-D rule (:mod:`gkdata.rgd`; invalid and no depth 255), at
  the store's size (``--size`` letterboxes). Its training loader letterboxes any size into 256
  (lines 82-108). Its ``scripts/test.py`` instead stretches every image to 256 x 256 and its
  ``run_eval_db_middle`` (``cornell.py`` lines 221-239) multiplies every annotation value, the
  angle included, by 256 / 227: that evaluation is right only for 227 x 227 images
  (``--size 227``), and its angles are off by that factor whatever we write.
- Annotation lines (``dbmctdet_cornell.py`` lines 63-76: ``int`` then five ``float``, read until
  the first empty line): ``cls xmin ymin xmax ymax angle``, LF endings, one line per positive
  grasp (this layout has no negatives), written distinct positions first as gknet-coco does
  (:func:`gkdata.export.gknet_coco.distinct_first`). The loader (lines 24-50, 136-153) takes the
  unrotated box ``[xmin, xmax] x [ymin, ymax]``, turns its corners about the box centre by
  ``T = [[cos a, sin a], [-sin a, cos a]]`` ("counter-clockwise +", y down), and puts ``lm`` at
  the middle of its left side, ``rm`` of its right side, the centre at the box centre. So for
  our grasp ``(cx, cy, w, h, theta)`` (CONVENTIONS.md: theta clockwise-positive on screen):

  * ``xmin, xmax = cx -/+ w / 2`` (the opening along x), ``ymin, ymax = cy -/+ h / 2`` (the jaw
    size along y), each the shortest decimal of the float64 value (exact round trip);
  * ``angle = -theta`` radians (counter-clockwise-positive), in ``(-pi/2, pi/2]``: then the
    loader's ``lm = c - w/2 (cos a, -sin a) = c - w/2 (cos theta, sin theta)``, ours;
  * ``cls = 18 - c`` for our class ``c = round((theta + pi/2) 18 / pi) mod 18`` (1 .. 18): the
    loader uses channel ``cat_ids[cls] = cls - 1`` (``cornell.py`` lines 165-167, ``_valid_ids``
    1 .. 18; a 0 would be a KeyError), and the release's decoder takes channel ``j`` as
    ``10 (j + 1) - 90`` degrees counter-clockwise (``gknet/utils/post_process.py`` lines 98-108),
    i.e. ``10 c - 90`` degrees ours for ``j = 17 - c`` (as :mod:`gknet.models.release_import`).

The loader keeps at most 32 annotations per image (``max_objs``, ``cornell.py`` line 163): the
report counts the images with more. The text files' grammar is this docstring (they are not
JSON); the report is ``schemas/export-report.schema.json``.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gkdata.export.gknet_coco import distinct_first, rgd_png_array
from gkdata.export.writer import ExportError, safe_name
from gkdata.geometry import angle_to_class, normalize_angle
from gkdata.sample import Sample
from gkdata.splits import SPLITS

__all__ = [
    "DATA_DIR",
    "MAX_OBJS",
    "NUM_CLASSES",
    "CornellReleaseImage",
    "GknetCornellWriter",
    "annotation_lines",
    "parse_annotation_lines",
    "read_gknet_cornell",
    "release_class_of",
]

NUM_CLASSES = 18  #: the release's CORNELL.num_classes
MAX_OBJS = 32  #: annotations per image its loader takes
#: the data folder under --dataset_dir that the release's CORNELL class reads
DATA_DIR = "Cornell/rgd_5_5_5_corner_p_full/data"
#: the largest annotation or split file read_gknet_cornell reads
TEXT_CAP = 64 << 20


def release_class_of(theta: np.ndarray) -> np.ndarray:
    """The release's Cornell class (1 .. 18, the first field of a line) of our angles (radians):
    ``18 - c`` for our class ``c`` (module docstring)."""
    c = np.asarray(angle_to_class(np.asarray(theta, np.float32), NUM_CLASSES), np.int64)
    return NUM_CLASSES - c


def annotation_lines(grasps: np.ndarray | None) -> str:
    """The ``Annotations/<name>.txt`` text of (N, 5) grasps, in the order given: one
    ``cls xmin ymin xmax ymax angle`` line each, LF endings (module docstring)."""
    if grasps is None or len(grasps) == 0:
        return ""
    g = np.asarray(grasps, np.float32).reshape(-1, 5)
    classes = release_class_of(g[:, 4])
    lines = []
    for (cx, cy, w, h, theta), k in zip(g.astype(np.float64).tolist(), classes.tolist()):
        angle = -theta if theta != 0 else 0.0  # no "-0.0" in the file
        lines.append(f"{int(k)} {cx - w / 2!r} {cy - h / 2!r} {cx + w / 2!r} {cy + h / 2!r} {angle!r}\n")
    return "".join(lines)


def parse_annotation_lines(text: str, *, file: str = "<text>") -> tuple[np.ndarray, np.ndarray]:
    """Grasps (N, 5) float32 and release classes (N,) int64 of an annotation file's text, read
    as the release's loader reads it (``int`` then five ``float`` per line, up to the first empty
    line) and turned back into our convention: ``cx = (xmin + xmax) / 2``, ``w = xmax - xmin``,
    ``theta = -angle`` folded. ExportError naming the file and line for a line the loader could
    not read."""
    rows, classes = [], []
    for i, raw in enumerate(text.split("\n")):
        f = raw.split()
        if not f:
            break
        try:
            if len(f) < 6:
                raise ValueError(f"{len(f)} fields, 6 expected")
            k = int(f[0])
            xmin, ymin, xmax, ymax, angle = (float(v) for v in f[1:6])
        except ValueError as exc:
            from gkdata.inputs import excerpt

            raise ExportError(
                f"{file}, line {i + 1}: not a release annotation line ({exc}): {excerpt(raw)}"
            ) from None
        classes.append(k)
        rows.append([(xmin + xmax) / 2, (ymin + ymax) / 2, xmax - xmin, ymax - ymin, -angle])
    g = np.asarray(rows, np.float64).reshape(-1, 5).astype(np.float32)
    g[:, 4] = normalize_angle(g[:, 4])
    return g, np.asarray(classes, np.int64)


class GknetCornellWriter:
    """The ``gknet-cornell`` export format (see the module docstring)."""

    name = "gknet-cornell"

    def __init__(self) -> None:
        self.stats: dict[str, Any] = {"grasps": 0, "neg_grasps": 0, "notes": []}
        self._lock = threading.Lock()
        self._names: dict[str, list[str]] = {s: [] for s in SPLITS}
        self._over = 0
        self._empty = 0
        self._no_depth = 0
        self._negatives = 0

    def check(self, key: str, object_id: str | None, split: str) -> None:
        safe_name(key, "key", key)

    def write(self, sample: Sample, split: str, out: Path) -> list[Path]:
        import cv2

        from gkdata.synth.files import write_encoded

        data = out / DATA_DIR
        image = data / "Images" / f"{sample.key}.png"
        ann = data / "Annotations" / f"{sample.key}.txt"
        image.parent.mkdir(parents=True, exist_ok=True)
        ann.parent.mkdir(parents=True, exist_ok=True)
        write_encoded(image, ".png", rgd_png_array(sample), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        g = np.zeros((0, 5), np.float32) if sample.grasps is None else np.asarray(sample.grasps, np.float32)
        g = g[distinct_first(g)[0]] if len(g) else g
        ann.write_bytes(annotation_lines(g).encode())
        with self._lock:
            self._names[split].append(sample.key)
            self.stats["grasps"] += len(g)
            self._over += len(g) > MAX_OBJS
            self._empty += len(g) == 0
            self._no_depth += sample.depth is None
            self._negatives += 0 if sample.neg_grasps is None else len(sample.neg_grasps)
        return [image, ann]

    def finish(self, out: Path, store: Any) -> list[Path]:
        """The split files ``ImageSets/{train,val,test}.txt``, names in store order."""
        order = {k: i for i, k in enumerate(store.keys)}
        folder = out / DATA_DIR / "ImageSets"
        folder.mkdir(parents=True, exist_ok=True)
        written = []
        for split in SPLITS:
            names = sorted(self._names[split], key=order.__getitem__)
            written.append(folder / f"{split}.txt")
            written[-1].write_bytes("".join(f"{n}\n" for n in names).encode())
        notes = self.stats["notes"]
        if self._over:
            notes.append(
                f"{_images(self._over)} more than {MAX_OBJS} grasps; the release's Cornell loader takes "
                f"the first {MAX_OBJS} (distinct grasp positions are written first)"
            )
        if self._empty:
            notes.append(f"{_images(self._empty)} no positive grasp: the annotation file is empty")
        if self._negatives:
            rect = "rectangle is" if self._negatives == 1 else "rectangles are"
            notes.append(f"{self._negatives} negative {rect} not written: this layout holds positives only")
        if self._no_depth:
            notes.append(f"{_images(self._no_depth)} no depth: the blue channel is 255")
        return written


def _images(n: int) -> str:
    return "1 image has" if n == 1 else f"{n} images have"


@dataclass
class CornellReleaseImage:
    """One image of a gknet-cornell export, read back: its split, name (our key), image path,
    grasps (N, 5) float32 in our convention and the release classes (N,) of its lines."""

    split: str
    key: str
    path: Path
    grasps: np.ndarray
    classes: np.ndarray

    def image(self) -> np.ndarray:
        """The (H, W, 3) uint8 array ``cv2.imread`` gives the release's loader (B = depth, G, R)."""
        import cv2

        img = cv2.imread(str(self.path), cv2.IMREAD_COLOR)
        if img is None:
            raise ExportError(f"{self.path}: not a readable image")
        return img


def read_gknet_cornell(root: str | Path) -> Iterator[CornellReleaseImage]:
    """The images of a gknet-cornell export (``DIR``, the release's ``--dataset_dir``), split by
    split in the order of the split files, with their annotation lines parsed back
    (:func:`parse_annotation_lines`). ExportError naming the file for one that cannot be read."""
    from gkdata.inputs import InputError, read_text

    data = Path(root) / DATA_DIR

    def text(path: Path, what: str) -> str:
        try:
            return read_text(path, TEXT_CAP, what=what)
        except InputError as exc:
            raise ExportError(str(exc)) from None

    for split in SPLITS:
        for name in text(data / "ImageSets" / f"{split}.txt", "split file").split("\n"):
            if not name:
                continue
            ann = data / "Annotations" / f"{name}.txt"
            g, classes = parse_annotation_lines(text(ann, "annotation file"), file=str(ann))
            yield CornellReleaseImage(split, name, data / "Images" / f"{name}.png", g, classes)
