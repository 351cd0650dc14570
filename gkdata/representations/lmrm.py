"""LmRm: left-middle and right-middle keypoints (GKNet's representation; what the release ships).

``lm = c - w/2 u``, ``rm = c + w/2 u`` (CONVENTIONS.md "Keypoints"), each on the ``C``
orientation-class channels of the grasp's class, plus the centre map ``ct`` used by GKNet's
decoder. The ground truth *is* :func:`gkdata.render.render_targets` (called, never re-implemented:
:attr:`Encoded.targets` holds its :class:`~gkdata.render.Targets`, bit for bit) and the network's
decoder is :func:`gknet.decode.decode` (wrapped by :mod:`gknet.representations`).

Rebuild rule: ``c = (lm + rm) / 2``, ``w = |rm - lm|``, ``theta = angle(rm - lm)`` folded into
[-pi/2, pi/2) (continuous: the class only groups), ``h`` the metric's fixed evaluation height (the
representation holds no jaw size). The numpy :meth:`LmRm.decode` here groups by class, embedding
and the orientation filter ``|fold(theta1 - theta2)| < tau_orient``; it has no centre-map check
(the torch decoder has one; on oracle maps the centre check never rejects a true pair).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gkdata.geometry import grasps_to_keypoints, keypoints_to_grasps
from gkdata.render import RenderSettings, render_targets
from gkdata.representations.base import Encoded, Keypoint, Representation, class_frame

__all__ = ["LmRm"]


class LmRm(Representation):
    """Left-middle / right-middle keypoints (module docstring)."""

    name = "lmrm"
    title = "LmRm"
    keypoints = (Keypoint("lm"), Keypoint("rm"))
    rebuild_loss = "fixed_jaw"

    def __init__(self, *, tau_orient: float = 0.1745) -> None:
        self.tau_orient = tau_orient

    def keypoint_points(
        self, grasps: np.ndarray, num_classes: int, *, mask: np.ndarray | None = None, mask_matrix: Any = None
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        lm, rm, _ = grasps_to_keypoints(grasps)
        pts = np.stack([lm, rm], 1).astype(np.float64)
        return pts, np.ones(len(grasps), bool), {}

    def encode(
        self,
        grasps: np.ndarray,
        settings: RenderSettings,
        *,
        mask: np.ndarray | None = None,
        mask_matrix: Any = None,
    ) -> Encoded:
        """:func:`gkdata.render.render_targets` itself (``targets``), with the per-grasp reasons of
        the generic rule (which equals render_targets' kept mask: checked here)."""
        t = render_targets(grasps, settings)
        enc = super().encode(grasps, settings)
        if not np.array_equal(t.kept, enc.reasons == "kept"):  # the two rules are one (tests show it)
            raise AssertionError("LmRm: the generic collision-free rule disagrees with render_targets")
        enc.targets = t
        return enc

    def channels(self, num_classes: int) -> dict[str, int]:
        return {**super().channels(num_classes), "ct": 1}

    def rebuild(
        self,
        points: np.ndarray,
        classes: np.ndarray,
        extras: dict[str, np.ndarray],
        *,
        num_classes: int,
        h: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        g = keypoints_to_grasps(points[:, 0], points[:, 1], h)
        return g, np.any(points[:, 0] != points[:, 1], axis=1)

    def group_ok(
        self, points: np.ndarray, classes: np.ndarray, extras: dict[str, np.ndarray], *, num_classes: int
    ) -> np.ndarray:
        t1, _, _ = class_frame(classes, num_classes)
        d = points[:, 1] - points[:, 0]
        t2 = np.arctan2(d[:, 1], d[:, 0])
        return np.abs(np.mod(t1 - t2 + np.pi / 2, np.pi) - np.pi / 2) < self.tau_orient
