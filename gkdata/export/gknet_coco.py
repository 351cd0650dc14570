"""Export in the GKNet release's COCO layout (its ``JAC_COCO_36`` dataset, the AJD), and read it back.

Layout, per split of the store (object-wise, :func:`gkdata.splits.split_of`, the split gknet
trains on; a split with no sample is not written)::

    DIR/<split>/grasps_<split>2018/<key>.png               RG-D images
    DIR/<split>/instances_grasps_<split>2018_filter.json   what the release trains and tests on
    DIR/<split>/instances_grasps_<split>2018.json          the same (the release's --flag_test reads it)

- Images as its loader reads them (``cv2.imread``, then the whitening of its RG-D statistics):
  3-channel 8-bit PNGs whose red and green are the image's and whose blue is the depth, scaled
  per image by gknet's own RG-D rule (:mod:`gkdata.rgd`: robust min-max of the valid depths to
  0 .. 255, near dark; invalid pixels and an image without depth 255).
- One COCO annotation per grasp: ``bbox = [x_min, y_min, w, h, angle_deg]``, the rectangle
  around the grasp's centre before its rotation (``w`` the opening, ``h`` the jaw size) and the
  angle in degrees with our sign (the release's loader turns the box by ``+angle`` in image
  coordinates, y down: the same as CONVENTIONS.md). ``category_id`` = 1 + the release's
  orientation channel ``j``, whose angle its decoder takes as ``5 j - 85`` degrees: for our class
  ``c = round((theta + 90) / 5) mod 36`` that is ``j = (c - 1) mod 36`` (the same 5-degree bins).
- Image entries carry ``gkdata_key`` and ``object_id`` beside COCO's ``id``, ``file_name``,
  ``width``, ``height`` (pycocotools ignores them): :func:`read_gknet_coco` reads the export
  back, keys and object ids included.

The release's loader takes at most 128 annotations per image (``max_objs``) and ignores the rest.
So an image's annotations are written distinct grasp positions first (the first grasp of each
``(cx, cy, opening, theta)``, in stored order), then the jaw-size variants that repeat one
(Jacquard lists them one after another; :func:`distinct_first`): under the cap the loader sees
as many distinct positions as fit. The report counts the images over the cap and how many of
their distinct positions fit in it.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gkdata.export.writer import REPORT_VERSION, ExportError, safe_name
from gkdata.geometry import angle_to_class, normalize_angle
from gkdata.rgd import DepthOptions, depth_to_uint8
from gkdata.sample import Sample

__all__ = [
    "NUM_CLASSES",
    "GknetCocoWriter",
    "CocoImage",
    "category_of",
    "depth_to_blue",
    "distinct_first",
    "read_gknet_coco",
    "rgd_png_array",
]

NUM_CLASSES = 36  #: the release's JAC_COCO_36
MAX_OBJS = 128  #: annotations per image its loader takes
#: the largest annotation file read_gknet_coco reads: the AJD's ~1.1 million grasps are ~170 MB
#: of COCO JSON in one split, more than the generic JSON cap
ANNOTATION_CAP = 1 << 30


def category_of(theta: np.ndarray) -> np.ndarray:
    """COCO ``category_id`` (1 .. 36) of grasp angles (radians), as the release's channels are."""
    c = np.asarray(angle_to_class(np.asarray(theta, np.float32), NUM_CLASSES), np.int64)
    return (c - 1) % NUM_CLASSES + 1


def depth_to_blue(depth: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) uint8 blue channel by gknet's RG-D rule (:func:`gkdata.rgd.depth_to_uint8`, default
    options: robust min-max, near dark); invalid pixels, and every pixel of an image without
    depth, 255."""
    if depth is None:
        return np.full(shape, 255, np.uint8)
    return depth_to_uint8(np.asarray(depth, np.float32), DepthOptions())


def rgd_png_array(sample: Sample) -> np.ndarray:
    """The (H, W, 3) uint8 array ``cv2.imwrite`` gets (B, G, R order): depth as blue, G, R."""
    rgb = sample.rgb
    if rgb is None:
        raise ExportError(f"sample {sample.key!r}: no RGB image to export")
    blue = depth_to_blue(sample.depth, rgb.shape[:2])
    return np.ascontiguousarray(np.dstack([blue, rgb[:, :, 1], rgb[:, :, 0]]))


def distinct_first(grasps: np.ndarray) -> tuple[np.ndarray, int]:
    """The order in which (N, 5) grasps are written, and how many distinct positions they hold: the
    first grasp of each distinct ``(cx, cy, w, theta)`` (float32, exact) in stored order, then every
    grasp that repeats one of them with another jaw size ``h``, in stored order.

    Returns:
        ``(order, distinct)``: (N,) int64 indices into ``grasps``; the number of distinct positions
        (the first ``distinct`` of ``order``).
    """
    g = np.ascontiguousarray(np.asarray(grasps, np.float32).reshape(-1, 5)[:, [0, 1, 2, 4]])
    seen: set[bytes] = set()
    first, rest = [], []
    for i, row in enumerate(g):
        k = row.tobytes()
        (rest if k in seen else first).append(i)
        seen.add(k)
    return np.asarray(first + rest, np.int64), len(first)


def _annotations(grasps: np.ndarray | None) -> list[dict[str, Any]]:
    """COCO annotations (without ids) of (N, 5) grasps, distinct positions first (:func:`distinct_first`)."""
    if grasps is None or len(grasps) == 0:
        return []
    g = np.asarray(grasps, np.float32).reshape(-1, 5)
    g = g[distinct_first(g)[0]]
    cats = category_of(g[:, 4])
    out = []
    for (cx, cy, w, h, theta), cat in zip(g.astype(np.float64), cats):
        out.append(
            {
                "category_id": int(cat),
                "bbox": [cx - w / 2, cy - h / 2, w, h, math.degrees(theta)],
                "area": w * h,
                "iscrowd": 0,
            }
        )
    return out


class GknetCocoWriter:
    """The ``gknet-coco`` export format (see the module docstring)."""

    name = "gknet-coco"

    def __init__(self) -> None:
        self.stats: dict[str, Any] = {"grasps": 0, "neg_grasps": 0, "notes": []}
        self._lock = threading.Lock()
        self._images: dict[str, list[tuple[dict[str, Any], list[dict[str, Any]]]]] = {}
        self._over = 0
        self._over_distinct = 0  # distinct positions in the images over MAX_OBJS
        self._over_fit = 0  # of them, those within the first MAX_OBJS annotations
        self._no_depth = 0

    def check(self, key: str, object_id: str | None, split: str) -> None:
        safe_name(key, "key", key)

    def write(self, sample: Sample, split: str, out: Path) -> list[Path]:
        import cv2

        from gkdata.synth.files import write_encoded

        folder = out / split / f"grasps_{split}2018"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{sample.key}.png"
        arr = rgd_png_array(sample)
        write_encoded(path, ".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        image = {
            "file_name": path.name,
            "width": int(arr.shape[1]),
            "height": int(arr.shape[0]),
            "gkdata_key": sample.key,
            "object_id": sample.object_id,
        }
        anns = _annotations(sample.grasps)
        with self._lock:
            self._images.setdefault(split, []).append((image, anns))
            self.stats["grasps"] += len(anns)
            if len(anns) > MAX_OBJS:
                distinct = distinct_first(sample.grasps)[1]  # type: ignore[arg-type]  (not None: anns)
                self._over += 1
                self._over_distinct += distinct
                self._over_fit += min(distinct, MAX_OBJS)
            self._no_depth += sample.depth is None
        return [path]

    def finish(self, out: Path, store: Any) -> list[Path]:
        """The two json files of each split, images and annotations in store order."""
        from gkdata.outputs import dumps

        order = {k: i for i, k in enumerate(store.keys)}
        written = []
        for split, entries in sorted(self._images.items()):
            entries.sort(key=lambda e: order[e[0]["gkdata_key"]])
            doc = _coco_document(split, entries)
            text = dumps(doc)
            for name in (f"instances_grasps_{split}2018_filter.json", f"instances_grasps_{split}2018.json"):
                written.append(out / split / name)
                written[-1].write_text(text)
        if self._over:
            self.stats["notes"].append(
                f"{self._over} images have more than {MAX_OBJS} grasps; the release's loader takes the first "
                f"{MAX_OBJS}: distinct grasp positions are written first (jaw-size variants after), so "
                f"{self._over_fit} of the {self._over_distinct} distinct positions in those images fit"
            )
        if self._no_depth:
            self.stats["notes"].append(f"{self._no_depth} images have no depth: their blue channel is 255")
        return written


def _coco_document(split: str, entries: list[tuple[dict[str, Any], list[dict[str, Any]]]]) -> dict[str, Any]:
    images, annotations = [], []
    for i, (image, anns) in enumerate(entries, start=1):
        images.append({"id": i, **image})
        for a in anns:
            annotations.append({"id": len(annotations) + 1, "image_id": i, **a})
    return {
        "info": {
            "description": f"gkdata export, split {split}, in the GKNet release's COCO layout",
            "format": "gknet-coco",
            "version": REPORT_VERSION,
        },
        "images": images,
        "annotations": annotations,
        "categories": [
            {"id": k, "name": f"orient{k:02d}", "supercategory": "grasp"} for k in range(1, NUM_CLASSES + 1)
        ],
    }


@dataclass
class CocoImage:
    """One image of a gknet-coco export, read back: its split, key, object id, the RG-D array as
    ``cv2.imread`` gives it (B = depth, G, R) and its grasps (N, 5) float32."""

    split: str
    key: str
    object_id: str | None
    path: Path
    grasps: np.ndarray

    def image(self) -> np.ndarray:
        import cv2

        img = cv2.imread(str(self.path), cv2.IMREAD_COLOR)
        if img is None:
            raise ExportError(f"{self.path}: not a readable image")
        return img


def read_gknet_coco(root: str | Path) -> Iterator[CocoImage]:
    """The images of a gknet-coco export (``DIR``), split by split, with their grasps parsed back
    from the ``_filter.json`` annotations (``cx = x_min + w / 2``, ``cy = y_min + h / 2``, theta
    = radians(angle), folded). ExportError naming the file and field for a malformed document."""
    from gkdata.inputs import InputError, excerpt, read_json

    root = Path(root)
    splits = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    for split in splits:
        ann_path = root / split / f"instances_grasps_{split}2018_filter.json"
        try:
            doc = read_json(ann_path, ANNOTATION_CAP, what="gknet-coco annotation file")
            by_image: dict[int, list[list[float]]] = {}
            for a in doc["annotations"]:
                by_image.setdefault(int(a["image_id"]), []).append([float(v) for v in a["bbox"]])
            images = doc["images"]
        except InputError as exc:  # over the cap, not a file, not JSON: the reader's message
            raise ExportError(str(exc)) from None
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ExportError(
                f"{ann_path}: not a gknet-coco annotation file ({type(exc).__name__}: {excerpt(str(exc))})"
            ) from None
        for im in images:
            boxes = np.asarray(by_image.get(int(im["id"]), []), np.float64).reshape(-1, 5)
            g = np.empty((len(boxes), 5), np.float64)
            g[:, 0] = boxes[:, 0] + boxes[:, 2] / 2
            g[:, 1] = boxes[:, 1] + boxes[:, 3] / 2
            g[:, 2:4] = boxes[:, 2:4]
            g[:, 4] = np.radians(boxes[:, 4])
            g32 = g.astype(np.float32)
            g32[:, 4] = normalize_angle(g32[:, 4])
            yield CocoImage(
                split,
                str(im.get("gkdata_key", Path(im["file_name"]).stem)),
                im.get("object_id"),
                root / split / f"grasps_{split}2018" / im["file_name"],
                g32,
            )
