"""The procedural objects: a mask and a height map per object kind at a random pose."""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np


def _poly(points: list[tuple[float, float]], cx: float, cy: float, angle: float, scale: float) -> np.ndarray:
    p = np.asarray(points, np.float64) * scale
    c, s = math.cos(angle), math.sin(angle)
    rot = p @ np.array([[c, s], [-s, c]])
    return rot + [cx, cy]


_SHIFT = 4  # sub-pixel vertices (1/16 px)

#: ``(cx, cy, angle, scale)``: where an object lies and how large it is, pixels and radians
Pose = tuple[float, float, float, float]


def _fill(mask: np.ndarray, poly: np.ndarray) -> None:
    cv2.fillPoly(
        mask, [np.round(poly * (1 << _SHIFT)).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=_SHIFT
    )


def _box(mask: np.ndarray, height: np.ndarray, rng: np.random.Generator, pose: Pose, top: float) -> None:
    a, b = rng.uniform(0.6, 1.0), rng.uniform(0.3, 0.6)
    _fill(mask, _poly([(-a, -b), (a, -b), (a, b), (-a, b)], *pose))
    height[mask > 0] = top


def _cylinder(mask: np.ndarray, height: np.ndarray, rng: np.random.Generator, pose: Pose, top: float) -> None:
    cx, cy, _, scale = pose
    r = rng.uniform(0.3, 0.45) * scale
    cv2.circle(mask, (int(round(cx * 16)), int(round(cy * 16))), int(round(r * 16)), 1, -1, shift=4)
    height[mask > 0] = top


def _l_shape(mask: np.ndarray, height: np.ndarray, rng: np.random.Generator, pose: Pose, top: float) -> None:
    t = rng.uniform(0.25, 0.4)
    outline = [
        (-0.8, -0.8),
        (0.8, -0.8),
        (0.8, -0.8 + t * 2),
        (-0.8 + t * 2, -0.8 + t * 2),
        (-0.8 + t * 2, 0.8),
        (-0.8, 0.8),
    ]
    _fill(mask, _poly(outline, *pose))
    height[mask > 0] = top


def _t_shape(mask: np.ndarray, height: np.ndarray, rng: np.random.Generator, pose: Pose, top: float) -> None:
    t = rng.uniform(0.2, 0.35)
    outline = [
        (-0.9, -0.8),
        (0.9, -0.8),
        (0.9, -0.8 + 2 * t),
        (t, -0.8 + 2 * t),
        (t, 0.9),
        (-t, 0.9),
        (-t, -0.8 + 2 * t),
        (-0.9, -0.8 + 2 * t),
    ]
    _fill(mask, _poly(outline, *pose))
    height[mask > 0] = top


def _mug(mask: np.ndarray, height: np.ndarray, rng: np.random.Generator, pose: Pose, top: float) -> None:
    cx, cy, angle, scale = pose
    r = rng.uniform(0.3, 0.42) * scale
    hx = cx + math.cos(angle) * r * 1.15
    hy = cy + math.sin(angle) * r * 1.15
    cv2.ellipse(
        mask,
        (int(round(hx * 16)), int(round(hy * 16))),
        (int(r * 0.45 * 16), int(r * 0.28 * 16)),
        math.degrees(angle),
        0,
        360,
        1,
        max(2, int(r * 0.12)) * 16 // 16,
        shift=4,
    )
    handle = mask.copy()
    cv2.circle(mask, (int(round(cx * 16)), int(round(cy * 16))), int(round(r * 16)), 1, -1, shift=4)
    body = (mask > 0) & ~(handle > 0)
    height[mask > 0] = top * 0.8
    height[body] = top


def _tool(mask: np.ndarray, height: np.ndarray, rng: np.random.Generator, pose: Pose, top: float) -> None:
    a, b = rng.uniform(0.8, 1.1), rng.uniform(0.06, 0.12)
    outline = [
        (-a, -b),
        (a * 0.3, -b),
        (a * 0.3, -b * 2.2),
        (a, -b * 2.2),
        (a, b * 2.2),
        (a * 0.3, b * 2.2),
        (a * 0.3, b),
        (-a, b),
    ]
    _fill(mask, _poly(outline, *pose))
    height[mask > 0] = min(top, 0.03)


#: kind -> the function that draws it into (mask, height), drawing its own sizes from ``rng``
_DRAWERS: dict[str, Callable[[np.ndarray, np.ndarray, np.random.Generator, Pose, float], None]] = {
    "box": _box,
    "cylinder": _cylinder,
    "l_shape": _l_shape,
    "t_shape": _t_shape,
    "mug": _mug,
    "tool": _tool,
}


def draw_shape(
    kind: str, h: int, w: int, rng: np.random.Generator, scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """(mask uint8 0/1, height map float32 metres) of one object at a random pose."""
    cx = rng.uniform(0.38, 0.62) * w
    cy = rng.uniform(0.38, 0.62) * h
    angle = rng.uniform(-math.pi, math.pi)
    mask = np.zeros((h, w), np.uint8)
    height = np.zeros((h, w), np.float32)
    top = float(rng.uniform(0.03, 0.12))
    draw = _DRAWERS.get(kind)
    if draw is None:
        raise ValueError(f"unknown object kind {kind!r}")
    draw(mask, height, rng, (cx, cy, angle, scale), top)
    return mask, height
