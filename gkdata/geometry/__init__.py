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

The package, by job::

    angles      normalize_angle, angle_diff, angle_to_class, class_to_angle
    rectangles  as_grasps, validate_grasps, grasps <-> corners, grasps <-> keypoints
    metric      grasps_to_polygons, rectangle_iou, the rectangle metric (grasp_correct, grasps_correct,
                topk_accuracy, top1_accuracy)
    affine      letterbox_matrix, affine_grasps, invert_affine
    checks      what they share: checked real arrays, the angle dtype rules, folding, the metric's defaults
"""

from __future__ import annotations

from gkdata.geometry.affine import affine_grasps, invert_affine, letterbox_matrix
from gkdata.geometry.angles import angle_diff, angle_to_class, class_to_angle, normalize_angle
from gkdata.geometry.metric import (
    grasp_correct,
    grasps_correct,
    grasps_to_polygons,
    rectangle_iou,
    top1_accuracy,
    topk_accuracy,
)
from gkdata.geometry.rectangles import (
    as_grasps,
    corners_to_grasps,
    grasps_to_corners,
    grasps_to_keypoints,
    keypoints_to_grasps,
    validate_grasps,
)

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
    "letterbox_matrix",
    "affine_grasps",
    "invert_affine",
]
