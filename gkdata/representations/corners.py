"""The corner geometry TlBr, TlBrOri and TlBlBr share: which corner is which (numpy only).

Top-left, defined by the orientation class so that it is unambiguous. For a grasp of class ``c``
(CONVENTIONS.md: ``c = round((theta + pi/2) C / pi) mod C``) take the class angle
``theta1 = c pi / C - pi/2`` and the grasp's angle moved by a multiple of pi to within half a bin
of it, ``theta' = theta1 + fold(theta - theta1)`` (:func:`~gkdata.representations.base.unwrap_to_class`),
with ``u' = (cos theta', sin theta')`` and ``v' = (-sin theta', cos theta')``. In the grasp frame
``(x along u', y along v')``:

* top-left ``tl = c - w/2 u' - h/2 v'`` (CONVENTIONS' corner ``p0`` for every class but 0),
* bottom-left ``bl = c - w/2 u' + h/2 v'`` (``p3``),
* bottom-right ``br = c + w/2 u' + h/2 v'`` (``p2``).

For a horizontal opening (class C/2, ``theta1 = 0``) these are the screen's top-left, bottom-left
and bottom-right corners. For class 0 (vertical opening, ``theta1 = -pi/2``, ``u1`` pointing up the
screen) ``tl`` is the screen's bottom-left corner. The rule matters only in class 0: there the
normalised angle jumps from ``-pi/2 + e`` to ``pi/2 - e`` and CONVENTIONS' ``p0`` jumps to the
opposite corner, while ``theta'`` -- and so ``tl`` -- stays put: one class, one corner.
"""

from __future__ import annotations

import numpy as np

from gkdata.geometry import angle_to_class
from gkdata.representations.base import unwrap_to_class

__all__ = ["class_corners"]


def class_corners(
    grasps: np.ndarray, num_classes: int
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """({"tl", "bl", "br"}: (N, 2) float64 input pixels, theta' (N,) float64, classes (N,)) of grasps
    (N, 5) (module docstring)."""
    g = np.asarray(grasps, np.float64)
    classes = np.asarray(angle_to_class(g[:, 4], num_classes), np.int64).reshape(-1)
    t = unwrap_to_class(g[:, 4], classes, num_classes)
    u = np.stack([np.cos(t), np.sin(t)], -1)
    v = np.stack([-np.sin(t), np.cos(t)], -1)
    c = g[:, 0:2]
    a = 0.5 * g[:, 2:3] * u
    b = 0.5 * g[:, 3:4] * v
    return {"tl": c - a - b, "bl": c - a + b, "br": c + a + b}, t, classes
