"""Export as the Jacquard dataset: ``DIR/<object>/<n>_<object>_{RGB.png, perfect_depth.tiff,
stereo_depth.tiff, mask.png, grasps.txt}``, one folder level, encoded as the real files are.

- ``RGB.png`` and ``mask.png`` (0 background / 255 object) as libpng writes them at the real
  files' filters; depths as float32 metres in LZW TIFFs without a predictor; an invalid depth
  (NaN in the store) is written ``-1``, the stereo depth's own marker (the reader maps any value
  <= 0 back to NaN).
- ``grasps.txt``: one line per grasp, ``x;y;theta_deg;opening;jaw`` with CRLF endings, Jacquard's
  own convention and sign (image y down, opening axis ``(cos theta, sin theta)``: a positive theta
  turns clockwise on screen, CONVENTIONS.md). Every number is the shortest decimal that reads back
  as the stored float32 (theta: of the float32 degrees), so a store ingested from Jacquard files
  writes its lines back as they were read.

Keys must be Jacquard's ``<n>_<object-id>`` whose object part is the sample's object id (a
Jacquard or AJD store); anything else is refused before a file is written.
"""

from __future__ import annotations

import re
import threading
from pathlib import Path
from typing import Any

import numpy as np

from gkdata.export.writer import ExportError, float_text
from gkdata.geometry import normalize_angle
from gkdata.sample import Sample

__all__ = ["JacquardWriter", "grasps_text", "degrees_texts"]

_KEY = re.compile(r"^(\d+)_([0-9A-Za-z]+)$")


def degrees_texts(theta: np.ndarray) -> list[str]:
    """For each angle (float32 radians), the shortest decimal of its degrees that the reader turns
    back into that angle exactly (radians in float64, cast to float32, folded, as
    :func:`gkdata.readers.jacquard.parse_jacquard_grasps` does): ``-52.5`` for a grasp read from
    ``-52.5``."""
    theta = np.asarray(theta, np.float32).reshape(-1)
    deg = np.degrees(theta.astype(np.float64))
    out = [""] * len(theta)
    todo = np.arange(len(theta))
    for digits in range(1, 18):
        if not len(todo):
            break
        texts = [
            np.format_float_positional(d, precision=digits, unique=False, fractional=False, trim="-")
            for d in deg[todo]
        ]
        back = normalize_angle(np.radians(np.asarray(texts, np.float64)).astype(np.float32))
        hit = back == theta[todo]
        for i, t in zip(todo[hit], np.asarray(texts, object)[hit]):
            out[i] = t
        todo = todo[~hit]
    for i in todo:  # pragma: no cover - 17 significant digits always read back
        out[i] = repr(float(deg[i]))
    return out


def grasps_text(grasps: np.ndarray) -> str:
    """The ``_grasps.txt`` text of (N, 5) grasps ``(cx, cy, w, h, theta)``, CRLF line endings."""
    g = np.asarray(grasps, np.float32).reshape(-1, 5)
    degrees = degrees_texts(g[:, 4])
    return "".join(
        f"{float_text(cx)};{float_text(cy)};{d};{float_text(w)};{float_text(h)}\r\n"
        for (cx, cy, w, h, _), d in zip(g, degrees)
    )


def _depth_file(depth: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(depth), depth, np.float32(-1.0)).astype(np.float32)


class JacquardWriter:
    """The ``jacquard`` export format (see the module docstring)."""

    name = "jacquard"

    def __init__(self) -> None:
        self.stats: dict[str, Any] = {"grasps": 0, "neg_grasps": 0, "notes": []}
        self._lock = threading.Lock()

    def check(self, key: str, object_id: str | None, split: str) -> None:
        m = _KEY.match(key)
        if m is None:
            raise ExportError(
                f"sample {key!r}: a Jacquard export needs Jacquard keys '<n>_<object-id>' "
                "(a Jacquard or AJD store)"
            )
        if object_id is not None and m.group(2) != object_id:
            raise ExportError(
                f"sample {key!r}: its key names object {m.group(2)!r} but its object id is {object_id!r}; "
                "Jacquard files carry the object in the file name"
            )

    def write(self, sample: Sample, split: str, out: Path) -> list[Path]:
        from gkdata.synth.files import write_png, write_tiff

        obj = _KEY.match(sample.key).group(2)  # type: ignore[union-attr]  (checked before)
        folder = out / obj
        folder.mkdir(exist_ok=True)
        stem = folder / sample.key
        written = []
        if sample.rgb is None:
            raise ExportError(f"sample {sample.key!r}: no RGB image to export")
        write_png(Path(f"{stem}_RGB.png"), sample.rgb)
        written.append(Path(f"{stem}_RGB.png"))
        for arr, suffix in ((sample.depth, "perfect_depth"), (sample.stereo_depth, "stereo_depth")):
            if arr is not None:
                write_tiff(Path(f"{stem}_{suffix}.tiff"), _depth_file(arr))
                written.append(Path(f"{stem}_{suffix}.tiff"))
        if sample.mask is not None:
            write_png(Path(f"{stem}_mask.png"), np.where(sample.mask > 0, 255, 0).astype(np.uint8))
            written.append(Path(f"{stem}_mask.png"))
        grasps = sample.grasps if sample.grasps is not None else np.zeros((0, 5), np.float32)
        Path(f"{stem}_grasps.txt").write_bytes(grasps_text(grasps).encode())
        written.append(Path(f"{stem}_grasps.txt"))
        with self._lock:
            self.stats["grasps"] += len(grasps)
        return written

    def finish(self, out: Path, store: Any) -> list[Path]:
        return []
