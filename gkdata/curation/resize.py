"""Resizing a sample to the AJD's square size: image, depths, mask and grasps through ONE affine."""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np
import numpy.typing as npt

from gkdata.geometry import affine_grasps, letterbox_matrix
from gkdata.sample import Sample

#: Version of the resizing (prefilter, interpolation, NaN rule, border rule); part of the AJD build
#: parameters, so that a change of it re-resizes every sample instead of copying old ones.
#: 2: pixels inside the source's extent never blend with the zero padding (an upscale's last row
#: and column came out at half brightness); downscales give the same pixels as 1.
#: 3: an upscale by more than 2x keeps its last floor((s-1)/2) rows and columns (they were padding,
#: black, depth invalid); downscales and 2x give the same pixels as 2.
RESIZE_VERSION = 3


def _scale_of(matrix: np.ndarray) -> float:
    return math.sqrt(abs(float(np.linalg.det(np.asarray(matrix, np.float64)[:, :2]))))


def _prefilter(img: np.ndarray, scale: float) -> np.ndarray:
    """Gaussian low-pass before a downscale by ``scale`` < 1 (sigma ``(1/scale - 1) / 2``, odd,
    centred kernel: no shift, so the one affine stays exact); unchanged for ``scale >= 1``."""
    if scale >= 1.0:
        return img
    sigma = (1.0 / scale - 1.0) / 2.0
    return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)


def inside_extent(matrix: npt.ArrayLike, src_hw: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """(size[1], size[0]) bool: the output pixels that show the source image; the rest is padding.

    An output pixel shows the source when its centre maps back (through ``matrix``) into
    ``[-0.5, W - 1/s] x [-0.5, H - 1/s]`` or the source's pixel area ``[-0.5, W - 0.5] x
    [-0.5, H - 0.5]`` (CONVENTIONS: integer coordinates are pixel centres, a pixel covers +-0.5
    around its centre), ``s`` the matrix's scale. The first is the letterbox's content block:
    :func:`gkdata.geometry.letterbox_matrix` maps ``x' = s x + t``, so an image of W pixels covers
    the ``s W`` output pixels from ``t`` on, the last of which maps back to ``W - 1/s``: past
    ``W - 0.5`` once ``s > 2`` (a 3x upscale's last row maps to 127.67 of 128), and that row is
    image (the edge pixel), not padding. For ``s <= 2`` the two agree up to the pixel area."""
    m = np.asarray(matrix, np.float64)
    inv = np.linalg.inv(np.vstack([m, [0.0, 0.0, 1.0]]))[:2]
    h, w = int(src_hw[0]), int(src_hw[1])
    scale = _scale_of(m)
    hi_x, hi_y = max(w - 0.5, w - 1.0 / scale), max(h - 0.5, h - 1.0 / scale)
    xs = np.arange(int(size[0]), dtype=np.float64)
    ys = np.arange(int(size[1]), dtype=np.float64)
    eps = 1e-6
    if inv[0, 1] == 0 and inv[1, 0] == 0:  # axis-aligned (a letterbox): separable
        sx = inv[0, 0] * xs + inv[0, 2]
        sy = inv[1, 1] * ys + inv[1, 2]
        okx = (sx >= -0.5 - eps) & (sx <= hi_x + eps)
        oky = (sy >= -0.5 - eps) & (sy <= hi_y + eps)
        if okx.all() and oky.all():
            return np.ones((len(ys), len(xs)), bool)
        return oky[:, None] & okx[None, :]
    gx, gy = np.meshgrid(xs, ys)
    sx = inv[0, 0] * gx + inv[0, 1] * gy + inv[0, 2]
    sy = inv[1, 0] * gx + inv[1, 1] * gy + inv[1, 2]
    return (sx >= -0.5 - eps) & (sx <= hi_x + eps) & (sy >= -0.5 - eps) & (sy <= hi_y + eps)


def _warp(img: np.ndarray, m: np.ndarray, size: tuple[int, int], flags: int) -> np.ndarray:
    """``cv2.warpAffine`` whose samples near the source's edge replicate the edge pixel (a pixel
    centre inside the extent but past the last centre, ``511.5`` of a 512 px image upscaled 2x,
    never blends with a zero border), and whose output pixels outside the extent are 0."""
    out = cv2.warpAffine(img, m, (int(size[0]), int(size[1])), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    inside = inside_extent(m, img.shape[:2], size)
    if not inside.all():  # a letterbox's padding (none for a square image scaled to a square)
        out[~inside] = 0
    return out


def warp_image(img: np.ndarray, matrix: npt.ArrayLike, size: tuple[int, int]) -> np.ndarray:
    """An RGB (or single-channel) image through a 2x3 affine ``matrix`` to ``size`` (width, height).

    Anti-aliased: a Gaussian prefilter matched to the scale, then ``cv2.warpAffine`` with
    ``INTER_LINEAR`` (``warpAffine`` has no ``INTER_AREA``). An output pixel whose centre maps
    inside the source's extent (:func:`inside_extent`) takes its value from the source alone (the
    edge replicated for the half pixel past the last centre); the rest is padding, 0. Same dtype
    as ``img``.
    """
    m = np.asarray(matrix, np.float64)
    src = _prefilter(np.ascontiguousarray(img), _scale_of(m))
    return _warp(src, m, size, cv2.INTER_LINEAR)


def warp_depth(
    depth: np.ndarray, matrix: npt.ArrayLike, size: tuple[int, int], *, min_valid: float = 0.5
) -> np.ndarray:
    """A depth map (float32 metres, NaN invalid) through ``matrix`` without NaN bleeding.

    Normalised convolution: the depth with invalid pixels set to 0 and the validity (1 / 0) are
    prefiltered and warped alike; the result is their quotient, so a value is a weighted mean of
    valid depths only (never pulled towards 0), and NaN where less than ``min_valid`` of the
    pixel's footprint was valid (holes stay holes, one stray NaN does not grow). Padding (outside
    the source's extent, :func:`inside_extent`) is NaN; the source's edge is never invalidated by it.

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
    """A label mask through ``matrix`` with ``INTER_NEAREST`` (labels never mix); the source's
    edge replicated inside its extent, padding 0 (as :func:`warp_image`)."""
    return _warp(np.ascontiguousarray(mask), np.asarray(matrix, np.float64), size, cv2.INTER_NEAREST)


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
