"""The random part of the transform: :class:`AugmentOptions` (scale, rotation, shift, flip, in
input pixels), the per-sample generator :func:`sample_rng` and the affine :func:`augment_matrix`
drawn from it. Pure numpy; nothing here reads an image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["AugmentOptions", "augment_matrix", "sample_rng"]


@dataclass(frozen=True)
class AugmentOptions:
    """Random affine augmentation, in input pixels, sampled once per sample and applied to the
    image and the grasps alike.

    Args:
        scale: (low, high) uniform zoom factor (> 0); GKNet's released code: 0.6-1.3.
        rotation: (low, high) uniform rotation in degrees, positive = clockwise on screen
            (image y points down). Default none, as GKNet's released online augmentation.
        shift: the centre moves by uniform ``[-shift, shift] * input_size`` in x and y
            independently (0.25 ~ CenterNet's random centre with a 128 px border at 512).
        flip: probability of a horizontal (left-right) flip.
    """

    scale: tuple[float, float] = (0.6, 1.3)
    rotation: tuple[float, float] = (0.0, 0.0)
    shift: float = 0.25
    flip: float = 0.0

    def __post_init__(self) -> None:
        lo, hi = self.scale
        if not (0 < lo <= hi and math.isfinite(hi)):
            raise ValueError(f"scale must be (low, high) with 0 < low <= high, got {self.scale}")
        if not (self.rotation[0] <= self.rotation[1]) or not all(math.isfinite(r) for r in self.rotation):
            raise ValueError(f"rotation must be (low, high) degrees with low <= high, got {self.rotation}")
        if not (0 <= self.shift <= 1):
            raise ValueError(f"shift must be a fraction of the input size in [0, 1], got {self.shift}")
        if not (0 <= self.flip <= 1):
            raise ValueError(f"flip must be a probability in [0, 1], got {self.flip}")

    @classmethod
    def identity(cls) -> AugmentOptions:
        """Options whose every draw is the identity (for tests and ablations)."""
        return cls(scale=(1.0, 1.0), rotation=(0.0, 0.0), shift=0.0, flip=0.0)


def sample_rng(seed: int, epoch: int, index: int, attempt: int = 0) -> np.random.Generator:
    """The augmentation generator of one sample: ``default_rng([seed, epoch, index(, attempt)])``."""
    entropy = [int(seed), int(epoch), int(index)] + ([int(attempt)] if attempt else [])
    return np.random.default_rng(entropy)


def augment_matrix(rng: np.random.Generator, opts: AugmentOptions, input_size: tuple[int, int]) -> np.ndarray:
    """A random 2x3 affine acting on input pixels: ``x' = T(centre + shift) R S F T(-centre) x``
    (F: the optional left-right flip).

    Draws, always in this order (so streams stay aligned whatever the ranges): scale, rotation,
    shift x, shift y, flip. With :meth:`AugmentOptions.identity` the result is exactly the identity.
    """
    w, h = input_size
    s = float(rng.uniform(opts.scale[0], opts.scale[1]))
    a = math.radians(float(rng.uniform(opts.rotation[0], opts.rotation[1])))
    dx = float(rng.uniform(-opts.shift, opts.shift)) * w
    dy = float(rng.uniform(-opts.shift, opts.shift)) * h
    flip = bool(rng.random() < opts.flip)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    c, si = math.cos(a), math.sin(a)
    f = -1.0 if flip else 1.0
    lin = np.array([[s * c * f, -s * si], [s * si * f, s * c]], np.float64)  # R S F: flip x first
    m = np.zeros((2, 3), np.float64)
    m[:, :2] = lin
    m[:, 2] = np.array([cx + dx, cy + dy]) - lin @ np.array([cx, cy])
    return m
