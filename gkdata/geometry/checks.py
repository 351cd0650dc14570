"""What the geometry modules share: checked real arrays, the angle dtype rules at the float32
boundary (see the package docstring), the fold into ``[-pi/2, pi/2)`` in float64, and the
rectangle metric's default thresholds. Internal to :mod:`gkdata.geometry` (not re-exported)."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

__all__ = [
    "HALF_PI",
    "IOU_THRESHOLD",
    "ANGLE_THRESHOLD",
    "real_array",
    "angle_dtype",
    "scalar_or_array",
    "wrap64",
    "cast_angle",
    "check_num_classes",
    "check_positive",
]

HALF_PI = math.pi / 2.0

#: Default thresholds of the rectangle metric (CONVENTIONS "The rectangle metric").
IOU_THRESHOLD = 0.25
ANGLE_THRESHOLD = math.pi / 6.0


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------


def real_array(x: npt.ArrayLike, name: str) -> np.ndarray:
    """``np.asarray(x)``, refusing anything that is not real numbers (ints, unsigned or floats)."""
    try:
        arr = np.asarray(x)
    except ValueError as exc:  # ragged nested lists
        raise ValueError(f"{name} must be a rectangular array of numbers: {exc}") from exc
    if arr.size == 0 and arr.dtype == object:
        arr = arr.astype(np.float64)
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{name} must hold real numbers; got dtype {arr.dtype}")
    return arr


def angle_dtype(*dtypes: np.dtype) -> np.dtype:
    """float32 when the inputs combine to float32, float64 otherwise (ints, float64, float16...)."""
    if np.result_type(*dtypes) == np.float32:
        return np.dtype(np.float32)
    return np.dtype(np.float64)


def scalar_or_array(arr: np.ndarray) -> np.ndarray | np.generic:
    """A numpy scalar for a 0-d result (as numpy's ufuncs do), the array otherwise."""
    return arr[()] if arr.ndim == 0 else arr


def wrap64(theta: np.ndarray) -> np.ndarray:
    """float64 angles folded into ``[-pi/2, pi/2)`` by ``(theta + pi/2) mod pi - pi/2``.

    ``np.mod`` can return exactly ``pi`` for a tiny negative argument; that case is wrapped too.
    Non-finite angles give NaN (silently).
    """
    with np.errstate(invalid="ignore"):
        out = np.mod(theta + HALF_PI, math.pi) - HALF_PI
    return np.where(out >= HALF_PI, out - math.pi, out)


def cast_angle(theta64: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Cast folded float64 angles to ``dtype``; one rounded up onto ``+pi/2`` becomes ``-pi/2``."""
    out = np.asarray(theta64).astype(dtype)
    hi = dtype.type(HALF_PI)
    return np.where(out >= hi, -hi, out).astype(dtype)


def check_num_classes(num_classes: int) -> int:
    """``num_classes`` as an int; ValueError unless it is a positive integer (bool refused)."""
    if isinstance(num_classes, bool) or not isinstance(num_classes, (int, np.integer)):
        raise ValueError(f"num_classes must be a positive integer; got {num_classes!r}")
    if num_classes < 1:
        raise ValueError(f"num_classes must be a positive integer; got {num_classes}")
    return int(num_classes)


def check_positive(value: float, name: str) -> float:
    """``value`` as a float; ValueError naming ``name`` unless it is finite and > 0."""
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0; got {value!r}")
    return v
