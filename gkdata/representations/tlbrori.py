"""TlBrOri: TlBr plus a regressed orientation offset, averaged over the two keypoints.

Keypoints ``tl``, ``br`` as :mod:`gkdata.representations.tlbr`, each with one more regressed
channel ``ori`` (``tl_ori``, ``br_ori``): the offset of the grasp's angle from its class angle, in
bins, ``o = (theta' - theta1(c)) / (pi / C)`` in ``[-1/2, 1/2]`` (``theta'`` the angle unwrapped to
its class, :func:`~gkdata.representations.base.unwrap_to_class`). Its ground truth is the same
value at both corner pixels; the paper: "the final offset for grouped grasp candidate will be
computed by averaging the offset predicted for each grasp keypoint".

Rebuild rule: ``theta = theta1 + (o_tl + o_br) / 2 * pi / C``, ``u = (cos theta, sin theta)``,
``v = (-sin theta, cos theta)``, ``d = br - tl``: ``w = d . u``, ``h = d . v``, centre
``(tl + br) / 2``; ``w <= 0`` or ``h <= 0``: invalid. With exact offsets the rectangle is exact.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from gkdata.representations.base import Keypoint, Representation, class_frame
from gkdata.representations.corners import class_corners
from gkdata.representations.tlbr import from_diagonal

__all__ = ["TlBrOri"]


class TlBrOri(Representation):
    """Top-left / bottom-right corners with an orientation offset (module docstring)."""

    name = "tlbrori"
    title = "TlBrOri"
    keypoints = (Keypoint("tl", ("ori",)), Keypoint("br", ("ori",)))
    recovers_h = True
    rebuild_loss = "angle_offset"

    def keypoint_points(
        self, grasps: np.ndarray, num_classes: int, *, mask: np.ndarray | None = None, mask_matrix: Any = None
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        cs, t, classes = class_corners(grasps, num_classes)
        t1, _, _ = class_frame(classes, num_classes)
        o = (t - t1) / (math.pi / num_classes)
        return np.stack([cs["tl"], cs["br"]], 1), np.ones(len(grasps), bool), {"ori": np.stack([o, o], 1)}

    def rebuild(
        self,
        points: np.ndarray,
        classes: np.ndarray,
        extras: dict[str, np.ndarray],
        *,
        num_classes: int,
        h: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        t1, _, _ = class_frame(classes, num_classes)
        t = t1 + extras["ori"].astype(np.float64).mean(axis=1) * (math.pi / num_classes)
        u = np.stack([np.cos(t), np.sin(t)], -1)
        v = np.stack([-np.sin(t), np.cos(t)], -1)
        return from_diagonal(points[:, 0], points[:, 1], t, u, v)
