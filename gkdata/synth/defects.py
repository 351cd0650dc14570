"""The paper's four annotation failures, planted in a share of the Jacquard images."""

from __future__ import annotations

import math

import cv2
import numpy as np


def _defect(kind: str, g: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Apply one of the paper's four annotation failures to grasps ``g``."""
    if len(g) == 0:
        return g
    mo = cv2.moments(mask, binaryImage=True)  # integer sums: the exact mean of the pixels' x and y
    centroid = np.array([mo["m10"] / mo["m00"], mo["m01"] / mo["m00"]])
    if kind == "one_sided":  # dense on one side, missing on the other
        a = rng.uniform(-math.pi, math.pi)
        side = (g[:, :2] - centroid) @ np.array([math.cos(a), math.sin(a)])
        return g[side > 0]
    if kind == "sparse":  # a few grasps on an object with continuous grasp regions
        return g[rng.permutation(len(g))[: max(1, min(3, len(g) // 8))]]
    if kind == "orientation_dependent":  # only one narrow band of orientations
        t0 = float(g[rng.integers(len(g)), 4])
        keep = np.abs(((g[:, 4] - t0 + math.pi / 2) % math.pi) - math.pi / 2) < math.radians(12)
        return g[keep]
    if (
        kind == "implausible"
    ):  # physically implausible grasps mixed in: across empty table, jaws on the object
        n = max(3, len(g) // 3)
        bad = g[rng.integers(len(g), size=n)].copy()
        bad[:, 0:2] += rng.normal(0, 1, (n, 2)) * g[:, 2:3].mean() * 1.5
        bad[:, 2] *= rng.uniform(0.2, 0.5, n)
        return np.concatenate([g, bad.astype(np.float32)])
    raise ValueError(kind)
