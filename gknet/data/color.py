"""Colour augmentation as the GKNet release does it (CenterNet's ``color_aug``), on the RG-D input.

Per training sample, after the affine warp and before whitening, on ``v = image / 255`` (float,
not clipped, as the release):

1. **brightness** ``v *= a``, **contrast** ``v = a v + (1 - a) mean(gray)``, **saturation**
   ``v = a v + (1 - a) gray`` (per pixel), each ``a = 1 + U(-0.4, 0.4)``, in a random order
   (the release shuffles them with Python's global RNG; here the order is drawn from the sample's
   own generator). ``gray`` is the luma of the release's array: its RG-D PNG read by OpenCV as
   BGR, i.e. ``0.299 R + 0.587 G + 0.114 D``.
2. **PCA lighting** ``v += eigvec @ (eigval * N(0, 0.1))`` per channel, with the ImageNet colour
   PCA CenterNet uses (:data:`IMAGENET_EIGVAL`, :data:`IMAGENET_EIGVEC`), applied in the
   release's channel order (D, G, R), so its first component lands on depth.

The depth channel: the release treats the three planes alike, so depth is scaled, blended with
the luma and shifted too (``ColorOptions(depth=True)``, its behaviour). ``depth=False`` leaves the
depth plane exactly as it was (R and G only change; the luma still reads all three).

Draws, after the affine's (so turning colour on never changes the geometry a seed gives): the
order of the three (a permutation of 3), the three ``a`` in that order, the three lighting
normals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ColorOptions", "IMAGENET_EIGVAL", "IMAGENET_EIGVEC", "color_augment", "luma"]

#: CenterNet's ImageNet colour PCA (``_eig_val`` / ``_eig_vec`` of its datasets): eigenvalues and,
#: as columns, eigenvectors, in the BGR order of its arrays
IMAGENET_EIGVAL = np.array([0.2141788, 0.01817699, 0.00341571], np.float32)
IMAGENET_EIGVEC = np.array(
    [
        [-0.58752847, -0.69563484, 0.41340352],
        [-0.5832747, 0.00994535, -0.81221408],
        [-0.56089297, 0.71832671, 0.41158938],
    ],
    np.float32,
)

#: luma weights of OpenCV's BGR2GRAY, in our RG-D order (R, G, depth in the blue slot)
_LUMA_RGD = np.array([0.299, 0.587, 0.114], np.float32)


@dataclass(frozen=True)
class ColorOptions:
    """The release's colour augmentation (module docstring).

    Args:
        brightness, contrast, saturation: the ``var`` of each (``a = 1 + U(-var, var)``); 0 turns
            one off. The release: 0.4 each.
        lighting: std of the PCA lighting normals (the release: 0.1); 0 turns it off.
        depth: change the depth channel too (the release: True).
    """

    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.4
    lighting: float = 0.1
    depth: bool = True

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "saturation", "lighting"):
            v = getattr(self, name)
            if not 0 <= v < 1:
                raise ValueError(f"colour augmentation {name} must be in [0, 1), got {v}")


def luma(v: np.ndarray) -> np.ndarray:
    """``(H, W)`` luma of an ``(H, W, 3)`` RG-D float image: ``0.299 R + 0.587 G + 0.114 D``."""
    return v @ _LUMA_RGD


def color_augment(v: np.ndarray, rng: np.random.Generator, opts: ColorOptions) -> np.ndarray:
    """Augment ``v`` (``(H, W, 3)`` float32 RG-D in [0, 1], changed in place and returned); the
    draws come from ``rng`` (module docstring)."""
    depth = v[:, :, 2].copy() if not opts.depth else None
    gray = luma(v)
    gray_mean = float(gray.mean())
    order = rng.permutation(3)
    variances = (opts.brightness, opts.contrast, opts.saturation)
    for which in order:
        a = np.float32(1.0 + rng.uniform(-variances[which], variances[which]))
        if which == 0:  # brightness
            v *= a
        elif which == 1:  # contrast: towards the mean luma
            v *= a
            v += (1.0 - a) * gray_mean
        else:  # saturation: towards each pixel's luma
            v *= a
            v += (1.0 - a) * gray[:, :, None]
    alpha = rng.normal(0.0, 1.0, 3).astype(np.float32) * np.float32(opts.lighting)
    shift_bgr = IMAGENET_EIGVEC @ (IMAGENET_EIGVAL * alpha)  # the release's (D, G, R) channels
    v += shift_bgr[::-1].astype(np.float32)  # -> (R, G, D)
    if depth is not None:
        v[:, :, 2] = depth
    return v
