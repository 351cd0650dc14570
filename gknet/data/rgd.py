"""RG-D for the training feed: the rule itself is :mod:`gkdata.rgd` (:class:`DepthOptions`,
:func:`depth_to_uint8`, :func:`rgd_image`: import them from there); this module adds the per-thread work
arrays (``FeedScratch``) the transform's images live in, and RG-D into them.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from gkdata.rgd import DepthOptions, check_rgbd, depth_u8

__all__ = ["rgd_into_scratch", "FeedScratch"]


class FeedScratch(threading.local):
    """Work arrays of one thread, reused from sample to sample and never handed out: the
    intermediate images of the transform (fresh multi-megabyte arrays cost page faults on every
    sample, which on some machines take longer than the arithmetic done in them)."""

    def __init__(self) -> None:
        self.bufs: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: Any = np.uint8) -> np.ndarray:
        a = self.bufs.get(name)
        if a is None or a.shape != tuple(shape) or a.dtype != dtype:
            a = self.bufs[name] = np.empty(shape, dtype)
        return a


def rgd_into_scratch(
    rgb: np.ndarray, depth: np.ndarray, opts: DepthOptions, scratch: FeedScratch
) -> np.ndarray:
    """:func:`rgd_image` into this thread's work arrays (valid until the next call)."""
    rgb = np.asarray(rgb)
    check_rgbd(rgb, depth)
    d = np.asarray(depth, np.float32)
    blue = depth_u8(d, opts, scratch.get("blue", d.shape), scratch.get("depth_max", d.shape, np.float32))
    out = scratch.get("rgd", rgb.shape)
    np.copyto(out, rgb)
    out[:, :, 2] = blue
    return out
