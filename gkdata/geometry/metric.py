"""Polygons, their exact IoU (shapely), and the rectangle metric of CONVENTIONS.md (IoU above
0.25 and angle within 30 degrees of some ground-truth rectangle)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import shapely

from gkdata.geometry.angles import angle_diff
from gkdata.geometry.checks import (
    ANGLE_THRESHOLD,
    IOU_THRESHOLD,
    check_positive,
    real_array,
    scalar_or_array,
)
from gkdata.geometry.rectangles import as_grasps, corners64, grasp_corners64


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
    return shapely.polygons(grasp_corners64(g32))


def _rectangles64(x: npt.ArrayLike, name: str) -> np.ndarray:
    arr = real_array(x, name)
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
    corners = corners64(r[..., 0], r[..., 1], r[..., 2], r[..., 3], np.cos(t), np.sin(t))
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
        return scalar_or_array(iou)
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
    return scalar_or_array(iou)


# --------------------------------------------------------------------------------------------
# the rectangle metric
# --------------------------------------------------------------------------------------------


def grasp_correct(
    pred: npt.ArrayLike,
    gts: npt.ArrayLike,
    *,
    h: float | None = None,
    iou_threshold: float = IOU_THRESHOLD,
    angle_threshold: float = ANGLE_THRESHOLD,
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
    p = real_array(pred, "pred").astype(np.float64)
    if p.shape != (5,):
        raise ValueError(f"pred must have shape (5,) (one grasp cx, cy, w, h, theta); got shape {p.shape}")
    g = as_grasps(gts, name="gts")
    if g.shape[0] == 0:
        return False
    if h is not None:
        p = p.copy()
        p[3] = check_positive(h, "h")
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
    iou_threshold: float = IOU_THRESHOLD,
    angle_threshold: float = ANGLE_THRESHOLD,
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
        h = check_positive(h, "h")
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
    iou_threshold: float = IOU_THRESHOLD,
    angle_threshold: float = ANGLE_THRESHOLD,
) -> np.ndarray:
    """:func:`grasp_correct` for many predictions at once: ``preds`` (P, 5), ``gts_list`` one
    (M_i, 5) array per prediction; returns (P,) bool. All candidate pairs of all predictions go
    through one vectorised shapely call, after exact shortcuts that never change an answer (the
    angle test; circumscribed circles apart means IoU 0; IoU <= min(area) / max(area))."""
    p = as_grasps(preds, name="preds").astype(np.float64)
    if len(gts_list) != len(p):
        raise ValueError(f"need one ground-truth array per prediction; got {len(p)} and {len(gts_list)}")
    if h is not None:
        p[:, 3] = check_positive(h, "h")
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
    iou_threshold: float = IOU_THRESHOLD,
    angle_threshold: float = ANGLE_THRESHOLD,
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
