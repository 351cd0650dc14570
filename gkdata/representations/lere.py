"""LeRe: left-edge and right-edge points, where the closing line meets the object's boundary.

Needs the object mask (Jacquard and the AJD have one, Cornell has none: the paper's N/A;
:class:`~gkdata.representations.base.MaskRequiredError`).

Keypoints ``le``, ``re``, each on the ``C`` class channels of the grasp's class. Walking the
closing segment from ``lm`` towards ``rm`` (CONVENTIONS' left-middle and right-middle keypoints)
in steps of :data:`EDGE_STEP` (1/4) source-image pixel, ``le`` is the first point whose nearest
mask pixel (integer coordinates are pixel centres) is on the object; ``re`` the first such point
walking from ``rm`` towards ``lm``. Both lie on the closing line, inside ``[lm, rm]``; a segment
that meets no object pixel has no edge points (the grasp is lost to ``no_edge``). The search runs in
the mask's own pixels (``mask_matrix`` maps them to the network input), the points are then mapped
to the input.

Rebuild rule. The edge points give the object's extent along the closing line -- a *minimum*
opening -- and nothing about the jaw. So: centre ``(le + re) / 2``, ``theta = angle(re - le)``
folded (continuous: no class quantisation), opening ``w = |re - le| + 2 margin``, jaw ``h`` the
metric's fixed evaluation height (as for LmRm: CONVENTIONS fixes the predicted ``h`` to the mean
of the training split). ``margin`` is the clearance a gripper leaves on each side of the object:
like the fixed ``h``, a dataset statistic, the mean of ``(w - |re - le|) / 2`` over the training
grasps (:func:`mean_clearance`; input pixels). A constant would be wrong at every other scale, and
0 would make every rebuilt opening smaller than any annotated one. What the rule cannot give back
-- an annotated opening far from the mean clearance, or a centre off the object's middle along the
line -- is lost to ``opening``; the fixed jaw to ``fixed_jaw``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gkdata.geometry import grasps_to_keypoints, invert_affine
from gkdata.representations.base import Encoded, Keypoint, Representation, class_frame, folded

__all__ = ["LeRe", "EDGE_STEP", "edge_points", "mean_clearance"]

EDGE_STEP = 0.25  # source-image pixels between the points tried along the closing segment


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ m[:, :2].T + m[:, 2]


def edge_points(
    lm: np.ndarray, rm: np.ndarray, mask: np.ndarray, mask_matrix: Any = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(le (N, 2), re (N, 2) float64 input pixels, NaN where none; found (N,) bool) of closing
    segments ``lm -> rm`` (N, 2) input pixels on ``mask`` (H', W') (module docstring)."""
    m = np.eye(2, 3) if mask_matrix is None else np.asarray(mask_matrix, np.float64)
    inv = invert_affine(m)
    a = _apply(inv, np.asarray(lm, np.float64))
    b = _apply(inv, np.asarray(rm, np.float64))
    n = len(a)
    le = np.full((n, 2), np.nan)
    re = np.full((n, 2), np.nan)
    if n == 0:
        return le, re, np.zeros(0, bool)
    length = np.hypot(*(b - a).T)
    steps = np.ceil(length / EDGE_STEP).astype(np.int64) + 1  # points per segment, ends included
    S = int(steps.max())
    j = np.arange(S)[None, :]
    t = j / np.maximum(steps - 1, 1)[:, None]
    live = j < steps[:, None]
    pts = a[:, None, :] + np.minimum(t, 1.0)[..., None] * (b - a)[:, None, :]  # (N, S, 2)
    H, W = mask.shape[:2]
    xi = np.rint(pts[..., 0]).astype(np.int64)
    yi = np.rint(pts[..., 1]).astype(np.int64)
    on = live & (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
    hit = np.zeros(on.shape, bool)
    hit[on] = mask[yi[on], xi[on]] > 0
    found = hit.any(axis=1)
    first = np.argmax(hit, axis=1)
    last = S - 1 - np.argmax(hit[:, ::-1], axis=1)
    rows = np.flatnonzero(found)
    le[rows] = _apply(m, pts[rows, first[rows]])
    re[rows] = _apply(m, pts[rows, last[rows]])
    return le, re, found


def mean_clearance(grasps: np.ndarray, encoded: list[Encoded]) -> float:
    """The mean ``(w - |re - le|) / 2`` (input pixels) over the kept grasps of ``encoded`` (LeRe
    ground truths) whose annotations are ``grasps`` (one (N_i, 5) array per image): the margin."""
    gaps = []
    for g, e in zip(grasps, encoded):
        if e.num_kept:
            d = e.points[:, 1] - e.points[:, 0]
            gaps.append((np.asarray(g, np.float64)[e.grasp_index, 2] - np.hypot(d[:, 0], d[:, 1])) / 2)
    if not gaps:
        raise ValueError("no LeRe ground truth to take the mean clearance from")
    return float(np.concatenate(gaps).mean())


class LeRe(Representation):
    """Left-edge / right-edge points on the object's boundary (module docstring)."""

    name = "lere"
    title = "LeRe"
    keypoints = (Keypoint("le"), Keypoint("re"))
    needs_mask = True
    rebuild_loss = "opening"

    def __init__(self, *, margin: float = 0.0, tau_orient: float = 0.1745) -> None:
        self.margin = margin
        self.tau_orient = tau_orient

    def keypoint_points(
        self, grasps: np.ndarray, num_classes: int, *, mask: np.ndarray | None = None, mask_matrix: Any = None
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        assert mask is not None  # encode() raises MaskRequiredError first
        lm, rm, _ = grasps_to_keypoints(grasps)
        le, re, found = edge_points(lm.astype(np.float64), rm.astype(np.float64), mask, mask_matrix)
        return np.stack([le, re], 1), found, {}

    def rebuild(
        self,
        points: np.ndarray,
        classes: np.ndarray,
        extras: dict[str, np.ndarray],
        *,
        num_classes: int,
        h: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        d = points[:, 1] - points[:, 0]
        span = np.hypot(d[:, 0], d[:, 1])
        c = 0.5 * (points[:, 0] + points[:, 1])
        t = folded(np.arctan2(d[:, 1], d[:, 0]))
        w = span + 2 * self.margin
        g = np.stack([c[:, 0], c[:, 1], w, np.full_like(w, h), t], -1).astype(np.float32)
        return g, (span > 0) & (w > 0)

    def group_ok(
        self, points: np.ndarray, classes: np.ndarray, extras: dict[str, np.ndarray], *, num_classes: int
    ) -> np.ndarray:
        t1, _, _ = class_frame(classes, num_classes)
        d = points[:, 1] - points[:, 0]
        t2 = np.arctan2(d[:, 1], d[:, 0])
        return np.abs(np.mod(t1 - t2 + np.pi / 2, np.pi) - np.pi / 2) < self.tau_orient
