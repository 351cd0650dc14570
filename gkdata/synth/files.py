"""Encoding of the image files (PNG, depth TIFF) as the real datasets encode them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

# "format" writes what the real files hold (their headers read with tests/test_synth.py's checks):
# - Jacquard PNGs: libpng's adaptive row filters, as the real files have them. Writing without
#   filters is ~3x faster on these scenes, but the files then also decode ~1.5x faster than real
#   ones, which flatters any loader that re-decodes them (bench_feed's GG-CNN-style baseline went
#   from 45 to 70 samples/s): so only "none" (stored) skips them. The real files are deflated at
#   a high zlib level (header FLEVEL 3); level 1 gives the same pixels and filter choice, files
#   ~1.8x bigger, 3x faster to write (5.2 against 15.4 ms for a 512 px image at level 9).
# - Cornell PNGs: the Sub filter on every row, at the fastest level, as every real Cornell frame
#   and background.
# - Jacquard depth TIFFs: LZW without a predictor, as the real files (OpenCV's default for float
#   LZW is the floating-point predictor: other bytes, and 1.3x the time to write).
# "none" writes stored PNGs and uncompressed TIFFs (any reader takes both).
_PNG_PARAMS = {
    "format": [cv2.IMWRITE_PNG_COMPRESSION, 1],
    "none": [cv2.IMWRITE_PNG_COMPRESSION, 0, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE],
}
_CORNELL_PNG_PARAMS = {
    "format": [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB],
    "none": _PNG_PARAMS["none"],
}
_TIFF_PARAMS = {
    "format": [
        cv2.IMWRITE_TIFF_COMPRESSION,
        cv2.IMWRITE_TIFF_COMPRESSION_LZW,
        cv2.IMWRITE_TIFF_PREDICTOR,
        cv2.IMWRITE_TIFF_PREDICTOR_NONE,
    ],
    "none": [cv2.IMWRITE_TIFF_COMPRESSION, cv2.IMWRITE_TIFF_COMPRESSION_NONE],
}


class SynthWriteError(OSError):
    """A file of the synthetic tree that could not be written (a full disk, a file size limit, a
    read-only folder), as :func:`gkdata.synth.synth_dataset` reports it: ``path`` is the file as
    the user named the output (never the hidden ``.NAME.partial-...`` sibling it was being written
    into), ``reason`` the OS's words. (The writers here raise plain OSError with errno, reason and
    filename: the exporters word their own message from those.)"""

    kind = "write"

    def __init__(self, path: str | Path, reason: str) -> None:
        super().__init__(f"{path}: cannot write the file ({reason})")
        self.path, self.reason = str(path), reason

    def __reduce__(self) -> tuple[Any, ...]:  # rebuilt from (path, reason) in the parent of a worker
        return (type(self), (self.path, self.reason))


def write_bytes(path: Path, data: bytes | memoryview) -> None:
    """``data`` written to ``path``; a failed open or write raises OSError with the OS's errno and
    reason and ``path`` as its filename (a write that runs out of space names no file by itself)."""
    try:
        with open(path, "wb") as f:
            f.write(data)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None


def write_encoded(path: Path, ext: str, arr: np.ndarray, params: list[int]) -> None:
    """``arr`` encoded by OpenCV as ``ext`` (``.png``, ``.tiff``) in memory, then written to
    ``path`` by Python: the same bytes ``cv2.imwrite`` writes, but a write that fails (a full disk,
    a file size limit) raises OSError with the OS's reason and the file's name instead of libpng
    or libtiff printing ``Write Error`` on the terminal (an encoder writing into memory has no
    write to fail; OpenCV's own exception text, if it raises, ends our message)."""
    try:
        ok, buf = cv2.imencode(ext, arr, params)
    except cv2.error as exc:
        said = str(exc).strip().splitlines()[-1] if str(exc).strip() else "encoder error"
        raise OSError(f"{path}: could not encode the image ({said})") from None
    if not ok:
        raise OSError(f"{path}: could not encode the image")
    write_bytes(path, buf.data)


def write_png(path: Path, img: np.ndarray, compression: str = "format", *, cornell: bool = False) -> None:
    """An RGB (H, W, 3) or single-channel (H, W) uint8 image as PNG (:func:`write_encoded`)."""
    arr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
    write_encoded(path, ".png", arr, (_CORNELL_PNG_PARAMS if cornell else _PNG_PARAMS)[compression])


def write_tiff(path: Path, depth: np.ndarray, compression: str = "format") -> None:
    """A float32 (H, W) depth in metres as TIFF (:func:`write_encoded`)."""
    write_encoded(path, ".tiff", np.ascontiguousarray(depth, np.float32), _TIFF_PARAMS[compression])
