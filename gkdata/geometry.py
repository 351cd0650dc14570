"""Grasp rectangle geometry: angles, corners, keypoints, polygon IoU and the rectangle metric.

Everything here follows ``../shared/CONVENTIONS.md`` and is pure numpy (plus shapely for the exact
polygon IoU); nothing imports torch.

Conventions, restated so that this file can be read on its own:

* Image coordinates in pixels, ``x`` to the right, ``y`` down; points are stored ``(x, y)``.
* A grasp is ``g = (cx, cy, w, h, theta)``; an array of grasps is ``(N, 5)`` float32.
  ``w`` is the opening (extent along ``u``), ``h`` the jaw size (extent along ``v``), both pixels.
* ``theta`` (radians) is the angle of the opening axis ``u = (cos theta, sin theta)``; since ``y``
  points down, a positive ``theta`` turns *clockwise on screen* (``theta = +pi/4`` makes ``u``
  point right-down). Angles are folded into ``[-pi/2, pi/2)`` because a parallel-jaw grasp is
  symmetric under a half turn.
* With ``v = (-sin theta, cos theta)`` the corners are ``p0 = c - w/2 u - h/2 v``,
  ``p1 = c + w/2 u - h/2 v``, ``p2 = c + w/2 u + h/2 v``, ``p3 = c - w/2 u + h/2 v``; the edge
  ``p0 -> p1`` is the opening direction.
* Keypoints: ``lm = c - w/2 u``, ``rm = c + w/2 u``, ``ct = c``.

Floating point at the angle boundary. ``float32(pi/2)`` is slightly *larger* than pi/2, so for
float32 angles the interval is ``[-float32(pi/2), float32(pi/2))``, and ``-float32(pi/2)`` stands
for ``-pi/2`` (the vertical grasp whose ``u`` points up, ``u = (0, -1)``). The conversions below
treat it that way (the tiny negative ``cos`` of that float32 value is clipped to 0), so that ``lm``
is never to the right of ``rm`` and grasp -> corners -> grasp keeps the angle exactly.

Conversions check shapes (``ValueError`` naming the expected and received shapes) but not values:
NaN propagates. :func:`validate_grasps` checks values.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import shapely

__all__ = [
    "normalize_angle",
    "angle_diff",
    "angle_to_class",
    "class_to_angle",
    "as_grasps",
    "validate_grasps",
    "grasps_to_corners",
    "corners_to_grasps",
    "grasps_to_keypoints",
    "keypoints_to_grasps",
    "grasps_to_polygons",
    "rectangle_iou",
    "grasp_correct",
    "topk_accuracy",
    "top1_accuracy",
    "grasps_correct",
]

_HALF_PI = math.pi / 2.0

#: Default thresholds of the rectangle metric (CONVENTIONS "The rectangle metric").
_IOU_THRESHOLD = 0.25
_ANGLE_THRESHOLD = math.pi / 6.0


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------


def _real_array(x: npt.ArrayLike, name: str) -> np.ndarray:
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


def _angle_dtype(*dtypes: np.dtype) -> np.dtype:
    """float32 when the inputs combine to float32, float64 otherwise (ints, float64, float16...)."""
    if np.result_type(*dtypes) == np.float32:
        return np.dtype(np.float32)
    return np.dtype(np.float64)


def _scalar_or_array(arr: np.ndarray) -> np.ndarray | np.generic:
    """A numpy scalar for a 0-d result (as numpy's ufuncs do), the array otherwise."""
    return arr[()] if arr.ndim == 0 else arr


def _wrap64(theta: np.ndarray) -> np.ndarray:
    """float64 angles folded into ``[-pi/2, pi/2)`` by ``(theta + pi/2) mod pi - pi/2``.

    ``np.mod`` can return exactly ``pi`` for a tiny negative argument; that case is wrapped too.
    Non-finite angles give NaN (silently).
    """
    with np.errstate(invalid="ignore"):
        out = np.mod(theta + _HALF_PI, math.pi) - _HALF_PI
    return np.where(out >= _HALF_PI, out - math.pi, out)


def _cast_angle(theta64: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Cast folded float64 angles to ``dtype``; one rounded up onto ``+pi/2`` becomes ``-pi/2``."""
    out = np.asarray(theta64).astype(dtype)
    hi = dtype.type(_HALF_PI)
    return np.where(out >= hi, -hi, out).astype(dtype)


def _unit_vectors(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 ``u = (ux, uy)`` of *normalised* angles, with ``ux`` clipped to ``>= 0``.

    ``theta`` is normalised in its own dtype first; the clip only matters for the float32 value
    ``-float32(pi/2)``, whose float64 cosine is ``-4.4e-8`` although it stands for ``-pi/2``.
    """
    t = np.asarray(normalize_angle(theta), dtype=np.float64)
    return np.maximum(np.cos(t), 0.0), np.sin(t)


def _corners64(
    cx: np.ndarray, cy: np.ndarray, w: np.ndarray, h: np.ndarray, ux: np.ndarray, uy: np.ndarray
) -> np.ndarray:
    """(..., 4, 2) float64 corners p0..p3 from columns of shape (...) and the unit vector ``u``."""
    vx, vy = -uy, ux
    ax, ay = 0.5 * w * ux, 0.5 * w * uy  # w/2 u
    bx, by = 0.5 * h * vx, 0.5 * h * vy  # h/2 v
    xs = np.stack([cx - ax - bx, cx + ax - bx, cx + ax + bx, cx - ax + bx], axis=-1)
    ys = np.stack([cy - ay - by, cy + ay - by, cy + ay + by, cy - ay + by], axis=-1)
    return np.stack([xs, ys], axis=-1)


def _check_num_classes(num_classes: int) -> int:
    if isinstance(num_classes, bool) or not isinstance(num_classes, (int, np.integer)):
        raise ValueError(f"num_classes must be a positive integer; got {num_classes!r}")
    if num_classes < 1:
        raise ValueError(f"num_classes must be a positive integer; got {num_classes}")
    return int(num_classes)


def _check_positive(value: float, name: str) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0; got {value!r}")
    return v


# --------------------------------------------------------------------------------------------
# angles and orientation classes
# --------------------------------------------------------------------------------------------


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
    t = _real_array(theta, "theta")
    dtype = _angle_dtype(t.dtype)
    td = t.astype(dtype)
    hi = dtype.type(_HALF_PI)
    inside = (td >= -hi) & (td < hi)
    folded = _cast_angle(_wrap64(t.astype(np.float64)), dtype)
    return _scalar_or_array(np.where(inside, td, folded).astype(dtype))


def angle_diff(a: npt.ArrayLike, b: npt.ArrayLike) -> np.ndarray | np.generic:
    """Half-turn-periodic angle difference ``|((a - b + pi/2) mod pi) - pi/2|``.

    Args:
        a, b: angles in radians, broadcastable shapes; need not be normalised.

    Returns:
        The broadcast shape, values in ``[0, pi/2]`` radians; float32 if both inputs are float32,
        float64 otherwise; a numpy scalar for scalar inputs. Example: 89 deg vs -89 deg -> 2 deg.
    """
    a_arr = _real_array(a, "a")
    b_arr = _real_array(b, "b")
    try:
        np.broadcast_shapes(a_arr.shape, b_arr.shape)
    except ValueError as exc:
        raise ValueError(f"angle_diff: shapes {a_arr.shape} and {b_arr.shape} do not broadcast") from exc
    dtype = _angle_dtype(a_arr.dtype, b_arr.dtype)
    with np.errstate(invalid="ignore"):
        d = np.abs(np.mod(a_arr.astype(np.float64) - b_arr.astype(np.float64) + _HALF_PI, math.pi) - _HALF_PI)
    return _scalar_or_array(d.astype(dtype))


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
    c = _check_num_classes(num_classes)
    t = _real_array(theta, "theta").astype(np.float64)
    if not np.all(np.isfinite(t)):
        raise ValueError("angle_to_class: theta must be finite; got a NaN or infinite angle")
    k = np.round((t + _HALF_PI) * c / math.pi).astype(np.int64)
    return _scalar_or_array(np.mod(k, c))


def class_to_angle(c: npt.ArrayLike, num_classes: int) -> np.ndarray | np.generic:
    """Angle ``c * pi / C - pi/2`` of orientation classes (the bin centre).

    Args:
        c: integer classes in ``[0, C)``, any shape (integral floats are accepted).
        num_classes: ``C``.

    Returns:
        float64 radians in ``[-pi/2, pi/2)``, same shape (a numpy scalar for scalar input);
        ``class_to_angle(0, C) == -pi/2``.
    """
    n = _check_num_classes(num_classes)
    arr = _real_array(c, "c")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr) & (arr == np.round(arr))):
            raise ValueError(f"class_to_angle: classes must be integers; got {arr!r}")
    if np.any((arr < 0) | (arr >= n)):
        bad = arr[(arr < 0) | (arr >= n)]
        raise ValueError(f"class_to_angle: classes must lie in [0, {n}); got {bad.ravel()[:5].tolist()}")
    out = arr.astype(np.float64) * math.pi / n - _HALF_PI
    return _scalar_or_array(out)


# --------------------------------------------------------------------------------------------
# grasp arrays
# --------------------------------------------------------------------------------------------


def _grasp_shape(arr: np.ndarray, name: str) -> np.ndarray:
    """``arr`` with the shape of a grasp array, ``(N, 5)``; ``[]`` becomes ``(0, 5)``."""
    if arr.size == 0 and arr.ndim <= 1:
        return arr.reshape(0, 5)
    if arr.ndim != 2 or arr.shape[1] != 5:
        hint = " (one grasp? wrap it as [g] or use g.reshape(1, 5))" if arr.shape == (5,) else ""
        raise ValueError(
            f"{name} must have shape (N, 5) with columns (cx, cy, w, h, theta); got shape {arr.shape}{hint}"
        )
    return arr


def as_grasps(x: npt.ArrayLike, *, name: str = "grasps") -> np.ndarray:
    """Convert ``x`` to the grasp type: a ``(N, 5)`` float32 array ``(cx, cy, w, h, theta)``.

    Args:
        x: array or nested list of shape ``(N, 5)``; an empty list/array gives ``(0, 5)``.
        name: what to call ``x`` in error messages.

    Returns:
        ``(N, 5)`` float32 (a new array unless ``x`` is already that). Values are not checked
        (see :func:`validate_grasps`).

    Raises:
        ValueError: ``x`` is not numeric or not of shape ``(N, 5)``.
    """
    arr = _grasp_shape(_real_array(x, name), name)
    return np.asarray(arr, dtype=np.float32)


def validate_grasps(g: npt.ArrayLike, *, name: str = "grasps") -> None:
    """Check that ``g`` is a valid grasp array; raise ``ValueError`` saying what is wrong.

    Valid means: real numbers of shape ``(N, 5)`` (``N`` may be 0), all finite, ``w >= 0`` and
    ``h >= 0``. ``theta`` may be any finite angle (it is folded where used).

    Raises:
        ValueError: with the shape received, or the first offending row (0-based) and its values.
    """
    arr = _grasp_shape(_real_array(g, name), name)
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise ValueError(
            f"{name}: {bad.size} row(s) with non-finite values; first is row {bad[0]}: {arr[bad[0]].tolist()}"
        )
    negative = (arr[:, 2] < 0) | (arr[:, 3] < 0)
    if negative.any():
        bad = np.flatnonzero(negative)
        raise ValueError(
            f"{name}: w and h must be >= 0; {bad.size} row(s) fail, first is row {bad[0]}: "
            f"w={arr[bad[0], 2]}, h={arr[bad[0], 3]}"
        )


# --------------------------------------------------------------------------------------------
# corners and keypoints
# --------------------------------------------------------------------------------------------


def grasps_to_corners(g: npt.ArrayLike) -> np.ndarray:
    """Corners ``p0..p3`` of grasp rectangles (CONVENTIONS "A grasp").

    ``theta`` is normalised first, so ``p0`` and ``p3`` lie on the ``lm`` side (never right of
    ``p1``/``p2`` along ``u``); the rectangle itself does not depend on it.

    Args:
        g: ``(N, 5)`` grasps ``(cx, cy, w, h, theta)``, pixels and radians.

    Returns:
        ``(N, 4, 2)`` float32 corners ``(x, y)`` in pixels; edge ``p0 -> p1`` is ``w u``,
        edge ``p1 -> p2`` is ``h v``. Example: ``(10, 20, 4, 2, 0)`` ->
        ``(8, 19), (12, 19), (12, 21), (8, 21)``.
    """
    return _grasp_corners64(as_grasps(g)).astype(np.float32)


def _grasp_corners64(g32: np.ndarray) -> np.ndarray:
    """(N, 4, 2) float64 corners of a float32 ``(N, 5)`` grasp array (normalised theta)."""
    g64 = g32.astype(np.float64)
    ux, uy = _unit_vectors(g32[:, 4])
    return _corners64(g64[:, 0], g64[:, 1], g64[:, 2], g64[:, 3], ux, uy)


def corners_to_grasps(c: npt.ArrayLike) -> np.ndarray:
    """Grasps from 4 corners per rectangle, edge ``p0 -> p1`` being the opening direction.

    ``centre`` = mean of the 4 corners, ``w = |p1 - p0|``, ``h = |p2 - p1|``,
    ``theta = atan2(p1.y - p0.y, p1.x - p0.x)`` normalised. For exact rectangles the result does
    not depend on the winding (``p1, p0, p3, p2``) nor on a half-turn of the start
    (``p2, p3, p0, p1``); starting one corner later (``p1, p2, p3, p0``) swaps ``w`` and ``h`` and
    turns ``theta`` by 90 degrees, because it makes ``p1 -> p2`` the opening edge. For
    quadrilaterals that are not rectangles (hand-labelled files) the formula is applied as is.

    Args:
        c: ``(N, 4, 2)`` corners ``(x, y)`` in pixels; an empty list gives ``(0, 5)``.

    Returns:
        ``(N, 5)`` float32 grasps. A zero-length opening edge gives ``theta = 0``.
    """
    arr = _real_array(c, "corners")
    if arr.size == 0 and (arr.ndim <= 1 or arr.shape[1:] == (4, 2)):
        return np.zeros((0, 5), dtype=np.float32)
    if arr.ndim != 3 or arr.shape[1:] != (4, 2):
        raise ValueError(f"corners must have shape (N, 4, 2); got shape {arr.shape}")
    p = arr.astype(np.float64)
    centre = p.mean(axis=1)
    e01 = p[:, 1] - p[:, 0]
    e12 = p[:, 2] - p[:, 1]
    w = np.hypot(e01[:, 0], e01[:, 1])
    h = np.hypot(e12[:, 0], e12[:, 1])
    theta = _cast_angle(_wrap64(np.arctan2(e01[:, 1], e01[:, 0])), np.dtype(np.float32))
    out = np.empty((arr.shape[0], 5), dtype=np.float32)
    out[:, 0:2] = centre
    out[:, 2] = w
    out[:, 3] = h
    out[:, 4] = theta
    return out


def grasps_to_keypoints(g: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints ``lm = c - w/2 u``, ``rm = c + w/2 u``, ``ct = c`` of grasps.

    ``theta`` is normalised first, so ``u.x >= 0`` and ``lm.x <= rm.x`` always (for a vertical
    grasp, ``theta = -pi/2``, ``lm`` is the lower point on screen).

    Args:
        g: ``(N, 5)`` grasps.

    Returns:
        ``(lm, rm, ct)``, each ``(N, 2)`` float32 ``(x, y)`` pixels.
    """
    g32 = as_grasps(g)
    g64 = g32.astype(np.float64)
    ux, uy = _unit_vectors(g32[:, 4])
    half = 0.5 * g64[:, 2]
    c = g64[:, 0:2]
    a = np.stack([half * ux, half * uy], axis=-1)
    return (c - a).astype(np.float32), (c + a).astype(np.float32), c.astype(np.float32)


def keypoints_to_grasps(lm: npt.ArrayLike, rm: npt.ArrayLike, h: npt.ArrayLike) -> np.ndarray:
    """Grasps from left/right keypoints and a jaw size.

    ``c = (lm + rm) / 2``, ``w = |rm - lm|``, ``theta`` = angle of ``rm - lm`` normalised to
    ``[-pi/2, pi/2)`` (so swapping ``lm`` and ``rm`` gives the same grasp).

    Args:
        lm: ``(N, 2)`` left-middle points ``(x, y)``, pixels.
        rm: ``(N, 2)`` right-middle points, pixels.
        h: jaw size in pixels, a scalar or ``(N,)``.

    Returns:
        ``(N, 5)`` float32 grasps.
    """
    lm_arr = _real_array(lm, "lm")
    rm_arr = _real_array(rm, "rm")
    if lm_arr.size == 0 and lm_arr.ndim <= 1:
        lm_arr = lm_arr.reshape(0, 2)
    if rm_arr.size == 0 and rm_arr.ndim <= 1:
        rm_arr = rm_arr.reshape(0, 2)
    for name, arr in (("lm", lm_arr), ("rm", rm_arr)):
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise ValueError(f"{name} must have shape (N, 2); got shape {arr.shape}")
    if lm_arr.shape != rm_arr.shape:
        raise ValueError(f"lm and rm must have the same shape (N, 2); got {lm_arr.shape} and {rm_arr.shape}")
    n = lm_arr.shape[0]
    h_arr = _real_array(h, "h").astype(np.float64)
    if h_arr.ndim == 0:
        h_arr = np.full(n, float(h_arr))
    elif h_arr.shape != (n,):
        raise ValueError(f"h must be a scalar or have shape ({n},); got shape {h_arr.shape}")
    p = lm_arr.astype(np.float64)
    q = rm_arr.astype(np.float64)
    d = q - p
    out = np.empty((n, 5), dtype=np.float32)
    out[:, 0:2] = 0.5 * (p + q)
    out[:, 2] = np.hypot(d[:, 0], d[:, 1])
    out[:, 3] = h_arr
    out[:, 4] = _cast_angle(_wrap64(np.arctan2(d[:, 1], d[:, 0])), np.dtype(np.float32))
    return out


# --------------------------------------------------------------------------------------------
# polygons and IoU
# --------------------------------------------------------------------------------------------


def grasps_to_polygons(g: npt.ArrayLike) -> np.ndarray:
    """Shapely polygons of grasp rectangles (corners ``p0..p3``, float64 from the float32 grasp).

    Args:
        g: ``(N, 5)`` finite grasps.

    Returns:
        ``(N,)`` object array of ``shapely.Polygon``.

    Raises:
        ValueError: wrong shape or a non-finite value.
    """
    g32 = as_grasps(g)
    if not np.all(np.isfinite(g32)):
        raise ValueError("grasps_to_polygons: grasps must be finite")
    if g32.shape[0] == 0:
        return np.empty(0, dtype=object)
    return shapely.polygons(_grasp_corners64(g32))


def _rectangles64(x: npt.ArrayLike, name: str) -> np.ndarray:
    arr = _real_array(x, name)
    if arr.ndim == 0 or arr.shape[-1] != 5:
        raise ValueError(
            f"{name} must have shape (..., 5) with columns (cx, cy, w, h, theta); got shape {arr.shape}"
        )
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"rectangle_iou: {name} must be finite")
    return arr


def _polygons_nd(r: np.ndarray) -> np.ndarray:
    """Object array of polygons, shape ``r.shape[:-1]``, for float64 rectangles ``(..., 5)``."""
    if r.size == 0:
        return np.empty(r.shape[:-1], dtype=object)
    t = r[..., 4]
    corners = _corners64(r[..., 0], r[..., 1], r[..., 2], r[..., 3], np.cos(t), np.sin(t))
    return np.asarray(shapely.polygons(corners), dtype=object).reshape(r.shape[:-1])


def rectangle_iou(a: npt.ArrayLike, b: npt.ArrayLike) -> np.ndarray | np.floating:
    """Exact polygon IoU of rotated rectangles, broadcasting over leading dimensions.

    Vectorised with shapely 2 (one polygon per input rectangle, intersections as array calls; no
    Python loop per pair). The rectangle is the corner polygon of CONVENTIONS, so a negative
    ``w`` or ``h`` describes the same rectangle as its absolute value. Pairs where either
    rectangle has zero area get IoU 0 (no division by zero, no warning).

    Args:
        a: ``(..., 5)`` rectangles ``(cx, cy, w, h, theta)``, finite; computed in float64.
        b: ``(..., 5)`` rectangles; ``a.shape[:-1]`` and ``b.shape[:-1]`` must broadcast (use
            ``a[:, None]`` and ``b[None, :]`` for a pairwise ``(N, M)`` matrix).

    Returns:
        float64 IoU in ``[0, 1]`` of the broadcast shape; a numpy scalar for two ``(5,)`` inputs.
    """
    ra = _rectangles64(a, "a")
    rb = _rectangles64(b, "b")
    try:
        shape = np.broadcast_shapes(ra.shape[:-1], rb.shape[:-1])
    except ValueError as exc:
        raise ValueError(
            f"rectangle_iou: shapes {ra.shape} and {rb.shape} do not broadcast over (..., 5)"
        ) from exc
    iou = np.zeros(shape, dtype=np.float64)
    nonzero_a = np.abs(ra[..., 2] * ra[..., 3]) > 0
    nonzero_b = np.abs(rb[..., 2] * rb[..., 3]) > 0
    mask = np.broadcast_to(nonzero_a, shape) & np.broadcast_to(nonzero_b, shape)
    if not mask.any():
        return _scalar_or_array(iou)
    pa = _polygons_nd(ra)
    pb = _polygons_nd(rb)
    area_a = np.broadcast_to(shapely.area(pa), shape)[mask]
    area_b = np.broadcast_to(shapely.area(pb), shape)[mask]
    inter = shapely.area(
        shapely.intersection(np.broadcast_to(pa, shape)[mask], np.broadcast_to(pb, shape)[mask])
    )
    union = area_a + area_b - inter
    ratio = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    iou[mask] = np.clip(ratio, 0.0, 1.0)
    return _scalar_or_array(iou)


# --------------------------------------------------------------------------------------------
# the rectangle metric
# --------------------------------------------------------------------------------------------


def grasp_correct(
    pred: npt.ArrayLike,
    gts: npt.ArrayLike,
    *,
    h: float | None = None,
    iou_threshold: float = _IOU_THRESHOLD,
    angle_threshold: float = _ANGLE_THRESHOLD,
) -> bool:
    """Rectangle metric for one prediction: is some ground truth close in angle and overlap?

    Correct iff some ground-truth grasp has ``angle_diff(theta_p, theta_g) < angle_threshold``
    **and** ``rectangle_iou(pred, gt) > iou_threshold`` (both strict). IoU is only computed for
    the ground truths that pass the angle test.

    Args:
        pred: ``(5,)`` predicted grasp ``(cx, cy, w, h, theta)``, finite.
        gts: ``(M, 5)`` ground-truth grasps; ``M = 0`` gives False.
        h: if given, the jaw size (pixels, > 0) that replaces the prediction's ``h`` (the paper
            fixes it to the mean ``h`` of the training split).
        iou_threshold: IoU bound, default 0.25.
        angle_threshold: angle bound in radians, default ``pi/6`` (30 degrees).
    """
    p = _real_array(pred, "pred").astype(np.float64)
    if p.shape != (5,):
        raise ValueError(f"pred must have shape (5,) (one grasp cx, cy, w, h, theta); got shape {p.shape}")
    g = as_grasps(gts, name="gts")
    if g.shape[0] == 0:
        return False
    if h is not None:
        p = p.copy()
        p[3] = _check_positive(h, "h")
    g64 = g.astype(np.float64)
    close = np.asarray(angle_diff(p[4], g64[:, 4])) < angle_threshold
    # exact shortcuts that never change the answer: rectangles whose circumscribed circles are
    # apart do not intersect (IoU 0), and IoU <= min(area) / max(area)
    dist = np.hypot(g64[:, 0] - p[0], g64[:, 1] - p[1])
    reach = 0.5 * (np.hypot(p[2], p[3]) + np.hypot(g64[:, 2], g64[:, 3]))
    area_p = abs(p[2] * p[3])
    area_g = np.abs(g64[:, 2] * g64[:, 3])
    bound = np.minimum(area_p, area_g) / np.maximum(np.maximum(area_p, area_g), 1e-300)
    close &= (dist < reach) & (bound > iou_threshold)
    if not close.any():
        return False
    iou = np.asarray(rectangle_iou(p, g64[close]))
    return bool(np.any(iou > iou_threshold))


def topk_accuracy(
    preds_list: Sequence[npt.ArrayLike],
    gts_list: Sequence[npt.ArrayLike],
    *,
    k: int = 5,
    h: float | None = None,
    iou_threshold: float = _IOU_THRESHOLD,
    angle_threshold: float = _ANGLE_THRESHOLD,
) -> float:
    """Share of images where any of the first ``k`` predictions is correct (:func:`grasp_correct`).

    Args:
        preds_list: per image, ``(K_i, 5)`` predictions ordered best first; ``K_i = 0`` (no
            prediction) counts as a failure; fewer than ``k`` predictions are all used.
        gts_list: per image, ``(M_i, 5)`` ground truths (``M_i = 0``: the image fails).
        k: how many predictions per image to try, >= 1.
        h, iou_threshold, angle_threshold: as in :func:`grasp_correct`.

    Returns:
        Accuracy in ``[0, 1]``.

    Raises:
        ValueError: the lists differ in length or are empty, or ``k < 1``.
    """
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be an integer >= 1; got {k!r}")
    if len(preds_list) != len(gts_list):
        raise ValueError(
            f"preds_list and gts_list must have one entry per image; got {len(preds_list)} "
            f"and {len(gts_list)}"
        )
    if len(preds_list) == 0:
        raise ValueError("accuracy of zero images is undefined; preds_list is empty")
    if h is not None:
        h = _check_positive(h, "h")
    preds = [as_grasps(p, name=f"preds_list[{i}]")[:k] for i, p in enumerate(preds_list)]
    gts = [as_grasps(g, name=f"gts_list[{i}]") for i, g in enumerate(gts_list)]
    image = np.concatenate([np.full(len(p), i) for i, p in enumerate(preds)]).astype(np.int64)
    flat = np.concatenate(preds) if image.size else np.zeros((0, 5), np.float32)
    ok = grasps_correct(
        flat, [gts[i] for i in image], h=h, iou_threshold=iou_threshold, angle_threshold=angle_threshold
    )
    hit = np.zeros(len(preds), bool)
    hit[image[ok]] = True
    return float(hit.mean())


def grasps_correct(
    preds: npt.ArrayLike,
    gts_list: Sequence[npt.ArrayLike],
    *,
    h: float | None = None,
    iou_threshold: float = _IOU_THRESHOLD,
    angle_threshold: float = _ANGLE_THRESHOLD,
) -> np.ndarray:
    """:func:`grasp_correct` for many predictions at once: ``preds`` (P, 5), ``gts_list`` one
    (M_i, 5) array per prediction; returns (P,) bool. All candidate pairs of all predictions go
    through one vectorised shapely call, after exact shortcuts that never change an answer (the
    angle test; circumscribed circles apart means IoU 0; IoU <= min(area) / max(area))."""
    p = as_grasps(preds, name="preds").astype(np.float64)
    if len(gts_list) != len(p):
        raise ValueError(f"need one ground-truth array per prediction; got {len(p)} and {len(gts_list)}")
    if h is not None:
        p[:, 3] = _check_positive(h, "h")
    out = np.zeros(len(p), bool)
    if len(p) == 0:
        return out
    g_arrs = [as_grasps(g, name=f"gts_list[{i}]").astype(np.float64) for i, g in enumerate(gts_list)]
    owner = np.concatenate([np.full(len(g), i) for i, g in enumerate(g_arrs)]).astype(np.int64)
    if owner.size == 0:
        return out
    g = np.concatenate(g_arrs)
    q = p[owner]
    close = np.asarray(angle_diff(q[:, 4], g[:, 4])) < angle_threshold
    dist = np.hypot(g[:, 0] - q[:, 0], g[:, 1] - q[:, 1])
    reach = 0.5 * (np.hypot(q[:, 2], q[:, 3]) + np.hypot(g[:, 2], g[:, 3]))
    area_q = np.abs(q[:, 2] * q[:, 3])
    area_g = np.abs(g[:, 2] * g[:, 3])
    bound = np.minimum(area_q, area_g) / np.maximum(np.maximum(area_q, area_g), 1e-300)
    close &= (dist < reach) & (bound > iou_threshold)
    if close.any():
        iou = np.asarray(rectangle_iou(q[close], g[close]))
        out[owner[close][iou > iou_threshold]] = True
    return out


def top1_accuracy(
    preds_list: Sequence[npt.ArrayLike],
    gts_list: Sequence[npt.ArrayLike],
    *,
    h: float | None = None,
    iou_threshold: float = _IOU_THRESHOLD,
    angle_threshold: float = _ANGLE_THRESHOLD,
) -> float:
    """Share of images whose first (best) prediction is correct; the paper's accuracy.

    Same arguments as :func:`topk_accuracy` with ``k = 1``; an image without a prediction fails.
    """
    return topk_accuracy(
        preds_list,
        gts_list,
        k=1,
        h=h,
        iou_threshold=iou_threshold,
        angle_threshold=angle_threshold,
    )


# --------------------------------------------------------------------------------------------
# affine maps (CONVENTIONS: one 2x3 matrix for the image and its annotations)
# --------------------------------------------------------------------------------------------


def letterbox_matrix(src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """2x3 affine that scales an image of ``src_size`` (width, height) uniformly to fit
    ``dst_size`` and centres it (the rest is padding). Pixel centres map to pixel centres' grid:
    ``x' = s x + t``. Use the same matrix with ``cv2.warpAffine`` and :func:`affine_grasps`."""
    sw, sh = src_size
    dw, dh = dst_size
    if min(sw, sh, dw, dh) <= 0:
        raise ValueError(f"sizes must be positive, got {src_size} -> {dst_size}")
    s = min(dw / sw, dh / sh)
    tx = (dw - s * sw) / 2
    ty = (dh - s * sh) / 2
    return np.array([[s, 0.0, tx], [0.0, s, ty]], np.float64)


def affine_grasps(g: npt.ArrayLike, matrix: npt.ArrayLike) -> np.ndarray:
    """Grasps (N, 5) mapped by a 2x3 affine ``matrix``: centre mapped, ``w`` and ``h`` scaled by
    the lengths of the mapped opening and jaw axes, theta the mapped opening axis' angle. Exact for
    similarities (rotation, uniform scale, translation, flips); for a shear the mapped rectangle
    is a parallelogram and this gives the rectangle with the same axes' lengths."""
    g = as_grasps(g)
    m = np.asarray(matrix, np.float64)
    if m.shape != (2, 3):
        raise ValueError(f"matrix must be 2x3, got shape {m.shape}")
    a = m[:, :2]
    t = g[:, 4].astype(np.float64)
    u = np.stack([np.cos(t), np.sin(t)], 1) @ a.T
    v = np.stack([-np.sin(t), np.cos(t)], 1) @ a.T
    c = g[:, :2].astype(np.float64) @ a.T + m[:, 2]
    out = np.zeros((len(g), 5), np.float64)
    out[:, :2] = c
    out[:, 2] = g[:, 2] * np.linalg.norm(u, axis=1)
    out[:, 3] = g[:, 3] * np.linalg.norm(v, axis=1)
    out32 = out.astype(np.float32)
    out32[:, 4] = normalize_angle(np.arctan2(u[:, 1], u[:, 0]).astype(np.float32))
    return out32


def invert_affine(matrix: npt.ArrayLike) -> np.ndarray:
    """The inverse of a 2x3 affine (as 2x3)."""
    m = np.vstack([np.asarray(matrix, np.float64), [0.0, 0.0, 1.0]])
    return np.linalg.inv(m)[:2]


__all__ += ["letterbox_matrix", "affine_grasps", "invert_affine"]
