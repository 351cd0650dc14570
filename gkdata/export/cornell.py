"""Export as the Cornell grasping dataset: ``DIR/<NN>/pcdNNNN{r.png, cpos.txt, cneg.txt, d.tiff}``
(``NN`` = the frame number's hundreds, as the download's folders ``01`` .. ``10``), plus ``z.txt``
when the samples have object ids, ``backgroundMapping.txt`` and ``backgrounds/pcdbNNNNr.png``
when the store has background frames.

- ``r.png``: 640x480 RGB, libpng with the Sub filter as every real frame.
- ``cpos.txt`` / ``cneg.txt``: 4 lines ``x y`` per rectangle, CRLF endings, the corners p0..p3 of
  CONVENTIONS.md (edge p0 -> p1 the opening direction), each coordinate the shortest decimal that
  reads back as the float32 corner; an empty ``cneg.txt`` for a frame without negatives.
- ``d.tiff``: the depth as GG-CNN's preprocessing writes it (float32 metres, the Euclidean range
  of the point); an invalid pixel (NaN in the store) is written 0, which the reader (and GG-CNN
  before its inpainting) take as no depth. No ``pcdNNNN.txt`` point cloud is written: the store
  keeps the range image, not the points.
- ``z.txt``: Cornell's object table, one line per positive rectangle (at least one per frame):
  ``NNNN <object id> object <background number or -1>``.
- ``backgroundMapping.txt``: ``pcdNNNNr.png pcdbNNNNr.png`` per frame that names a background.
"""

from __future__ import annotations

import re
import threading
from pathlib import Path
from typing import Any

import numpy as np

from gkdata.export.writer import ExportError, float_text, safe_name
from gkdata.geometry import grasps_to_corners
from gkdata.sample import Sample

__all__ = ["CornellWriter", "rectangles_text"]

_KEY = re.compile(r"^pcd(\d{4})$")
_BACKGROUND = re.compile(r"^pcdb(\d{4})$")
CORNELL_SIZE = (480, 640)


def rectangles_text(grasps: np.ndarray | None) -> str:
    """The ``cpos.txt`` / ``cneg.txt`` text of (N, 5) grasps: 4 corner lines ``x y`` each."""
    if grasps is None or len(grasps) == 0:
        return ""
    corners = grasps_to_corners(np.asarray(grasps, np.float32).reshape(-1, 5))
    return "".join(f"{float_text(x)} {float_text(y)}\r\n" for x, y in corners.reshape(-1, 2))


class CornellWriter:
    """The ``cornell`` export format (see the module docstring)."""

    name = "cornell"

    def __init__(self, size: int | None = None) -> None:
        if size is not None:
            raise ExportError("--size does not apply to a Cornell export: Cornell frames are 640x480")
        self.stats: dict[str, Any] = {"grasps": 0, "neg_grasps": 0, "notes": []}
        self._lock = threading.Lock()
        #: frame number -> (object id, background, positive rectangles), for z.txt and the mapping
        self._frames: dict[int, tuple[str | None, str | None, int]] = {}

    def check(self, key: str, object_id: str | None, split: str) -> None:
        if _KEY.match(key) is None:
            raise ExportError(
                f"sample {key!r}: a Cornell export needs Cornell keys 'pcdNNNN' (a Cornell store)"
            )
        if object_id is not None:
            safe_name(object_id, "object id", key)

    def write(self, sample: Sample, split: str, out: Path) -> list[Path]:
        from gkdata.synth.files import write_png, write_tiff

        n = int(_KEY.match(sample.key).group(1))  # type: ignore[union-attr]  (checked before)
        if sample.rgb is None or sample.rgb.shape[:2] != CORNELL_SIZE:
            got = "none" if sample.rgb is None else f"{sample.rgb.shape[1]}x{sample.rgb.shape[0]}"
            raise ExportError(f"sample {sample.key!r}: Cornell frames are 640x480 RGB, this one is {got}")
        folder = out / f"{n // 100:02d}"
        folder.mkdir(exist_ok=True)
        stem = folder / sample.key
        written = [Path(f"{stem}r.png"), Path(f"{stem}cpos.txt"), Path(f"{stem}cneg.txt")]
        write_png(written[0], sample.rgb, cornell=True)
        written[1].write_bytes(rectangles_text(sample.grasps).encode())
        written[2].write_bytes(rectangles_text(sample.neg_grasps).encode())
        if sample.depth is not None:
            written.append(Path(f"{stem}d.tiff"))
            depth = np.where(np.isfinite(sample.depth), sample.depth, np.float32(0)).astype(np.float32)
            write_tiff(written[-1], depth)
        n_pos = 0 if sample.grasps is None else len(sample.grasps)
        with self._lock:
            self.stats["grasps"] += n_pos
            self.stats["neg_grasps"] += 0 if sample.neg_grasps is None else len(sample.neg_grasps)
            self._frames[n] = (sample.object_id, sample.background, n_pos)
        return written

    def finish(self, out: Path, store: Any) -> list[Path]:
        """z.txt, backgroundMapping.txt and the background frames."""
        from gkdata.synth.files import write_png

        written = []
        frames = sorted(self._frames.items())
        if any(obj is not None for _, (obj, _, _) in frames):
            lines = []
            for n, (obj, bg, n_pos) in frames:
                if obj is None:
                    continue
                m = _BACKGROUND.match(bg or "")
                lines += [f"{n:04d} {obj} object {int(m.group(1)) if m else -1}\r\n"] * max(1, n_pos)
            written.append(out / "z.txt")
            written[-1].write_text("".join(lines), newline="")
            missing = sum(1 for _, (obj, _, _) in frames if obj is None)
            if missing:
                self.stats["notes"].append(f"{missing} frames have no object id and are not in z.txt")
        mapping = [f"pcd{n:04d}r.png {bg}r.png\r\n" for n, (_, bg, _) in frames if bg is not None]
        if mapping:
            written.append(out / "backgroundMapping.txt")
            written[-1].write_text("".join(mapping), newline="")
        names = store.background_names
        if names:
            (out / "backgrounds").mkdir()
            for name in names:
                safe_name(name, "background name", name)
                written.append(out / "backgrounds" / f"{name}r.png")
                write_png(written[-1], store.background(name), cornell=True)
        return written
