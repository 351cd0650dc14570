"""Angles and orientation classes: folding into [-pi/2, pi/2), the difference of two grasp
angles, and the angle <-> class maps of CONVENTIONS.md."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from gkdata.geometry.checks import (
    HALF_PI,
    angle_dtype,
    cast_angle,
    check_num_classes,
    real_array,
    scalar_or_array,
    wrap64,
)


def normalize_angle(theta: npt.ArrayLike) -> np.ndarray | np.generic:
    """Fold angles into ``[-pi/2, pi/2)`` by ``(theta + pi/2) mod pi - pi/2``.

    Args:
        theta: angles in radians, any shape (scalar or array).

    Returns:
        Same shape, float32 if ``theta`` is float32, float64 otherwise; a numpy scalar for scalar
        input. Angles already inside the interval are returned unchanged (so the function is
        idempotent); for float32 the interval is ``[-float32(pi/2), float32(pi/2))``.
        Non-finite angles give NaN.

    Example: ``normalize_angle(pi/2) == -pi/2`` and ``normalize_angle(3*pi/4) == -pi/4``.
    """
    t = real_array(theta, "theta")
    dtype = angle_dtype(t.dtype)
    td = t.astype(dtype)
    hi = dtype.type(HALF_PI)
    inside = (td >= -hi) & (td < hi)
    folded = cast_angle(wrap64(t.astype(np.float64)), dtype)
    return scalar_or_array(np.where(inside, td, folded).astype(dtype))


def angle_diff(a: npt.ArrayLike, b: npt.ArrayLike) -> np.ndarray | np.generic:
    """Half-turn-periodic angle difference ``|((a - b + pi/2) mod pi) - pi/2|``.

    Args:
        a, b: angles in radians, broadcastable shapes; need not be normalised.

    Returns:
        The broadcast shape, values in ``[0, pi/2]`` radians; float32 if both inputs are float32,
        float64 otherwise; a numpy scalar for scalar inputs. Example: 89 deg vs -89 deg -> 2 deg.
    """
    a_arr = real_array(a, "a")
    b_arr = real_array(b, "b")
    try:
        np.broadcast_shapes(a_arr.shape, b_arr.shape)
    except ValueError as exc:
        raise ValueError(f"angle_diff: shapes {a_arr.shape} and {b_arr.shape} do not broadcast") from exc
    dtype = angle_dtype(a_arr.dtype, b_arr.dtype)
    with np.errstate(invalid="ignore"):
        d = np.abs(np.mod(a_arr.astype(np.float64) - b_arr.astype(np.float64) + HALF_PI, math.pi) - HALF_PI)
    return scalar_or_array(d.astype(dtype))


def angle_to_class(theta: npt.ArrayLike, num_classes: int) -> np.ndarray | np.generic:
    """Orientation class ``round((theta + pi/2) * C / pi) mod C`` of angles.

    Class 0 is the vertical grasp: it covers ``[-pi/2, -pi/2 + pi/(2C))`` and
    ``[pi/2 - pi/(2C), pi/2)``. ``round`` is numpy's (half to even, as Python and torch), which only
    matters for angles exactly on a bin edge. Angles need not be normalised (the period ``pi``
    maps to ``C`` classes).

    Args:
        theta: angles in radians, any shape; must be finite.
        num_classes: ``C`` (18 for Cornell, 36 for Jacquard), bin width ``pi / C``.

    Returns:
        int64 classes in ``[0, C)``, same shape as ``theta`` (a numpy scalar for scalar input).
    """
    c = check_num_classes(num_classes)
    t = real_array(theta, "theta").astype(np.float64)
    if not np.all(np.isfinite(t)):
        raise ValueError("angle_to_class: theta must be finite; got a NaN or infinite angle")
    k = np.round((t + HALF_PI) * c / math.pi).astype(np.int64)
    return scalar_or_array(np.mod(k, c))


def class_to_angle(c: npt.ArrayLike, num_classes: int) -> np.ndarray | np.generic:
    """Angle ``c * pi / C - pi/2`` of orientation classes (the bin centre).

    Args:
        c: integer classes in ``[0, C)``, any shape (integral floats are accepted).
        num_classes: ``C``.

    Returns:
        float64 radians in ``[-pi/2, pi/2)``, same shape (a numpy scalar for scalar input);
        ``class_to_angle(0, C) == -pi/2``.
    """
    n = check_num_classes(num_classes)
    arr = real_array(c, "c")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr) & (arr == np.round(arr))):
            raise ValueError(f"class_to_angle: classes must be integers; got {arr!r}")
    if np.any((arr < 0) | (arr >= n)):
        bad = arr[(arr < 0) | (arr >= n)]
        raise ValueError(f"class_to_angle: classes must lie in [0, {n}); got {bad.ravel()[:5].tolist()}")
    out = arr.astype(np.float64) * math.pi / n - HALF_PI
    return scalar_or_array(out)
