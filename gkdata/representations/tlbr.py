"""TlBr: top-left and bottom-right corners; the edge slope from the orientation class.

Keypoints ``tl``, ``br`` (:mod:`gkdata.representations.corners`: top-left by the class rule), each
on the ``C`` class channels of the grasp's class. Two opposite corners fix the diagonal but not the
slope of the sides (paper: "no unique bounding box due to the unknown slope"), so the rebuild takes
the slope from the class:

Rebuild rule: ``theta = theta1(c) = c pi / C - pi/2``, ``u1 = (cos theta1, sin theta1)``,
``v1 = (-sin theta1, cos theta1)``, ``d = br - tl``: ``w = d . u1``, ``h = d . v1``, centre
``(tl + br) / 2``; a pair with ``w <= 0`` or ``h <= 0`` is no rectangle of that class (invalid). The
angle is quantised to the bin centre (error up to ``pi / 2C``: 2.5 deg at 36 classes, 5 deg at
18), and the sides inherit it: with ``theta = theta1 + e``, ``d . u1 = w cos e - h sin e`` and
``d . v1 = w sin e + h cos e``; a grasp whose rebuilt rectangle fails the metric against itself is
lost to ``angle_class``. ``h`` is recovered (the metric uses it, not a fixed height).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gkdata.representations.base import Keypoint, Representation, class_frame, folded
from gkdata.representations.corners import class_corners

__all__ = ["TlBr", "from_diagonal"]


class TlBr(Representation):
    """Top-left / bottom-right corners, slope from the class (module docstring)."""

    name = "tlbr"
    title = "TlBr"
    keypoints = (Keypoint("tl"), Keypoint("br"))
    recovers_h = True
    rebuild_loss = "angle_class"

    def keypoint_points(
        self, grasps: np.ndarray, num_classes: int, *, mask: np.ndarray | None = None, mask_matrix: Any = None
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        cs, _, _ = class_corners(grasps, num_classes)
        return np.stack([cs["tl"], cs["br"]], 1), np.ones(len(grasps), bool), {}

    def rebuild(
        self,
        points: np.ndarray,
        classes: np.ndarray,
        extras: dict[str, np.ndarray],
        *,
        num_classes: int,
        h: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        t1, u1, v1 = class_frame(classes, num_classes)
        return from_diagonal(points[:, 0], points[:, 1], t1, u1, v1)


def from_diagonal(
    tl: np.ndarray, br: np.ndarray, theta: np.ndarray, u: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Grasps (K, 5) float32 and valid (K,) from the diagonal ``tl -> br`` and the side frame."""
    d = br - tl
    w = np.sum(d * u, axis=1)
    h = np.sum(d * v, axis=1)
    c = 0.5 * (tl + br)
    g = np.stack([c[:, 0], c[:, 1], w, h, folded(theta)], -1).astype(np.float32)
    return g, (w > 0) & (h > 0)
