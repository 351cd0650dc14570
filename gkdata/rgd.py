"""RG-D: depth (metres) scaled to an 8-bit channel that replaces blue, R and G kept (the paper,
"Cornell Dataset"; gknet's training input and the GKNet-COCO export use this one rule).

Depth is scaled per image by robust min-max over its valid pixels: ``lo`` / ``hi`` = the ``clip``
and ``1 - clip`` order statistics (0.5 % / 99.5 % by default) of the finite depths, taken on a
regular grid of about ``sample_pixels`` pixels; ``blue = round(255 (d - lo) / (hi - lo))`` clipped
to [0, 255], near dark and far bright; invalid depth (NaN, inf) becomes ``fill`` (255). Or over a
fixed ``(near, far)`` range. numpy + OpenCV only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["DepthOptions", "depth_to_uint8", "rgd_image", "check_rgbd", "depth_u8"]


@dataclass(frozen=True)
class DepthOptions:
    """How depth (metres, NaN invalid) becomes the blue channel (uint8).

    Args:
        fixed_range: ``(near, far)`` metres for a fixed scaling; None (default): per image,
            robust min-max of the valid depths.
        clip: with ``fixed_range=None``, the quantile taken as ``lo`` (and ``1 - clip`` as ``hi``);
            0 = plain min and max.
        fill: value of invalid pixels and of the padding outside the image, 0-255.
        sample_pixels: about how many pixels (a regular grid) the quantiles are taken on.
    """

    fixed_range: tuple[float, float] | None = None
    clip: float = 0.005
    fill: int = 255
    sample_pixels: int = 65536

    def __post_init__(self) -> None:
        r = self.fixed_range
        if r is not None and not (math.isfinite(r[0]) and r[0] < r[1] < math.inf):
            raise ValueError(
                f"depth range must be (near, far) metres with near < far, got {self.fixed_range}"
            )
        if not (0 <= self.clip < 0.5):
            raise ValueError(f"depth clip must be in [0, 0.5), got {self.clip}")
        if not (0 <= int(self.fill) <= 255):
            raise ValueError(f"depth fill must be in [0, 255], got {self.fill}")
        if self.sample_pixels < 1:
            raise ValueError(f"sample_pixels must be >= 1, got {self.sample_pixels}")


def _depth_range(d: np.ndarray, opts: DepthOptions, all_finite: bool = False) -> tuple[float, float] | None:
    """``(lo, hi)`` of the depth scaling (module docstring); None when no pixel is valid.
    ``all_finite``: the caller knows every pixel to be valid."""
    if opts.fixed_range is not None:
        return float(opts.fixed_range[0]), float(opts.fixed_range[1])
    step = max(1, int(math.sqrt(d.size / opts.sample_pixels)))
    sub = d[::step, ::step]
    v = sub.flatten() if all_finite else sub[np.isfinite(sub)]  # a copy: partitioned in place below
    if v.size == 0:
        return None
    if opts.clip <= 0:
        return float(v.min()), float(v.max())
    k1 = int(opts.clip * (v.size - 1))
    k2 = int(math.ceil((1 - opts.clip) * (v.size - 1)))
    # the k2-th smallest, then the k1-th among the k2 below it: the same order statistics as
    # np.partition(v, (k1, k2)), in half its time
    v.partition(k2)
    hi = float(v[k2])
    if k1 >= k2:
        return hi, hi
    low = v[:k2]
    low.partition(k1)
    return float(low[k1]), hi


def depth_u8(
    d: np.ndarray, opts: DepthOptions, out: np.ndarray | None = None, tmp: np.ndarray | None = None
) -> np.ndarray:
    """:func:`depth_to_uint8` of a float32 (H, W) map into ``out`` (uint8, or new), with ``tmp``
    (float32 (H, W)) as work space when given."""
    all_finite = bool(np.isfinite(d).all())  # the usual case: no invalid pixel, one fast pass to know it
    r = _depth_range(d, opts, all_finite)
    if out is None:
        out = np.empty(d.shape, np.uint8)
    if r is None:
        out.fill(opts.fill)
        return out
    lo, hi = r
    if hi > lo:
        a = 255.0 / (hi - lo)
        # max(d, lo) then |a d - a lo| saturated to [0, 255] (NaN comes out 0; overwritten below)
        if d.size == 1:  # OpenCV takes a 1 x 1 array for a scalar (and returns 4 x 1)
            m = np.maximum(d, np.float32(lo))
        else:
            m = cv2.max(d, lo) if tmp is None else cv2.max(d, lo, dst=tmp)
        out = cv2.convertScaleAbs(m, dst=out, alpha=a, beta=-lo * a)
    else:
        out.fill(0)
    if not all_finite:
        np.copyto(out, np.uint8(opts.fill), where=~np.isfinite(d))
    return out


def depth_to_uint8(depth: np.ndarray, opts: DepthOptions = DepthOptions()) -> np.ndarray:
    """Depth ``(H, W)`` float metres (NaN invalid) -> ``(H, W)`` uint8, near dark, far bright.

    See the module docstring for the rule. An image without a valid pixel is all ``fill``; a flat
    one (``hi == lo``) is 0 where valid.
    """
    d = np.asarray(depth, np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {d.shape}")
    return depth_u8(d, opts)


def check_rgbd(rgb: np.ndarray, depth: np.ndarray) -> None:
    """ValueError unless ``rgb`` is (H, W, 3) uint8 and ``depth`` (H, W) of the same size."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"depth {depth.shape} and rgb {rgb.shape[:2]} differ in size")


def rgd_image(rgb: np.ndarray, depth: np.ndarray, opts: DepthOptions = DepthOptions()) -> np.ndarray:
    """``(H, W, 3)`` uint8 RG-D at source resolution: R and G of ``rgb``, scaled depth as blue."""
    rgb = np.asarray(rgb)
    check_rgbd(rgb, depth)
    out = rgb.copy()
    out[:, :, 2] = depth_to_uint8(depth, opts)
    return out
