"""Resizing a sample to the AJD's square size: image, depths, mask and grasps through ONE affine."""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np
import numpy.typing as npt

from gkdata.geometry import affine_grasps, letterbox_matrix
from gkdata.sample import Sample

#: Version of the resizing (prefilter, interpolation, NaN rule); part of the AJD build parameters,
#: so that a change of it re-resizes every sample instead of copying old ones.
RESIZE_VERSION = 1


def _scale_of(matrix: np.ndarray) -> float:
    return math.sqrt(abs(float(np.linalg.det(np.asarray(matrix, np.float64)[:, :2]))))


def _prefilter(img: np.ndarray, scale: float) -> np.ndarray:
    """Gaussian low-pass before a downscale by ``scale`` < 1 (sigma ``(1/scale - 1) / 2``, odd,
    centred kernel: no shift, so the one affine stays exact); unchanged for ``scale >= 1``."""
    if scale >= 1.0:
        return img
    sigma = (1.0 / scale - 1.0) / 2.0
    return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)


def warp_image(img: np.ndarray, matrix: npt.ArrayLike, size: tuple[int, int]) -> np.ndarray:
    """An RGB (or single-channel) image through a 2x3 affine ``matrix`` to ``size`` (width, height).

    Anti-aliased: a Gaussian prefilter matched to the scale, then ``cv2.warpAffine`` with
    ``INTER_LINEAR`` (``warpAffine`` has no ``INTER_AREA``); padding is 0. Same dtype as ``img``.
    """
    m = np.asarray(matrix, np.float64)
    src = _prefilter(np.ascontiguousarray(img), _scale_of(m))
    return cv2.warpAffine(
        src,
        m,
        (int(size[0]), int(size[1])),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def warp_depth(
    depth: np.ndarray, matrix: npt.ArrayLike, size: tuple[int, int], *, min_valid: float = 0.5
) -> np.ndarray:
    """A depth map (float32 metres, NaN invalid) through ``matrix`` without NaN bleeding.

    Normalised convolution: the depth with invalid pixels set to 0 and the validity (1 / 0) are
    prefiltered and warped alike; the result is their quotient, so a value is a weighted mean of
    valid depths only (never pulled towards 0), and NaN where less than ``min_valid`` of the
    pixel's footprint was valid (holes stay holes, one stray NaN does not grow). Padding is NaN.

    Returns:
        ``(size[1], size[0])`` float32 metres, NaN invalid.
    """
    d = np.asarray(depth, np.float32)
    m = np.asarray(matrix, np.float64)
    valid = np.isfinite(d)
    num = warp_image(np.where(valid, d, np.float32(0.0)).astype(np.float32), m, size)
    den = warp_image(valid.astype(np.float32), m, size)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den
    out[~(den >= min_valid)] = np.nan
    return out.astype(np.float32)


def warp_mask(mask: np.ndarray, matrix: npt.ArrayLike, size: tuple[int, int]) -> np.ndarray:
    """A label mask through ``matrix`` with ``INTER_NEAREST`` (labels never mix); padding 0."""
    return cv2.warpAffine(
        np.ascontiguousarray(mask),
        np.asarray(matrix, np.float64),
        (int(size[0]), int(size[1])),
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def resize_sample(sample: Sample, size: int) -> tuple[Sample, np.ndarray]:
    """The sample letterboxed to ``size x size``: RGB, depths, mask and grasps through ONE affine
    (:func:`gkdata.geometry.letterbox_matrix`); every grasp kept as stored (no dedupe).

    Returns:
        ``(resized sample, matrix)``: matrix 2x3 float64 mapping source pixels to AJD pixels.
    """
    if sample.rgb is None:
        raise ValueError(f"{sample.key}: no RGB image to resize")
    h, w = sample.rgb.shape[:2]
    m = letterbox_matrix((w, h), (size, size))
    dst = (size, size)

    def opt(arr: np.ndarray | None, fn: Callable[..., np.ndarray]) -> np.ndarray | None:
        return None if arr is None else fn(arr, m, dst)

    def grasps(g: np.ndarray | None) -> np.ndarray | None:
        return None if g is None else affine_grasps(g, m)

    out = Sample(
        key=sample.key,
        source=sample.source,
        rgb=warp_image(sample.rgb, m, dst),
        depth=opt(sample.depth, warp_depth),
        stereo_depth=opt(sample.stereo_depth, warp_depth),
        mask=opt(sample.mask, warp_mask),
        grasps=grasps(sample.grasps),
        neg_grasps=grasps(sample.neg_grasps),
        object_id=sample.object_id,
        background=sample.background,
        files=list(sample.files),
        problems=list(sample.problems),
    )
    return out, m
