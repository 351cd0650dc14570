"""Choosing the grasp to execute over time: static selection and the paper's dynamic grasp tracker.

Paper, "Static Grasping": the executed grasp is the candidate with the highest confidence.
:func:`select_static` adds the check a robot needs: both keypoints (``lm`` and ``rm``, where the
fingers close) inside the image with a margin, so that the grasp was actually seen.

Paper, "Dynamic Grasping" (detection-based tracking for a moving object): the first frame takes the
top-1 candidate; every later frame takes, among the top 5, the candidate closest to the grasp
selected at the previous frame, if it is closer than ``tau_close``; otherwise the previous grasp
stays the target ("the gripper has occluded the object"). :class:`DynamicSelector` implements that
as a small deterministic state machine with an explicit :meth:`DynamicSelector.reset`.

Distance (the paper says "Euclidean distance" without defining the angle's share). Here, between a
candidate ``g`` and the target ``t``::

    dist(g, t) = sqrt(|c_g - c_t|^2 + (lambda * angle_diff(theta_g, theta_t))^2)     pixels

with ``angle_diff`` the half-turn periodic difference of CONVENTIONS.md (in ``[0, pi/2]``
radians, so a grasp and its half-turn are the same grasp) and ``lambda`` the ``angle_weight`` in
pixels per radian. By default ``lambda = w_t / 2``, half the target's opening: then
``lambda * angle_diff`` is the arc each keypoint travels when the grasp turns about its centre, and
``dist`` approximates how far the fingers' contact points move, mixing translation and rotation in
one physical unit. ``angle_weight = 0`` gives the centre distance alone.

Both functions take grasps ``(N, 5)`` in image pixels and their detector scores ``(N,)`` (higher
is better; None: the grasps are taken to be in best-first order). Ties keep the input order.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from gkdata.geometry import angle_diff, as_grasps, grasps_to_keypoints

__all__ = ["select_static", "DynamicSelector", "best_first", "grasp_distance"]


def best_first(grasps: npt.ArrayLike, scores: npt.ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(grasps (N, 5) float32, order (N,) int64)``: indices by score descending, ties (and
    ``scores=None``) in input order. NaN scores go last."""
    g = as_grasps(grasps)
    if scores is None:
        return g, np.arange(len(g), dtype=np.int64)
    s = np.asarray(scores, np.float64).reshape(-1)
    if len(s) != len(g):
        raise ValueError(f"need one score per grasp; got {len(g)} grasps and {len(s)} scores")
    key = np.where(np.isnan(s), -np.inf, s)
    return g, np.lexsort((np.arange(len(g)), -key)).astype(np.int64)


def grasp_distance(
    grasps: npt.ArrayLike, target: npt.ArrayLike, angle_weight: float | None = None
) -> np.ndarray:
    """``(N,)`` float64 distances (pixels) of grasps to one target grasp (module docstring).

    Args:
        grasps: ``(N, 5)``.
        target: ``(5,)`` the previously selected grasp.
        angle_weight: pixels per radian of angle difference; None: half the target's opening.
    """
    g = as_grasps(grasps).astype(np.float64)
    t = np.asarray(target, np.float64).reshape(5)
    lam = 0.5 * t[2] if angle_weight is None else float(angle_weight)
    dc = np.hypot(g[:, 0] - t[0], g[:, 1] - t[1])
    da = np.asarray(angle_diff(g[:, 4], np.full(len(g), t[4])), np.float64)
    return np.hypot(dc, lam * da)


def select_static(
    grasps: npt.ArrayLike, scores: npt.ArrayLike | None, image_size: tuple[int, int], margin: float = 0.0
) -> int | None:
    """Index of the highest-scoring candidate whose ``lm`` and ``rm`` keypoints both lie inside the
    image, at least ``margin`` pixels from its border; None when no candidate does.

    Args:
        grasps: ``(N, 5)``.
        scores: ``(N,)`` detector scores (higher better), or None for best-first input.
        image_size: ``(width, height)`` pixels; inside means ``margin <= x <= width - 1 - margin``
            and the same for ``y`` (integer coordinates are pixel centres).
        margin: pixels, >= 0.
    """
    width, height = int(image_size[0]), int(image_size[1])
    if margin < 0 or not math.isfinite(margin):
        raise ValueError(f"margin must be a finite number >= 0; got {margin!r}")
    g, order = best_first(grasps, scores)
    if len(g) == 0:
        return None
    lm, rm, _ = grasps_to_keypoints(g)

    def ok(p: np.ndarray) -> np.ndarray:
        return (
            (p[:, 0] >= margin)
            & (p[:, 0] <= width - 1 - margin)
            & (p[:, 1] >= margin)
            & (p[:, 1] <= height - 1 - margin)
        )

    inside = ok(lm) & ok(rm) & np.isfinite(g).all(axis=1)
    hits = order[inside[order]]
    return int(hits[0]) if len(hits) else None


class DynamicSelector:
    """The paper's grasp selection for a moving object (module docstring), one frame at a time.

    Args:
        tau_close: a candidate replaces the target when its distance is *below* this, pixels.
        angle_weight: lambda of the distance, pixels per radian; None: half the target's opening.
        top: how many of each frame's best candidates are compared (the paper: 5).

    State: ``target`` (the selected grasp, ``(5,)`` float32, or None before the first candidate),
    ``frame`` (updates since the reset), ``last_index`` (index, in the last frame's grasps, of the
    candidate taken, or None when the target was held), ``held`` (the last update kept the previous
    target: no candidate close enough, or no candidate at all, e.g. occlusion), ``last_distance``.
    The same frames give the same targets: nothing is random.
    """

    def __init__(self, tau_close: float, angle_weight: float | None = None, top: int = 5) -> None:
        if not (isinstance(tau_close, (int, float)) and math.isfinite(tau_close) and tau_close > 0):
            raise ValueError(f"tau_close must be a finite number of pixels > 0; got {tau_close!r}")
        if angle_weight is not None and not (math.isfinite(angle_weight) and angle_weight >= 0):
            raise ValueError(f"angle_weight must be a finite number >= 0 or None; got {angle_weight!r}")
        if isinstance(top, bool) or not isinstance(top, (int, np.integer)) or top < 1:
            raise ValueError(f"top must be an integer >= 1; got {top!r}")
        self.tau_close = float(tau_close)
        self.angle_weight = None if angle_weight is None else float(angle_weight)
        self.top = int(top)
        self.reset()

    def reset(self) -> None:
        """Forget the target: the next frame starts a new round (takes its top-1)."""
        self.target: np.ndarray | None = None
        self.frame = 0
        self.last_index: int | None = None
        self.held = False
        self.last_distance: float | None = None

    def update(self, grasps: npt.ArrayLike, scores: npt.ArrayLike | None = None) -> np.ndarray | None:
        """Take one frame's candidates; returns the target grasp ``(5,)`` float32 (a copy), or None
        while there has never been a candidate.

        First frame with candidates: the top-1 by score. Later: among the ``top`` best, the one
        with the smallest distance to the target (ties: the better score) if below ``tau_close``;
        otherwise, or for a frame without candidates, the target is held.
        """
        g, order = best_first(grasps, scores)
        order = order[np.isfinite(g[order]).all(axis=1)]
        self.frame += 1
        self.last_index, self.held, self.last_distance = None, False, None
        if self.target is None:
            if len(order):
                self.last_index = int(order[0])
                self.target = g[self.last_index].copy()
            return None if self.target is None else self.target.copy()
        cand = order[: self.top]
        if len(cand):
            dist = grasp_distance(g[cand], self.target, self.angle_weight)
            j = int(np.argmin(dist))  # first minimum: the better-scored of equally close candidates
            if dist[j] < self.tau_close:
                self.last_index, self.last_distance = int(cand[j]), float(dist[j])
                self.target = g[self.last_index].copy()
                return self.target.copy()
            self.last_distance = float(dist[j])
        self.held = True
        return self.target.copy()
