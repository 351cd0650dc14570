"""Grasp arrays and their corners and keypoints: checking (N, 5) arrays, grasp <-> corners,
grasp <-> keypoints (lm, rm, ct)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from gkdata.geometry.angles import normalize_angle
from gkdata.geometry.checks import (
    cast_angle,
    real_array,
    wrap64,
)


def _unit_vectors(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 ``u = (ux, uy)`` of *normalised* angles, with ``ux`` clipped to ``>= 0``.

    ``theta`` is normalised in its own dtype first; the clip only matters for the float32 value
    ``-float32(pi/2)``, whose float64 cosine is ``-4.4e-8`` although it stands for ``-pi/2``.
    """
    t = np.asarray(normalize_angle(theta), dtype=np.float64)
    return np.maximum(np.cos(t), 0.0), np.sin(t)


def corners64(
    cx: np.ndarray, cy: np.ndarray, w: np.ndarray, h: np.ndarray, ux: np.ndarray, uy: np.ndarray
) -> np.ndarray:
    """(..., 4, 2) float64 corners p0..p3 from columns of shape (...) and the unit vector ``u``."""
    vx, vy = -uy, ux
    ax, ay = 0.5 * w * ux, 0.5 * w * uy  # w/2 u
    bx, by = 0.5 * h * vx, 0.5 * h * vy  # h/2 v
    xs = np.stack([cx - ax - bx, cx + ax - bx, cx + ax + bx, cx - ax + bx], axis=-1)
    ys = np.stack([cy - ay - by, cy + ay - by, cy + ay + by, cy - ay + by], axis=-1)
    return np.stack([xs, ys], axis=-1)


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
    arr = _grasp_shape(real_array(x, name), name)
    return np.asarray(arr, dtype=np.float32)


def validate_grasps(g: npt.ArrayLike, *, name: str = "grasps") -> None:
    """Check that ``g`` is a valid grasp array; raise ``ValueError`` saying what is wrong.

    Valid means: real numbers of shape ``(N, 5)`` (``N`` may be 0), all finite, ``w >= 0`` and
    ``h >= 0``. ``theta`` may be any finite angle (it is folded where used).

    Raises:
        ValueError: with the shape received, or the first offending row (0-based) and its values.
    """
    arr = _grasp_shape(real_array(g, name), name)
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
    return grasp_corners64(as_grasps(g)).astype(np.float32)


def grasp_corners64(g32: np.ndarray) -> np.ndarray:
    """(N, 4, 2) float64 corners of a float32 ``(N, 5)`` grasp array (normalised theta)."""
    g64 = g32.astype(np.float64)
    ux, uy = _unit_vectors(g32[:, 4])
    return corners64(g64[:, 0], g64[:, 1], g64[:, 2], g64[:, 3], ux, uy)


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
    arr = real_array(c, "corners")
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
    theta = cast_angle(wrap64(np.arctan2(e01[:, 1], e01[:, 0])), np.dtype(np.float32))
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
    lm_arr = real_array(lm, "lm")
    rm_arr = real_array(rm, "rm")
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
    h_arr = real_array(h, "h").astype(np.float64)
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
    out[:, 4] = cast_angle(wrap64(np.arctan2(d[:, 1], d[:, 0])), np.dtype(np.float32))
    return out
