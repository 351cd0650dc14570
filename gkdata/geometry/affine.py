"""Affine maps (CONVENTIONS: one 2x3 matrix for the image and its annotations): the letterbox
matrix, grasps through a matrix, and its inverse."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from gkdata.geometry.angles import normalize_angle
from gkdata.geometry.rectangles import as_grasps


def letterbox_matrix(src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """2x3 affine that scales an image of ``src_size`` (width, height) uniformly to fit
    ``dst_size`` and centres it (the rest is padding). Pixel centres map to pixel centres' grid:
    ``x' = s x + t``. Use the same matrix with ``cv2.warpAffine`` and :func:`affine_grasps`."""
    sw, sh = src_size
    dw, dh = dst_size
    if min(sw, sh, dw, dh) <= 0:
        raise ValueError(f"sizes must be positive, got {src_size} -> {dst_size}")
    s = min(dw / sw, dh / sh)
    tx = (dw - s * sw) / 2
    ty = (dh - s * sh) / 2
    return np.array([[s, 0.0, tx], [0.0, s, ty]], np.float64)


def affine_grasps(g: npt.ArrayLike, matrix: npt.ArrayLike) -> np.ndarray:
    """Grasps (N, 5) mapped by a 2x3 affine ``matrix``: centre mapped, ``w`` and ``h`` scaled by
    the lengths of the mapped opening and jaw axes, theta the mapped opening axis' angle. Exact for
    similarities (rotation, uniform scale, translation, flips); for a shear the mapped rectangle
    is a parallelogram and this gives the rectangle with the same axes' lengths."""
    g = as_grasps(g)
    m = np.asarray(matrix, np.float64)
    if m.shape != (2, 3):
        raise ValueError(f"matrix must be 2x3, got shape {m.shape}")
    a = m[:, :2]
    t = g[:, 4].astype(np.float64)
    u = np.stack([np.cos(t), np.sin(t)], 1) @ a.T
    v = np.stack([-np.sin(t), np.cos(t)], 1) @ a.T
    c = g[:, :2].astype(np.float64) @ a.T + m[:, 2]
    out = np.zeros((len(g), 5), np.float64)
    out[:, :2] = c
    out[:, 2] = g[:, 2] * np.linalg.norm(u, axis=1)
    out[:, 3] = g[:, 3] * np.linalg.norm(v, axis=1)
    out32 = out.astype(np.float32)
    out32[:, 4] = normalize_angle(np.arctan2(u[:, 1], u[:, 0]).astype(np.float32))
    return out32


def invert_affine(matrix: npt.ArrayLike) -> np.ndarray:
    """The inverse of a 2x3 affine (as 2x3)."""
    m = np.vstack([np.asarray(matrix, np.float64), [0.0, 0.0, 1.0]])
    return np.linalg.inv(m)[:2]
