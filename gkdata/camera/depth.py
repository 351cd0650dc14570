"""Depth files -> float32 metres, with the units in one place (numpy + OpenCV only).

What a depth file's numbers mean (``--depth-scale`` of ``gknet pick`` / ``gknet predict`` is the
``scale`` here):

* **integer** values (a 16-bit PNG, a ``uint16`` / ``int32`` ``.npy``: what RGB-D cameras write)
  are **millimetres** unless ``scale`` says otherwise (metres per stored unit: 0.001 for mm,
  0.0001 for a sensor that stores tenths of a millimetre);
* **floating** values (a float TIFF / EXR as Jacquard and GG-CNN's Cornell ``d.tiff``, a float
  ``.npy``) are **metres** unless ``scale`` says otherwise.

Non-positive and non-finite values are invalid (NaN). The depth then has to be plausible for a
table-top camera: the 1st and 99th percentiles of its valid values must lie within
:data:`PLAUSIBLE_RANGE_M` (0.05 to 20 m), else :class:`DepthScaleError` gives the numbers (a
millimetre image read as metres puts a table 1,475 m away; percentiles, so that a few stray
pixels of a real sensor do not refuse it).

Reading: the bytes come through :func:`gkdata.inputs.read_capped` (regular files and pipes only,
at most :data:`DEPTH_MAX_BYTES`); a ``.npy`` is parsed from its header first (a 2-D array of
integers or floats, no pickles, at most :data:`MAX_DEPTH_PIXELS` pixels, as many bytes as the
header announces); an image's header size is checked before it is decoded (``cv2.imdecode``).
"""

from __future__ import annotations

import io
import math
import os
from typing import NamedTuple

import cv2
import numpy as np

from gkdata.inputs import InputError, excerpt, read_capped

__all__ = [
    "DEPTH_MAX_BYTES",
    "INTEGER_SCALE",
    "MAX_DEPTH_PIXELS",
    "PLAUSIBLE_RANGE_M",
    "DepthFileError",
    "DepthImage",
    "DepthScaleError",
    "check_depth_range",
    "read_depth",
]

#: the cap on a depth file's size, bytes (a 1280 x 720 float32 depth is 3.7 MB)
DEPTH_MAX_BYTES = 256 * 2**20
#: depths announcing more pixels than this are refused before decoding
MAX_DEPTH_PIXELS = 50_000_000
#: metres per unit of an integer depth when no scale is given (millimetres)
INTEGER_SCALE = 0.001
#: a table-top camera's depths, metres: the valid depths' 1st and 99th percentiles must lie inside
PLAUSIBLE_RANGE_M = (0.05, 20.0)
_PNG = b"\x89PNG\r\n\x1a\n"


class DepthFileError(ValueError):
    """A depth file that cannot be read as a depth image; the message names the file.
    ``kind``: ``"unreadable"`` (and the other kinds of :class:`gkdata.inputs.InputError`),
    ``"not_depth"`` (not a one-channel image or 2-D array of numbers), ``"size"`` (not the
    image's size, or too many pixels)."""

    kind = "not_depth"

    def __init__(self, message: str, *, kind: str | None = None) -> None:
        super().__init__(message)
        if kind is not None:
            self.kind = kind


class DepthScaleError(DepthFileError):
    """A depth whose valid values, scaled, are implausible for a table-top camera (wrong units:
    a usage error, fixed with ``--depth-scale``). Also a ``scale`` that is not a positive number."""

    kind = "implausible_range"


class DepthImage(NamedTuple):
    """A read depth: ``metres`` ``(H, W)`` float32, NaN invalid; ``scale`` the metres per stored
    unit that were applied; ``stored`` the file's number type (``"uint16"``, ``"float32"``...)."""

    metres: np.ndarray
    scale: float
    stored: str


def _decode(data: bytes, name: str, suffix: str) -> np.ndarray:
    """The stored array of a depth file's bytes (a ``.npy`` or an image OpenCV decodes)."""
    if suffix == ".npy" or data[:6] == b"\x93NUMPY":
        f = io.BytesIO(data)
        try:
            major, _ = np.lib.format.read_magic(f)
            read_header = (
                np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
            )
            shape, _, dtype = read_header(f)
        except (ValueError, OSError, SyntaxError) as exc:
            raise DepthFileError(f"{name}: not a readable .npy depth ({excerpt(str(exc), 120)})") from None
        if dtype.hasobject or dtype.fields is not None or dtype.kind not in "iuf":
            raise DepthFileError(f"{name}: a depth holds integers or floats, not {dtype}")
        if math.prod(shape) > MAX_DEPTH_PIXELS:
            raise DepthFileError(
                f"{name}: shape {excerpt(shape)} holds more than {MAX_DEPTH_PIXELS:,} pixels", kind="size"
            )
        if len(data) - f.tell() < math.prod(shape) * dtype.itemsize:
            raise DepthFileError(
                f"{name}: the .npy is shorter than its header's shape {excerpt(shape)} (truncated)"
            )
        f.seek(0)
        try:
            return np.load(f, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise DepthFileError(f"{name}: not a readable .npy depth ({excerpt(str(exc), 120)})") from None
    from gkdata.readers.common import image_header_size

    try:
        size = image_header_size(data)
    except ValueError as exc:
        raise DepthFileError(f"{name}: not a readable depth image ({exc})") from None
    if size is not None and size[0] * size[1] > MAX_DEPTH_PIXELS:
        raise DepthFileError(
            f"{name}: the image announces {size[0]}x{size[1]} pixels, more than {MAX_DEPTH_PIXELS:,}",
            kind="size",
        )
    try:
        raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_UNCHANGED)
    except cv2.error:
        raw = None
    if raw is None:
        raise DepthFileError(f"{name}: not a readable depth image")
    return raw


def check_depth_range(metres: np.ndarray, name: str, *, scale: float, stored: str) -> None:
    """Refuse a depth whose valid values' 1st and 99th percentiles leave :data:`PLAUSIBLE_RANGE_M`.

    Raises:
        DepthScaleError: naming the file, the percentiles, the stored type and the scale.
    """
    valid = metres[np.isfinite(metres) & (metres > 0)]
    if valid.size == 0:
        return
    lo, hi = (float(x) for x in np.percentile(valid, [1, 99]))
    low, high = PLAUSIBLE_RANGE_M
    if lo < low or hi > high:
        raise DepthScaleError(
            f"{name}: depths from {lo:.4g} to {hi:.4g} m (1st to 99th percentile of {valid.size:,} valid "
            f"pixels; stored as {stored}, read at {scale:g} m per unit) are implausible for a table-top camera "
            f"({low:g} to {high:g} m); give the depth's units with --depth-scale (metres per stored unit: "
            "0.001 for millimetres, 1 for metres)"
        )


def read_depth(
    path: str | os.PathLike[str], shape: tuple[int, int] | None = None, *, scale: float | None = None
) -> DepthImage:
    """A depth file as float32 metres (module docstring: units, validity, the plausible range).

    Args:
        path: a 16-bit (or 32-bit) PNG / TIFF, a float TIFF / EXR, or a ``.npy`` (2-D).
        shape: ``(H, W)`` the depth must have (the colour image's), or None for any.
        scale: metres per stored unit; None: :data:`INTEGER_SCALE` (mm) for integers, 1 for floats.

    Raises:
        DepthFileError: unreadable, not a one-channel depth, or not ``shape`` (naming the file);
        DepthScaleError: a scale that is not a finite number > 0, or an implausible depth range.
    """
    name = os.fspath(path)
    if scale is not None and (isinstance(scale, bool) or not math.isfinite(scale) or scale <= 0):
        raise DepthScaleError(
            f"{name}: the depth scale must be a finite number of metres per unit > 0, got {scale!r}"
        )
    try:
        data = read_capped(path, DEPTH_MAX_BYTES, what="depth file")
    except InputError as exc:
        raise DepthFileError(str(exc), kind=exc.kind) from None
    except OSError as exc:
        raise DepthFileError(
            f"{name}: cannot read the depth file ({exc.strerror or exc})", kind="unreadable"
        ) from None
    raw = _decode(data, name, os.path.splitext(name)[1].lower())
    if raw.ndim != 2:
        raise DepthFileError(f"{name}: depth must be one channel, got shape {excerpt(raw.shape)}")
    if shape is not None and raw.shape != tuple(shape):
        raise DepthFileError(
            f"{name}: depth is {raw.shape[1]}x{raw.shape[0]}, the image {shape[1]}x{shape[0]}", kind="size"
        )
    stored = str(raw.dtype)
    if raw.dtype.kind not in "iuf":
        raise DepthFileError(f"{name}: a depth holds integers or floats, not {stored}")
    used = float(scale) if scale is not None else (INTEGER_SCALE if raw.dtype.kind in "iu" else 1.0)
    with np.errstate(over="ignore", invalid="ignore"):
        d = raw.astype(np.float32) * np.float32(used)
        d[~np.isfinite(d) | (d <= 0)] = np.nan
    check_depth_range(d, name, scale=used, stored=stored)
    return DepthImage(d, used, stored)
