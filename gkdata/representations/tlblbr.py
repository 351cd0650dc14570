"""TlBlBr: top-left, bottom-left and bottom-right corners, grouped as triplets.

Keypoints ``tl``, ``bl``, ``br`` (:mod:`gkdata.representations.corners`: corners by the class
rule), each on the ``C`` class channels of the grasp's class. Three corners fix the rectangle; the
price is grouping triplets.

Grouping: one peak of each map, all three of one class, embeddings pairwise within ``rho_embed``,
and the geometric constraints of a rectangle of that class (:meth:`TlBlBr.group_ok`), with the
sides ``e_w = br - bl`` (opening side) and ``e_h = bl - tl`` (jaw side):

* right angle at ``bl``: ``|cos angle(e_w, e_h)| < sin(RIGHT_ANGLE_TOL)``, 5 degrees;
* side lengths: ``|e_w| >= MIN_SIDE`` and ``|e_h| >= MIN_SIDE`` (1 input pixel), and the
  handedness of the class frame (``tl`` on the ``-v'`` side: ``cross(e_w, e_h) > 0``);
* the opening side agrees with the class: ``d(angle(e_w), theta1) < pi / 2C + CLASS_TOL`` (5 deg).

The tolerances are ours (the paper gives none). At the oracle level the keypoints are exact to
float32 offsets, so a true triplet meets them to ~1e-5 rad and they never reject one; with the
embeddings uninformative (grouping by geometry alone, ``exclusive`` decoding), candidates are taken
greedily by increasing ``|cos|`` at ``bl`` and each peak used once: what that loses is the
representation's *grouping ambiguity*.

Rebuild rule: ``w = |e_w|``, ``h = |e_h|``, ``theta = angle(e_w)`` folded, centre ``(tl + br) / 2``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from gkdata.representations.base import Keypoint, Representation, class_frame, folded
from gkdata.representations.corners import class_corners

__all__ = ["TlBlBr", "RIGHT_ANGLE_TOL", "CLASS_TOL", "MIN_SIDE"]

RIGHT_ANGLE_TOL = math.radians(5.0)
CLASS_TOL = math.radians(5.0)
MIN_SIDE = 1.0


class TlBlBr(Representation):
    """Top-left / bottom-left / bottom-right corner triplets (module docstring)."""

    name = "tlblbr"
    title = "TlBlBr"
    keypoints = (Keypoint("tl"), Keypoint("bl"), Keypoint("br"))
    recovers_h = True
    rebuild_loss = "rebuild"

    def keypoint_points(
        self, grasps: np.ndarray, num_classes: int, *, mask: np.ndarray | None = None, mask_matrix: Any = None
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        cs, _, _ = class_corners(grasps, num_classes)
        return np.stack([cs["tl"], cs["bl"], cs["br"]], 1), np.ones(len(grasps), bool), {}

    @staticmethod
    def _sides(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        ew = points[:, 2] - points[:, 1]
        eh = points[:, 1] - points[:, 0]
        return ew, eh, np.hypot(ew[:, 0], ew[:, 1]), np.hypot(eh[:, 0], eh[:, 1])

    def group_residual(
        self, points: np.ndarray, classes: np.ndarray, extras: dict[str, np.ndarray], *, num_classes: int
    ) -> np.ndarray:
        ew, eh, w, h = self._sides(points)
        return np.abs(np.sum(ew * eh, axis=1)) / np.maximum(w * h, 1e-12)

    def group_ok(
        self, points: np.ndarray, classes: np.ndarray, extras: dict[str, np.ndarray], *, num_classes: int
    ) -> np.ndarray:
        ew, eh, w, h = self._sides(points)
        cos = self.group_residual(points, classes, extras, num_classes=num_classes)
        cross = ew[:, 0] * eh[:, 1] - ew[:, 1] * eh[:, 0]
        t1, _, _ = class_frame(classes, num_classes)
        te = np.arctan2(ew[:, 1], ew[:, 0])
        dtheta = np.abs(np.mod(te - t1 + math.pi / 2, math.pi) - math.pi / 2)
        return (
            (cos < math.sin(RIGHT_ANGLE_TOL))
            & (w >= MIN_SIDE)
            & (h >= MIN_SIDE)
            & (cross > 0)
            & (dtheta < math.pi / (2 * num_classes) + CLASS_TOL)
        )

    def rebuild(
        self,
        points: np.ndarray,
        classes: np.ndarray,
        extras: dict[str, np.ndarray],
        *,
        num_classes: int,
        h: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        ew, eh, w, hh = self._sides(points)
        c = 0.5 * (points[:, 0] + points[:, 2])
        t = folded(np.arctan2(ew[:, 1], ew[:, 0]))
        g = np.stack([c[:, 0], c[:, 1], w, hh, t], -1).astype(np.float32)
        return g, (w > 0) & (hh > 0)
