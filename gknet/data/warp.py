"""Affine matrices and the anti-aliased ``cv2.warpAffine`` that maps an RG-D image by one of them
(the package docstring, step 3): :func:`compose_affine` and ``warp_image``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .rgd import FeedScratch

__all__ = ["compose_affine", "mat3", "warp_image"]


def mat3(m: np.ndarray) -> np.ndarray:
    """A 2x3 affine matrix as its 3x3 homogeneous form (float64, last row ``0 0 1``)."""
    return np.vstack([np.asarray(m, np.float64), [0.0, 0.0, 1.0]])


def compose_affine(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """The 2x3 affine ``outer o inner`` (apply ``inner`` first)."""
    return (mat3(outer) @ mat3(inner))[:2]


def warp_image(
    img: np.ndarray,
    matrix: np.ndarray,
    size: tuple[int, int],
    border: tuple[int, int, int],
    antialias: bool,
    scratch: FeedScratch | None = None,
) -> np.ndarray:
    """``cv2.warpAffine`` of a uint8 image by ``matrix`` (source -> output pixels), anti-aliased
    for downscales: an integer ``INTER_AREA`` reduction by ``k = floor(1 / s)`` (its own pixel
    grid folded into the matrix), then a Gaussian of sigma ``(1 / s' - 1) / 2`` for what is left.
    With ``scratch``, every image (the result too) is one of its work arrays."""
    m = np.asarray(matrix, np.float64)

    def buf(name: str, hw: tuple[int, int]) -> np.ndarray | None:
        return None if scratch is None else scratch.get(name, hw + img.shape[2:], img.dtype)

    if antialias:
        s = math.sqrt(abs(float(np.linalg.det(m[:, :2]))))
        h, w = img.shape[:2]
        k = int(1.0 / s + 1e-9) if s > 0 else 1
        if k >= 2 and w // k >= 1 and h // k >= 1:
            w2, h2 = w // k, h // k
            img = cv2.resize(img, (w2, h2), dst=buf("warp_area", (h2, w2)), interpolation=cv2.INTER_AREA)
            fx, fy = w / w2, h / h2  # cv2.resize: src = (dst + 0.5) * f - 0.5
            to_src = np.array([[fx, 0.0, 0.5 * fx - 0.5], [0.0, fy, 0.5 * fy - 0.5]])
            m = compose_affine(m, to_src)
            s = math.sqrt(abs(float(np.linalg.det(m[:, :2]))))
        if s < 1.0 - 1e-6:
            sigma = (1.0 / s - 1.0) / 2.0
            img = cv2.GaussianBlur(
                img,
                (0, 0),
                dst=buf("warp_blur", img.shape[:2]),
                sigmaX=sigma,
                sigmaY=sigma,
                borderType=cv2.BORDER_REFLECT,
            )
    return cv2.warpAffine(
        img,
        m,
        (int(size[0]), int(size[1])),
        dst=buf("warp_out", (int(size[1]), int(size[0]))),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=border,
    )
