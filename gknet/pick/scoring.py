"""Grasp scoring for clutter: which of a detector's candidates to execute (paper, "Bin Picking").

GKNet proposes grasp candidates; in a cluttered bin it cannot tell which one a robot can actually
execute. This module implements the paper's geometric grasp quality score from one top-down depth
image (numpy + OpenCV only, no torch), vectorised over candidates.

Inputs and units:

* ``depth``: ``(H, W)`` float32 metres from the camera, NaN where invalid. The camera looks down,
  so a *larger* depth is *farther* from the camera, i.e. *lower* in the scene.
* ``grasps``: ``(N, 5)`` float32 ``(cx, cy, w, h, theta)`` in the depth image's pixels, as in
  ``../shared/CONVENTIONS.md``: ``u = (cos theta, sin theta)`` the opening axis,
  ``v = (-sin theta, cos theta)`` the jaw axis, keypoints ``lm = c - w/2 u`` and ``rm = c + w/2 u``.
* the support surface (table or bin floor): a :class:`SupportPlane` fitted to the depth image by
  :func:`fit_support_plane` (the default; affine in inverse depth, the exact form of a plane seen
  by a pinhole camera), a constant table depth in metres, or a ``(H, W)`` support depth map.
* a :class:`GripperModel`: finger width and depth and maximum opening, in pixels, or in metres
  with the camera's focal length ``fx`` (pixels), converted at each grasp's centre depth.

The gripper's projection (the paper's Fig. "Simplified 2D gripper model"), in the grasp's frame
``p = c + s u + t v``:

* left finger rectangle:  ``s in [-w/2 - fw, -w/2]``, ``t in [-fd/2, fd/2]``: it starts at ``lm``
  and extends *outward*, away from the centre, by the finger width ``fw``;
* right finger rectangle: ``s in [w/2, w/2 + fw]``, ``t in [-fd/2, fd/2]``: from ``rm`` outward;
* interior (the region between the fingers): ``s in [-w/2, w/2]``, ``t in [-fd/2, fd/2]``.

So the grasp's opening ``w`` is the inner distance between the fingers, the finger width ``fw``
is measured along the opening axis ``u``, and the finger depth ``fd`` (the jaw's extent) along the
jaw axis ``v``. ``fd = None`` in the gripper model takes each grasp's own ``h`` (its jaw size).
:func:`gripper_regions` returns these three rectangles as corners, in the corner order of
``grasps_to_corners``.

Scores, each in ``[0, 1]``:

* collision ``s_c`` (paper eq. "cs"): share of finger-rectangle points whose depth is *larger*
  (strictly, by more than ``collision_margin``) than the depth at the grasp centre ``d(p_c)``:
  free space below the fingertips. 1 = no collision, 0 = both fingers land on something at least
  as high as the grasp point. A NaN pixel, or a point outside the image, is *not* free (unknown
  space is treated as occupied; conservative).
* occupancy ``s_o`` (eq. "os"): share of interior points that lie above the support surface, i.e.
  whose depth is smaller than the support depth *at that point* by more than
  ``support_tolerance`` (the paper compares with ``d_S(p_c)``, the same for a level table; the
  per-point support is right for a tilted one). NaN pixels and points outside the image are *not*
  occupied. An empty gripper (interior over bare table) scores 0.
* height ``s_h = |d(p_c) - d_S(p_c)| / |d_S(p_c)|`` (eq. "hs"): the height of the grasp point
  above the support as a fraction of the camera's distance to the support. It is higher for
  objects standing higher above the support (the top of a heap comes first). It is small in
  practice (a 5 cm object seen from 1 m scores 0.05), so it mostly breaks ties between grasps of
  similar collision and occupancy. As in the paper it takes the absolute value, so a point
  *below* the support (a hole, or depth noise) scores as if it were as far above it.
* total ``s_g = w_c s_c + w_o s_o + w_h s_h`` (paper: all weights 1, :class:`ScoreWeights`).

Sampling: each rectangle is sampled on a fixed regular grid of cell centres (``finger_samples``
and ``interior_samples``, points along ``u`` x points along ``v``), the depth is looked up at the
nearest pixel (integer coordinates are pixel centres), and a "share of pixels" is the share of
grid points. All candidates are scored at once in ``(N, P)`` arrays; with grid cells no larger
than a pixel this equals the pixel share up to boundary rounding (``benchmarks/bench_binpick.py``
compares it with exact per-candidate rasterisation).

Centre depth ``d(p_c)``: the nearest pixel's depth; when that is NaN, the median of the valid
pixels of its 3x3 neighbourhood; when all nine are NaN the candidate is rejected.

Rejected candidates (``valid`` False) keep whatever parts could be computed, and get a ``reason``:
``not_finite`` (a NaN / inf value in the grasp), ``outside_image`` (the centre is not in the
image), ``no_depth_at_centre``, ``no_support_at_centre`` (a support depth map with no valid value
there, or an inverse-depth plane beyond its horizon), ``opening_exceeds_gripper`` (``w`` larger
than the gripper's maximum opening at the grasp's depth). The ranking puts valid candidates first, by ``s_g``
descending, ties in input order (so a detector's best-first order breaks them), then the rejected.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from gkdata.geometry import as_grasps, grasps_to_corners
from gknet.pick.support import Support, fit_support_plane, support_depth_at

__all__ = [
    "GripperModel",
    "ScoreWeights",
    "GraspScores",
    "REASONS",
    "SUPPORT_TOLERANCE",
    "gripper_regions",
    "score_grasps",
    "rect_grid_points",
    "depth_at_points",
]

#: Default margin (metres) by which an interior point must be above the support to count as occupied.
SUPPORT_TOLERANCE = 0.004

#: Reasons a candidate is rejected, in the order they are tested (the first that applies is given).
REASONS = (
    "not_finite",
    "outside_image",
    "no_depth_at_centre",
    "no_support_at_centre",
    "opening_exceeds_gripper",
)


# --------------------------------------------------------------------------------------------
# gripper and support
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GripperModel:
    """A parallel-jaw gripper projected into a top-down image.

    Args:
        finger_width: extent of each finger along the opening axis ``u``.
        finger_depth: extent of each finger (the jaw) along the jaw axis ``v``; ``None`` takes
            each grasp's own ``h``.
        max_opening: the largest opening ``w`` (inner distance between the fingers) the gripper
            can make.
        fx: the camera's focal length in pixels. ``None``: the three lengths are pixels. Given:
            they are metres, converted to pixels at each grasp's centre depth ``d`` (pinhole,
            top-down): ``pixels = metres * fx / d``.

    Defaults are pixels: 10 px fingers, the grasp's own h, 200 px maximum opening (sized for a
    640 x 480 image; give your gripper's numbers).
    """

    finger_width: float = 10.0
    finger_depth: float | None = None
    max_opening: float = 200.0
    fx: float | None = None

    def __post_init__(self) -> None:
        for name in ("finger_width", "finger_depth", "max_opening", "fx"):
            v = getattr(self, name)
            if v is None and name in ("finger_depth", "fx"):
                continue
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float, np.floating, np.integer))
                or not math.isfinite(v)
                or v <= 0
            ):
                raise ValueError(f"GripperModel: {name} must be a finite number > 0; got {v!r}")

    @property
    def unit(self) -> str:
        """``"m"`` when ``fx`` is given, else ``"px"``."""
        return "px" if self.fx is None else "m"

    def in_pixels(
        self, centre_depth: npt.ArrayLike, jaw: npt.ArrayLike
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(finger_width, finger_depth, max_opening)`` in pixels per grasp, each ``(N,)`` float64.

        Args:
            centre_depth: ``(N,)`` metres, the depth each grasp is executed at (used with ``fx``).
            jaw: ``(N,)`` the grasps' ``h`` in pixels (used when ``finger_depth`` is None).
        """
        d = np.asarray(centre_depth, np.float64).reshape(-1)
        h = np.asarray(jaw, np.float64).reshape(-1)
        scale = np.ones_like(d) if self.fx is None else float(self.fx) / d
        fw = self.finger_width * scale
        fd = h.copy() if self.finger_depth is None else self.finger_depth * scale
        return fw, fd, self.max_opening * scale

    def as_dict(self) -> dict[str, float | str | None]:
        return {
            "finger_width": float(self.finger_width),
            "finger_depth": None if self.finger_depth is None else float(self.finger_depth),
            "max_opening": float(self.max_opening),
            "fx": None if self.fx is None else float(self.fx),
            "unit": self.unit,
        }


# --------------------------------------------------------------------------------------------
# regions and sampling
# --------------------------------------------------------------------------------------------


def _region_rects(g: np.ndarray, fw: np.ndarray, fd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left finger, right finger and interior as grasp-layout rectangles (N, 5) float64."""
    t = g[:, 4].astype(np.float64)
    ux, uy = np.cos(t), np.sin(t)
    off = 0.5 * g[:, 2] + 0.5 * fw  # centre of each finger rectangle, along u
    left = np.stack([g[:, 0] - off * ux, g[:, 1] - off * uy, fw, fd, t], 1)
    right = np.stack([g[:, 0] + off * ux, g[:, 1] + off * uy, fw, fd, t], 1)
    inner = np.stack([g[:, 0], g[:, 1], g[:, 2], fd, t], 1)
    return left, right, inner


def gripper_regions(
    grasps: npt.ArrayLike, finger_width: npt.ArrayLike, finger_depth: npt.ArrayLike | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corners of the left finger, right finger and interior rectangles of each grasp.

    Args:
        grasps: ``(N, 5)`` grasps.
        finger_width: pixels along ``u``, a scalar or ``(N,)`` (e.g. ``GraspScores.finger_width_px``).
        finger_depth: pixels along ``v``, a scalar or ``(N,)``; None: each grasp's ``h``.

    Returns:
        ``(left, right, interior)``, each ``(N, 4, 2)`` float32 corners ``(x, y)`` in the order of
        ``grasps_to_corners`` (``p0 = -u -v`` corner first). ``left`` touches ``lm`` with its ``+u``
        edge, ``right`` touches ``rm`` with its ``-u`` edge (module docstring).
    """
    g = as_grasps(grasps).astype(np.float64)
    n = len(g)
    fw = np.broadcast_to(np.asarray(finger_width, np.float64), (n,))
    fd = g[:, 3] if finger_depth is None else np.broadcast_to(np.asarray(finger_depth, np.float64), (n,))
    return tuple(grasps_to_corners(r) for r in _region_rects(g, fw, fd))  # type: ignore[return-value]


def rect_grid_points(rects: np.ndarray, nu: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell-centre grid points of rectangles ``(N, 5)`` (nu cells along the opening, nv along the
    jaws): x, y in pixels, each ``(N, nu * nv)`` float64."""
    fu = (np.arange(nu) + 0.5) / nu - 0.5  # fractions of the extent, in (-1/2, 1/2)
    fv = (np.arange(nv) + 0.5) / nv - 0.5
    su = (rects[:, 2:3] * fu[None, :])[:, :, None]  # (N, nu, 1)
    sv = (rects[:, 3:4] * fv[None, :])[:, None, :]  # (N, 1, nv)
    t = rects[:, 4]
    ux, uy = np.cos(t)[:, None, None], np.sin(t)[:, None, None]
    x = rects[:, 0, None, None] + su * ux - sv * uy
    y = rects[:, 1, None, None] + su * uy + sv * ux
    n = len(rects)
    return x.reshape(n, nu * nv), y.reshape(n, nu * nv)


def depth_at_points(depth: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Nearest-pixel depth of ``depth`` ``(H, W)`` at the points ``x``, ``y`` (pixels, any one shape);
    NaN outside the image or for NaN coordinates."""
    h, w = depth.shape
    with np.errstate(invalid="ignore"):
        ix = np.rint(x)
        iy = np.rint(y)
        inside = (ix >= 0) & (ix <= w - 1) & (iy >= 0) & (iy <= h - 1)
    ixc = np.where(inside, ix, 0).astype(np.intp)
    iyc = np.where(inside, iy, 0).astype(np.intp)
    return np.where(inside, depth[iyc, ixc], np.nan)


def _centre_depth(depth: np.ndarray, cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    """Nearest pixel's depth; NaN there -> median of the valid 3x3 neighbours; NaN if none."""
    d0 = depth_at_points(depth, cx, cy)
    miss = np.isnan(d0)
    if miss.any():
        o = np.array([-1.0, 0.0, 1.0])
        patch = depth_at_points(
            depth, cx[miss][:, None] + np.tile(o, 3)[None, :], cy[miss][:, None] + np.repeat(o, 3)[None, :]
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN patches give NaN, as they should
            d0[miss] = np.nanmedian(patch, axis=1)
    return d0


# --------------------------------------------------------------------------------------------
# scoring
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScoreWeights:
    """Weights of ``s_g = collision * s_c + occupancy * s_o + height * s_h`` (the paper: all 1)."""

    collision: float = 1.0
    occupancy: float = 1.0
    height: float = 1.0

    def __post_init__(self) -> None:
        for name in ("collision", "occupancy", "height"):
            v = getattr(self, name)
            if not math.isfinite(float(v)) or v < 0:
                raise ValueError(f"ScoreWeights: {name} must be a finite number >= 0; got {v!r}")


@dataclass(frozen=True)
class GraspScores:
    """Scores of ``N`` candidates (arrays ``(N,)``, in the candidates' input order).

    ``collision``, ``occupancy``, ``height``, ``total``: ``s_c``, ``s_o``, ``s_h``, ``s_g`` (float64,
    NaN where not computable: no depth at the centre, centre outside the image). ``valid``: bool;
    ``reason``: ``""`` for a valid candidate, else one of :data:`REASONS`. ``ranking``: int64
    indices, valid first by ``s_g`` descending (ties in input order), then the rejected in input
    order. ``centre_depth``, ``support_depth``: ``d(p_c)`` and ``d_S(p_c)`` metres.
    ``finger_width_px``, ``finger_depth_px``, ``max_opening_px``: the gripper at each grasp.
    """

    grasps: np.ndarray
    collision: np.ndarray
    occupancy: np.ndarray
    height: np.ndarray
    total: np.ndarray
    valid: np.ndarray
    reason: tuple[str, ...]
    ranking: np.ndarray
    centre_depth: np.ndarray
    support_depth: np.ndarray
    finger_width_px: np.ndarray
    finger_depth_px: np.ndarray
    max_opening_px: np.ndarray
    weights: ScoreWeights = field(default_factory=ScoreWeights)

    def __len__(self) -> int:
        return len(self.valid)

    @property
    def best(self) -> int | None:
        """Index of the best valid candidate, or None when no candidate is valid."""
        return int(self.ranking[0]) if len(self.ranking) and self.valid[self.ranking[0]] else None

    def regions(self, index: npt.ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`gripper_regions` of the candidates ``index`` (all by default) with this scoring's gripper."""
        idx = np.arange(len(self)) if index is None else np.atleast_1d(np.asarray(index, np.intp))
        return gripper_regions(self.grasps[idx], self.finger_width_px[idx], self.finger_depth_px[idx])


def _region_scores(
    d: np.ndarray,
    gs: np.ndarray,
    fw: np.ndarray,
    fd: np.ndarray,
    d_c: np.ndarray,
    d_s: np.ndarray,
    support: Support,
    collision_margin: float,
    support_tolerance: float,
    finger_samples: tuple[int, int],
    interior_samples: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(s_c, s_o, s_h)`` of grasps ``gs`` (N, 5) from their sampled finger and interior points
    (module docstring), before the invalid ones are masked."""
    h, w = d.shape
    n = len(gs)
    left, right, inner = _region_rects(gs, fw, fd)
    fx_l, fy_l = rect_grid_points(left, *finger_samples)
    fx_r, fy_r = rect_grid_points(right, *finger_samples)
    fxs, fys = np.concatenate([fx_l, fx_r], 1), np.concatenate([fy_l, fy_r], 1)  # (N, Pf)
    ix, iy = rect_grid_points(inner, *interior_samples)  # (N, Pi)
    with np.errstate(invalid="ignore"):
        # NaN compares False: not free
        free = depth_at_points(d, fxs, fys) > (d_c[:, None] + collision_margin)
        s_c = free.mean(axis=1) if n else np.zeros(0)
        under = support_depth_at(support, ix, iy, (h, w))  # (N, Pi) the support below each point
        occupied = depth_at_points(d, ix, iy) < (under - support_tolerance)
        s_o = occupied.mean(axis=1) if n else np.zeros(0)
        s_h = np.abs(d_c - d_s) / np.abs(d_s)
    return s_c, s_o, s_h


def _reasons(
    finite: np.ndarray, inside: np.ndarray, has_depth: np.ndarray, d_s: np.ndarray, too_wide: np.ndarray
) -> np.ndarray:
    """(N,) object array: ``""`` or the first of :data:`REASONS` that applies."""
    reason = np.full(len(finite), "", dtype=object)
    no_support = ~(np.isfinite(d_s) & (d_s > 0))
    for cond, why in (
        (too_wide, REASONS[4]),
        (no_support, REASONS[3]),
        (~has_depth, REASONS[2]),
        (~inside, REASONS[1]),
        (~finite, REASONS[0]),
    ):
        reason[cond] = why  # later assignments win: the first reason of REASONS that applies
    return reason


def _placement(
    d: np.ndarray, g: np.ndarray, support: Support, gripper: GripperModel
) -> tuple[np.ndarray, ...]:
    """Where each grasp lands: (finite, inside the image, the grasps with non-finite rows zeroed,
    the centre depth d(p_c) (NaN off the image or without depth), the support depth there, the
    finger width and depth and the largest opening in pixels at the depth the gripper would be)."""
    h, w = d.shape
    finite = np.isfinite(g).all(axis=1)
    gs = np.where(finite[:, None], g, 0.0)
    cx, cy = gs[:, 0], gs[:, 1]
    inside = finite & (cx >= -0.5) & (cx < w - 0.5) & (cy >= -0.5) & (cy < h - 0.5)
    d_c = np.where(inside, _centre_depth(d, cx, cy), np.nan)
    d_s = support_depth_at(support, cx, cy, (h, w))
    # where the gripper would be (the support where the centre has no depth: it only sizes the drawing)
    exec_depth = np.where(np.isfinite(d_c), d_c, d_s)
    fw, fd, max_open = gripper.in_pixels(
        np.where(np.isfinite(exec_depth) & (exec_depth > 0), exec_depth, np.nan), gs[:, 3]
    )
    return finite, inside, gs, d_c, d_s, np.nan_to_num(fw), np.nan_to_num(fd), max_open


def score_grasps(
    depth: npt.ArrayLike,
    grasps: npt.ArrayLike,
    gripper: GripperModel | None = None,
    *,
    support: Support | None = None,
    weights: ScoreWeights | None = None,
    collision_margin: float = 0.0,
    support_tolerance: float = SUPPORT_TOLERANCE,
    finger_samples: tuple[int, int] = (4, 12),
    interior_samples: tuple[int, int] = (16, 12),
) -> GraspScores:
    """Collision, occupancy and height scores of candidate grasps, and their ranking (module docstring).

    Args:
        depth: ``(H, W)`` float metres, NaN invalid, top-down.
        grasps: ``(N, 5)`` candidates in the depth image's pixels (any order; ties in ``s_g`` keep it).
        gripper: the gripper (default :class:`GripperModel()`).
        support: a :class:`SupportPlane`, a table depth (metres) or an ``(H, W)`` support depth
            map; None fits a plane with :func:`fit_support_plane` (default arguments).
        weights: of ``s_g`` (default all 1).
        collision_margin: a finger point is free when its depth exceeds ``d(p_c)`` by more than
            this, metres (the paper: 0).
        support_tolerance: an interior point is occupied when it is above the support by more
            than this, metres (absorbs sensor noise and the plane fit's residual).
        finger_samples, interior_samples: grid points (along ``u``, along ``v``) per finger and
            for the interior.

    Returns:
        :class:`GraspScores`.
    """
    d = np.asarray(depth, np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W); got shape {d.shape}")
    g32 = as_grasps(grasps)
    g = g32.astype(np.float64)
    n = len(g)
    gripper = GripperModel() if gripper is None else gripper
    weights = ScoreWeights() if weights is None else weights
    for name, s in (("finger_samples", finger_samples), ("interior_samples", interior_samples)):
        if len(s) != 2 or min(int(s[0]), int(s[1])) < 1:
            raise ValueError(f"{name} must be two counts >= 1; got {s!r}")
    if support is None:
        support = fit_support_plane(d)
    finite, inside, gs, d_c, d_s, fw, fd, max_open = _placement(d, g, support, gripper)
    has_depth = np.isfinite(d_c)
    too_wide = gs[:, 2] > max_open

    s_c, s_o, s_h = _region_scores(
        d,
        gs,
        fw,
        fd,
        d_c,
        d_s,
        support,
        collision_margin,
        support_tolerance,
        finger_samples,
        interior_samples,
    )
    s_c = np.where(has_depth, s_c, np.nan)
    s_o = np.where(inside, s_o, np.nan)
    total = weights.collision * s_c + weights.occupancy * s_o + weights.height * s_h

    reason = _reasons(finite, inside, has_depth, d_s, too_wide)
    valid = reason == ""
    key = np.where(valid & np.isfinite(total), total, -np.inf)
    ranking = np.lexsort((np.arange(n), -key, ~valid)).astype(np.int64)
    return GraspScores(
        grasps=g32,
        collision=s_c,
        occupancy=s_o,
        height=s_h,
        total=total,
        valid=valid,
        reason=tuple(str(r) for r in reason),
        ranking=ranking,
        centre_depth=d_c,
        support_depth=d_s,
        finger_width_px=fw,
        finger_depth_px=fd,
        max_opening_px=max_open,
        weights=weights,
    )
