"""The training feed: a torch Dataset over a gkdata store, augmentation through one affine, targets.

Per sample (``GraspDataset[i]``):

1. **Read** the RGB image, the depth map and the grasps of one store sample with
   :meth:`gkdata.store.Store.read`: only those three arrays are decoded (not the stereo depth or
   the mask, which a full ``store[key]`` also inflates).
2. **RG-D** (paper, "Cornell Dataset": the depth channel replaces blue, scaled to the range of the
   colour data, [0, 255]). Depth is scaled per image by robust min-max over its valid pixels:
   ``lo`` / ``hi`` = the ``clip`` and ``1 - clip`` quantiles (0.5 % / 99.5 % by default) of the
   finite depths, taken on a regular grid of about 65k pixels; ``blue = round(255 (d - lo) /
   (hi - lo))`` clipped to [0, 255], so near is dark and far is bright. Invalid depth (NaN, inf)
   becomes ``fill`` (255: as far as the farthest valid depth, i.e. background-like). The scaling
   is computed on the source image, before any augmentation, so a random crop never changes the
   depth values. ``DepthOptions(fixed_range=(near, far))`` uses a fixed range in metres instead.
   Why per image: the paper gives no range and GKNet's published statistics (depth mean 0.20 /
   std 0.09 on AJD) cannot be traced to one; a fixed range needs per-dataset knowledge (Jacquard
   depth spans ~1.40-1.57 m, the GG-CNN Cornell TIFFs ~0.76-2.03 m), a per-image range adapts to
   both and uses all 256 levels. The price: absolute depth is lost (only relative depth is seen).
3. **One affine**: ``matrix = A @ L`` where ``L`` is :func:`gkdata.geometry.letterbox_matrix`
   (source -> ``input_size``, exactly as :mod:`gknet.evaluate` maps grasps) and ``A`` the random
   augmentation in input pixels (an optional left-right flip, scale and rotation about the input
   centre, then a shift); the identity without augmentation. The RG-D image goes through
   ``cv2.warpAffine`` (bilinear; padding RGB 0 and depth ``fill``) and the grasps through
   :func:`gkdata.geometry.affine_grasps` with that same matrix. Downscaling is anti-aliased: an
   integer box reduction (``INTER_AREA``) and/or a Gaussian prefilter of sigma ``(1/s - 1)/2``
   (the rule :mod:`gkdata.curate` uses to build the AJD), folded into the matrix so the mapping
   of source to input pixels stays exactly ``matrix``.
4. **Targets** from the mapped grasps: :func:`gkdata.render.render_targets` then
   :func:`gkdata.render.pad_targets` (first ``max_grasps`` kept grasps, a validity ``mask``).
5. **Whitening**: ``input = (v / 255 - mean) / std`` per channel (a 256-entry lookup table).

Batches: a DataLoader fetches a batch through :meth:`GraspDataset.__getitems__`, which allocates
the batch tensors of the large fields (``input``, ``lm``, ``rm``, ``ct``; in shared memory inside
a worker) and has each example written straight into its slot; :func:`collate` recognises them
and returns those tensors instead of stacking copies. The result is the same as collating
``[dataset[i] for i in items]``. The intermediate images of a sample (RG-D, prefilters, warp) are
per-thread work arrays reused from sample to sample.

Randomness: the augmentation of sample ``i`` in epoch ``e`` uses
``numpy.random.default_rng([seed, e, i])``; nothing uses a global RNG, so a sample is the same
whatever the number of workers or the order in which they fetch. The epoch travels with each
index from :class:`EpochSampler` (items are ``(epoch, index)`` pairs), so persistent workers
see epoch changes too; plain integer indexing uses :meth:`GraspDataset.set_epoch`'s epoch.

Bad samples (unreadable arrays, no depth, sizes that disagree) do not stop an epoch: the sample
is replaced by the next index (``i + 1``, ``i + 2``... with RNG ``[seed, e, i, attempt]``), a
:class:`BadSampleWarning` names the key and the error, and ``dataset.bad_samples`` (per process)
counts them. After ``max_skips`` consecutive failures a :class:`SampleError` is raised: a broken
store fails loudly instead of silently training on nothing.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import threading
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import cv2
import numpy as np
import torch
from torch.utils.data import (
    DataLoader,
    Dataset,
    DistributedSampler,
    Sampler,
    default_collate,
    get_worker_info,
)

from gkdata.geometry import affine_grasps, letterbox_matrix
from gkdata.render import RenderSettings, pad_targets, render_targets
from gkdata.splits import DEFAULT_FRACTIONS, SPLITS, split_of
from gkdata.store import Store, StoreError, open_store

__all__ = [
    "AugmentOptions",
    "DepthOptions",
    "Normalization",
    "PAPER_NORMALIZATION",
    "SampleError",
    "BadSampleWarning",
    "GraspTransform",
    "GraspDataset",
    "EpochSampler",
    "depth_to_uint8",
    "rgd_image",
    "transform_options",
    "augment_matrix",
    "compose_affine",
    "sample_rng",
    "split_keys",
    "compute_normalization",
    "collate",
    "make_loader",
    "set_epoch",
    "worker_init",
]


class SampleError(Exception):
    """A store sample that cannot be turned into a training example (key and reason in the text)."""


class BadSampleWarning(UserWarning):
    """A sample was skipped and replaced by the next one."""


# --------------------------------------------------------------------------------------------
# options
# --------------------------------------------------------------------------------------------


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


class Normalization(NamedTuple):
    """Per-channel whitening of the RG-D input (values in [0, 1]): ``(v - mean) / std``.
    Unpacks as ``mean, std = norm``; :meth:`to_dict` / :meth:`from_dict` for checkpoints."""

    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    @classmethod
    def coerce(cls, value: Normalization | str | Sequence[Sequence[float]] | None) -> Normalization:
        """None -> mean 0, std 1 (input = v / 255); ``"paper-ajd"`` / ``"paper-cornell"`` -> the
        paper's published values (computed with GKNet's own, unknown, depth scaling);
        ``(mean, std)`` -> as given."""
        if value is None:
            return cls((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
        if isinstance(value, str):
            if value not in PAPER_NORMALIZATION:
                raise ValueError(
                    f"unknown normalization {value!r}; expected one of {', '.join(PAPER_NORMALIZATION)} or (mean, std)"
                )
            return PAPER_NORMALIZATION[value]
        mean, std = value
        mean_t = tuple(float(x) for x in mean)
        std_t = tuple(float(x) for x in std)
        if len(mean_t) != 3 or len(std_t) != 3:
            raise ValueError(f"normalization needs 3 means and 3 stds, got {mean_t} / {std_t}")
        if not all(s > 0 and math.isfinite(s) for s in std_t) or not all(math.isfinite(m) for m in mean_t):
            raise ValueError(f"normalization stds must be positive and finite, got {std_t}")
        return cls(mean_t, std_t)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": list(self.mean), "std": list(self.std)}

    @classmethod
    def from_dict(cls, d: dict[str, Sequence[float]]) -> Normalization:
        return cls.coerce((d["mean"], d["std"]))

    def lut(self) -> np.ndarray:
        """(3, 256) float32: the whitened value of each uint8 level, per channel."""
        v = np.arange(256, dtype=np.float64) / 255.0
        m = np.asarray(self.mean, np.float64)[:, None]
        s = np.asarray(self.std, np.float64)[:, None]
        return ((v[None] - m) / s).astype(np.float32)


#: The paper's RG-D statistics (sections "Cornell Dataset" and "Jacquard Dataset"), to 3 decimals
#: as in GKNet's released code.
PAPER_NORMALIZATION: dict[str, Normalization] = {
    "paper-cornell": Normalization((0.850, 0.805, 0.247), (0.104, 0.113, 0.089)),
    "paper-ajd": Normalization((0.711, 0.709, 0.197), (0.060, 0.068, 0.087)),
}


# --------------------------------------------------------------------------------------------
# pure functions: depth -> uint8, RG-D, matrices, warping
# --------------------------------------------------------------------------------------------


class _Scratch(threading.local):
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


def _depth_u8(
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
    return _depth_u8(d, opts)


def _check_rgbd(rgb: np.ndarray, depth: np.ndarray) -> None:
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"depth {depth.shape} and rgb {rgb.shape[:2]} differ in size")


def rgd_image(rgb: np.ndarray, depth: np.ndarray, opts: DepthOptions = DepthOptions()) -> np.ndarray:
    """``(H, W, 3)`` uint8 RG-D at source resolution: R and G of ``rgb``, scaled depth as blue."""
    rgb = np.asarray(rgb)
    _check_rgbd(rgb, depth)
    out = rgb.copy()
    out[:, :, 2] = depth_to_uint8(depth, opts)
    return out


def _rgd_scratch(rgb: np.ndarray, depth: np.ndarray, opts: DepthOptions, scratch: _Scratch) -> np.ndarray:
    """:func:`rgd_image` into this thread's work arrays (valid until the next call)."""
    rgb = np.asarray(rgb)
    _check_rgbd(rgb, depth)
    d = np.asarray(depth, np.float32)
    blue = _depth_u8(d, opts, scratch.get("blue", d.shape), scratch.get("depth_max", d.shape, np.float32))
    out = scratch.get("rgd", rgb.shape)
    np.copyto(out, rgb)
    out[:, :, 2] = blue
    return out


def _mat3(m: np.ndarray) -> np.ndarray:
    return np.vstack([np.asarray(m, np.float64), [0.0, 0.0, 1.0]])


def compose_affine(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """The 2x3 affine ``outer o inner`` (apply ``inner`` first)."""
    return (_mat3(outer) @ _mat3(inner))[:2]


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


def _warp(
    img: np.ndarray,
    matrix: np.ndarray,
    size: tuple[int, int],
    border: tuple[int, int, int],
    antialias: bool,
    scratch: _Scratch | None = None,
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


# --------------------------------------------------------------------------------------------
# the transform: arrays -> training example
# --------------------------------------------------------------------------------------------


#: Input channel order -> the RG-D plane (0 R, 1 G, 2 depth) each input index reads.
_CHANNEL_ORDERS: dict[str, tuple[int, int, int]] = {"RGD": (0, 1, 2), "DGR": (2, 1, 0)}


def transform_options(preprocess: dict[str, Any] | None) -> dict[str, Any]:
    """:class:`GraspTransform` / :class:`GraspDataset` keyword arguments from a checkpoint's
    ``preprocess`` (:mod:`gknet.checkpoint`; None: gknet's own pipeline, i.e. no arguments).
    Raises ValueError / TypeError / KeyError for an unusable one."""
    if preprocess is None:
        return {}
    if not isinstance(preprocess, dict):
        raise TypeError(f"preprocess must be a dict, got {type(preprocess).__name__}")
    d = preprocess.get("depth") or {}
    rng = d.get("fixed_range")
    depth = DepthOptions(
        fixed_range=None if rng is None else (float(rng[0]), float(rng[1])),
        clip=float(d.get("clip", DepthOptions.clip)),
        fill=int(d.get("fill", DepthOptions.fill)),
    )
    channels = str(preprocess.get("channels", "RGD"))
    if channels not in _CHANNEL_ORDERS:
        raise ValueError(f"channels must be one of {', '.join(_CHANNEL_ORDERS)}, got {channels!r}")
    border = preprocess.get("depth_border")
    if border is not None and not 0 <= int(border) <= 255:
        raise ValueError(f"depth_border must be 0-255, got {border!r}")
    return {
        "depth": depth,
        "antialias": bool(preprocess.get("antialias", True)),
        "channels": channels,
        "depth_border": None if border is None else int(border),
    }


class GraspTransform:
    """RGB + depth + grasps of one image -> a training example (tensors). Reads nothing: the
    store-backed :class:`GraspDataset` and any other loader share it.

    Args:
        input_size: side of the square network input, pixels (multiple of ``stride``).
        num_classes: orientation classes C (18 Cornell, 36 AJD).
        stride: output stride R.
        radius: Gaussian radius rule (:class:`gkdata.render.RenderSettings`).
        augment: draw a random affine per sample (needs an ``rng`` at call time).
        aug: augmentation ranges.
        norm: whitening (:meth:`Normalization.coerce`).
        max_grasps: slots of the padded per-grasp targets (128 AJD, 32 Cornell in GKNet).
        depth: depth scaling.
        antialias: prefilter downscales (see :func:`_warp`).
        channels: what input indices 0, 1, 2 hold: ``"RGD"`` (gknet's) or ``"DGR"`` (the GKNet
            release's networks: its RG-D PNGs read by cv2 in BGR order); whitening is by index.
        depth_border: the depth channel's value in the letterbox padding (None: ``depth.fill``;
            the release pads every channel with 0).
    """

    def __init__(
        self,
        *,
        input_size: int = 512,
        num_classes: int = 36,
        stride: int = 4,
        radius: str = "corrected",
        augment: bool = False,
        aug: AugmentOptions = AugmentOptions(),
        norm: Normalization | str | Sequence[Sequence[float]] | None = None,
        max_grasps: int = 128,
        depth: DepthOptions = DepthOptions(),
        antialias: bool = True,
        channels: str = "RGD",
        depth_border: int | None = None,
    ):
        if max_grasps < 1:
            raise ValueError(f"max_grasps must be >= 1, got {max_grasps}")
        self.settings = RenderSettings(
            (int(input_size), int(input_size)), int(num_classes), int(stride), radius
        )
        self.input_size = int(input_size)
        self.augment = bool(augment)
        self.aug = aug
        self.norm = Normalization.coerce(norm)
        self.max_grasps = int(max_grasps)
        self.depth = depth
        self.antialias = bool(antialias)
        if channels not in _CHANNEL_ORDERS:
            raise ValueError(f"channels must be one of {', '.join(_CHANNEL_ORDERS)}, got {channels!r}")
        self.channels = channels
        self.depth_border = int(depth.fill if depth_border is None else depth_border)
        if not 0 <= self.depth_border <= 255:
            raise ValueError(f"depth_border must be 0-255, got {depth_border}")
        self._lut = self.norm.lut()
        self._scratch = _Scratch()

    # -- pickling (DataLoader workers): the per-thread work arrays stay behind --
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_scratch", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._scratch = _Scratch()

    @property
    def heatmap_shapes(self) -> dict[str, tuple[int, int, int]]:
        """Shapes of the ``lm``, ``rm`` and ``ct`` heatmaps of one example."""
        wo, ho = self.settings.output_size
        c = self.settings.num_classes
        return {"lm": (c, ho, wo), "rm": (c, ho, wo), "ct": (1, ho, wo)}

    def matrix(self, src_size: tuple[int, int], rng: np.random.Generator | None) -> np.ndarray:
        """Source ``(width, height)`` -> input pixels: the letterbox, then the augmentation."""
        size = (self.input_size, self.input_size)
        m = letterbox_matrix(src_size, size)
        if self.augment:
            if rng is None:
                raise ValueError("augment=True needs an rng")
            m = compose_affine(augment_matrix(rng, self.aug, size), m)
        return m

    def rgd_input(self, rgb: np.ndarray, depth: np.ndarray, matrix: np.ndarray) -> np.ndarray:
        """``(S, S, 3)`` uint8 RG-D network input before whitening."""
        fill = self.depth_border
        return _warp(
            rgd_image(rgb, depth, self.depth),
            matrix,
            (self.input_size, self.input_size),
            (0, 0, fill),
            self.antialias,
        )

    def _rgd_input_scratch(self, rgb: np.ndarray, depth: np.ndarray, matrix: np.ndarray) -> np.ndarray:
        """:meth:`rgd_input` in this thread's work arrays (valid until the next call)."""
        sc = self._scratch
        fill = self.depth_border
        return _warp(
            _rgd_scratch(rgb, depth, self.depth, sc),
            matrix,
            (self.input_size, self.input_size),
            (0, 0, fill),
            self.antialias,
            sc,
        )

    def whiten(self, img: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``(S, S, 3)`` uint8 -> ``(3, S, S)`` float32 ``(v / 255 - mean) / std`` (a lookup table
        per channel), into ``out`` (a C-contiguous float32 (3, S, S) array) when given."""
        h, w = img.shape[:2]
        if out is None:
            out = np.empty((3, h, w), np.float32)
        elif out.shape != (3, h, w) or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(
                f"whiten: out must be a C-contiguous float32 array of shape {(3, h, w)}, got {out.dtype} {out.shape}"
            )
        sc = self._scratch
        planes = cv2.split(img, [sc.get(f"plane{c}", (h, w)) for c in range(3)])
        for c, src in enumerate(_CHANNEL_ORDERS[self.channels]):  # input index c holds RG-D plane src
            cv2.LUT(planes[src], self._lut[c].reshape(1, 256), dst=out[c])
        return out

    def __call__(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        grasps: np.ndarray,
        *,
        rng: np.random.Generator | None = None,
        out: dict[str, Any] | None = None,
        clear: bool = True,
    ) -> dict[str, Any]:
        """The example. Shapes (S = input size, C classes, Ho = S / R, M = ``max_grasps``, N grasps):

        ``input`` (3, S, S) float32; ``lm``, ``rm`` (C, Ho, Ho) and ``ct`` (1, Ho, Ho) float32
        heatmaps; ``lm_offset`` / ``rm_offset`` / ``ct_offset`` (M, 2) float32;
        ``lm_index`` / ``rm_index`` / ``ct_index`` / ``classes`` (M,) int64; ``mask`` (M,) bool,
        which of the M grasp slots are real; ``matrix`` (2, 3) float64, source -> input pixels;
        ``grasps`` (N, 5) float32, every grasp in input pixels (for evaluation); ``num_kept``,
        ``dropped_collision``, ``dropped_outside`` ints.

        ``out``: ``{"input", "lm", "rm", "ct"}`` C-contiguous float32 tensors (or arrays) of those
        shapes (slots of batch tensors, say) to write the input and heatmaps into; the example
        then holds them (as tensors). The heatmaps are zeroed first unless ``clear=False``, for
        buffers known to be all zero.
        """
        h, w = rgb.shape[:2]
        m = self.matrix((w, h), rng)
        img = self._rgd_input_scratch(rgb, depth, m)
        g = affine_grasps(np.asarray(grasps, np.float32).reshape(-1, 5), m)
        if out is None:
            t = render_targets(g, self.settings)
            x = torch.from_numpy(self.whiten(img))
            heat = {"lm": torch.from_numpy(t.lm), "rm": torch.from_numpy(t.rm), "ct": torch.from_numpy(t.ct)}
        else:
            bufs = {
                k: out[k] if isinstance(out[k], torch.Tensor) else torch.from_numpy(out[k])
                for k in ("input", "lm", "rm", "ct")
            }
            t = render_targets(
                g, self.settings, out=tuple(bufs[k].numpy() for k in ("lm", "rm", "ct")), clear=clear
            )
            self.whiten(img, out=bufs["input"].numpy())
            x = bufs["input"]
            heat = {k: bufs[k] for k in ("lm", "rm", "ct")}
        res: dict[str, Any] = {"input": x}
        for k, v in pad_targets(t, self.max_grasps).items():
            res[k] = heat[k] if k in heat else torch.from_numpy(v)
        res["matrix"] = torch.from_numpy(m)
        res["grasps"] = torch.from_numpy(g)
        res["num_kept"] = t.num_kept
        res["dropped_collision"] = t.dropped_collision
        res["dropped_outside"] = t.dropped_outside
        return res


# --------------------------------------------------------------------------------------------
# the store-backed dataset
# --------------------------------------------------------------------------------------------


def _object_ids(store: Store, keys: Sequence[str]) -> dict[str, str | None]:
    return {k: store.object_id(k) for k in keys}


def split_keys(
    store: Store,
    split: str | None,
    keys: Sequence[str] | None = None,
    *,
    fractions: tuple[float, float, float] = DEFAULT_FRACTIONS,
    image_wise: bool = False,
) -> list[str]:
    """The keys of ``split`` (``train`` / ``val`` / ``test``; None = all) among ``keys`` (default:
    the store's, in store order), object-wise by :func:`gkdata.splits.split_of`.

    Raises:
        ValueError: unknown split; a sample without an object id while ``image_wise`` is False
            (CONVENTIONS.md: object-wise splits refuse without objects; Cornell needs an object map).
    """
    all_keys = list(store.keys) if keys is None else [str(k) for k in keys]
    if keys is not None:
        missing = [k for k in all_keys if k not in store]
        if missing:
            raise KeyError(
                f"{store.path}: no such samples: {', '.join(missing[:5])}"
                + (" ..." if len(missing) > 5 else "")
            )
    if split is None:
        return all_keys
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)} or None")
    objects = _object_ids(store, all_keys)
    if not image_wise:
        lacking = [k for k, o in objects.items() if o is None]
        if lacking:
            raise ValueError(
                f"{store.path}: {len(lacking)} samples have no object id (e.g. {lacking[0]!r}), so an object-wise "
                "split is impossible; give Cornell's z.txt or an object map at ingest, or split image-wise "
                "(gknet train / eval --split-mode image; image_wise_split=True)"
            )
    return [k for k in all_keys if split_of(k, objects[k], fractions) == split]


def _read_arrays(
    store: Store, key: str, depth_array: str, *, writeable: bool = True
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """(rgb, depth, grasps) of one sample, decoding only those arrays (:meth:`Store.read`;
    ``store[key]`` also inflates a Jacquard sample's stereo depth and mask, ~2x the work)."""
    a = store.read(key, ("rgb", depth_array, "grasps"), writeable=writeable)
    return a["rgb"], a[depth_array], a["grasps"]


class GraspDataset(Dataset):
    """Training / evaluation examples from a gkdata store (see the module docstring).

    Args:
        store_path: the store file.
        keys: restrict to these sample keys (default: all, in store order).
        split: ``train`` / ``val`` / ``test`` (object-wise, :func:`split_keys`) or None (all).
        input_size, num_classes, stride, radius, augment, aug, norm, max_grasps, depth,
            antialias: see :class:`GraspTransform`.
        seed: augmentation seed; sample ``i`` of epoch ``e`` uses ``default_rng([seed, e, i])``.
        depth_array: which store array is the depth (``depth``; Jacquard also ``stereo_depth``).
        split_fractions: train / val / test fractions of :func:`gkdata.splits.split_of`.
        image_wise_split: allow splitting samples without object id by key (image-wise).
        max_skips: consecutive bad samples tolerated before :class:`SampleError` is raised.

    Items: ``dataset[i]`` or ``dataset[(epoch, i)]`` -> the :class:`GraspTransform` dict plus
    ``key`` (str) and ``index`` (int, the dataset index actually used). A DataLoader fetches whole
    batches with :meth:`__getitems__` (the same examples, written into batch tensors).

    The store is opened lazily in each process (DataLoader workers open their own handle);
    ``__init__`` opens it only to list keys and object ids, then closes it.
    """

    def __init__(
        self,
        store_path: str | os.PathLike[str],
        keys: Sequence[str] | None = None,
        *,
        split: str | None = None,
        input_size: int = 512,
        num_classes: int = 36,
        stride: int = 4,
        radius: str = "corrected",
        augment: bool = False,
        aug: AugmentOptions = AugmentOptions(),
        norm: Normalization | str | Sequence[Sequence[float]] | None = None,
        max_grasps: int = 128,
        seed: int = 0,
        depth: DepthOptions = DepthOptions(),
        depth_array: str = "depth",
        antialias: bool = True,
        channels: str = "RGD",
        depth_border: int | None = None,
        split_fractions: tuple[float, float, float] = DEFAULT_FRACTIONS,
        image_wise_split: bool = False,
        max_skips: int = 16,
    ):
        self.store_path = os.fspath(store_path)
        self.transform = GraspTransform(
            input_size=input_size,
            num_classes=num_classes,
            stride=stride,
            radius=radius,
            augment=augment,
            aug=aug,
            norm=norm,
            max_grasps=max_grasps,
            depth=depth,
            antialias=antialias,
            channels=channels,
            depth_border=depth_border,
        )
        if depth_array not in ("depth", "stereo_depth"):
            raise ValueError(f"depth_array must be 'depth' or 'stereo_depth', got {depth_array!r}")
        self.depth_array = depth_array
        self.seed = int(seed)
        self.epoch = 0
        self.split = split
        self.max_skips = int(max_skips)
        store = open_store(self.store_path)
        try:
            self.keys: list[str] = split_keys(
                store, split, keys, fractions=split_fractions, image_wise=image_wise_split
            )
            self.source = store.source
        finally:
            store.close()
        if not self.keys:
            raise ValueError(f"{self.store_path}: split {split!r} holds no samples")
        self._store: Store | None = None
        self.bad_samples: dict[str, str] = {}

    # -- pickling: workers get the paths and settings, never an open handle --
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_store"] = None
        return state

    @property
    def settings(self) -> RenderSettings:
        return self.transform.settings

    def open(self) -> Store:
        """This process's store (opened on first use; reopened after a fork)."""
        if self._store is None:
            self._store = open_store(self.store_path)
        return self._store

    def close(self) -> None:
        if self._store is not None:
            self._store.close()
            self._store = None

    def set_epoch(self, epoch: int) -> None:
        """The epoch used by plain integer indexing (``(epoch, i)`` items carry their own)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.keys)

    def load(
        self,
        index: int,
        *,
        epoch: int | None = None,
        attempt: int = 0,
        rng_index: int | None = None,
        out: dict[str, Any] | None = None,
        clear: bool = True,
    ) -> dict[str, Any]:
        """The example of dataset index ``index`` (no bad-sample handling: errors propagate).
        ``out`` / ``clear``: buffers to write the input and heatmaps into (:class:`GraspTransform`)."""
        key = self.keys[index]
        # read-only arrays where that saves a copy: the transform copies rgb into the RG-D image anyway
        rgb, depth, grasps = _read_arrays(self.open(), key, self.depth_array, writeable=False)
        if rgb is None:
            raise SampleError(f"{self.store_path}: sample {key!r} has no rgb image")
        if depth is None:
            raise SampleError(
                f"{self.store_path}: sample {key!r} has no {self.depth_array!r} (RG-D input needs depth)"
            )
        if grasps is None:
            grasps = np.zeros((0, 5), np.float32)
        if depth.shape != rgb.shape[:2]:
            raise SampleError(
                f"{self.store_path}: sample {key!r}: depth {depth.shape} and rgb {rgb.shape[:2]} differ in size"
            )
        e = self.epoch if epoch is None else int(epoch)
        rng = (
            sample_rng(self.seed, e, index if rng_index is None else rng_index, attempt)
            if self.transform.augment
            else None
        )
        ex = self.transform(rgb, depth, grasps, rng=rng, out=out, clear=clear)
        ex["key"] = key
        ex["index"] = int(index)
        return ex

    def __getitem__(self, item: int | tuple[int, int]) -> dict[str, Any]:
        return self._fetch(item)

    def __getitems__(self, items: Sequence[int | tuple[int, int]]) -> list[dict[str, Any]]:
        """The examples of ``items`` at once (what a DataLoader calls for each batch): the same
        examples as ``[self[i] for i in items]``, but their ``input``, ``lm``, ``rm`` and ``ct``
        are written straight into slots of batch tensors, which :func:`collate` then hands out
        without stacking (a copy of ~8 MB per 512 px example saved). Inside a DataLoader worker
        those tensors live in shared memory, as ``default_collate`` allocates its batches."""
        bufs = _batch_buffers(len(items), self.transform)
        return [
            _BatchExample(self._fetch(item, {k: v[j] for k, v in bufs.items()}), bufs, j)
            for j, item in enumerate(items)
        ]

    def _fetch(
        self, item: int | tuple[int, int], out: dict[str, torch.Tensor] | None = None
    ) -> dict[str, Any]:
        """One example with bad-sample replacement (module docstring); ``out``: zeroed buffers."""
        if isinstance(item, tuple):
            epoch, index = int(item[0]), int(item[1])
        else:
            epoch, index = self.epoch, int(item)
        n = len(self.keys)
        if not -n <= index < n:
            raise IndexError(f"index {index} out of range for a dataset of {n} samples")
        index %= n
        last: BaseException | None = None
        for attempt in range(self.max_skips + 1):
            j = (index + attempt) % n
            try:
                # a failed attempt may have drawn into the buffers: later ones clear them
                return self.load(j, epoch=epoch, attempt=attempt, rng_index=index, out=out, clear=attempt > 0)
            except (SampleError, StoreError, OSError, KeyError, ValueError, cv2.error) as exc:
                last = exc
                key = self.keys[j]
                self.bad_samples[key] = f"{type(exc).__name__}: {exc}"
                warnings.warn(
                    f"skipping bad sample {key!r} ({type(exc).__name__}: {exc}); using the next index "
                    f"({len(self.bad_samples)} bad so far in this process)",
                    BadSampleWarning,
                    stacklevel=3,
                )
        raise SampleError(
            f"{self.store_path}: {self.max_skips + 1} consecutive bad samples from index {index}; last: {last}"
        ) from last


# --------------------------------------------------------------------------------------------
# normalisation statistics
# --------------------------------------------------------------------------------------------


def compute_normalization(
    store_path: str | os.PathLike[str],
    keys: Sequence[str] | None = None,
    *,
    input_size: int = 512,
    depth: DepthOptions = DepthOptions(),
    depth_array: str = "depth",
    pixels_per_image: int = 16384,
    max_images: int | None = None,
    image_wise_split: bool = False,
    antialias: bool = True,
) -> Normalization:
    """Per-channel mean and standard deviation of the RG-D inputs (values in [0, 1]).

    Over ``keys`` (default: the store's ``train`` split, object-wise): each image goes through the
    same un-augmented pipeline as :class:`GraspDataset` (RG-D, letterbox to ``input_size``,
    anti-aliased); statistics are taken on a regular grid of about ``pixels_per_image`` pixels of
    each input, padding excluded (pixels whose source position is outside the image). With
    ``max_images``, on that many images evenly spaced over the keys. Population std, accumulated in
    float64. Returns a :class:`Normalization` (``mean, std = ...``); store it with checkpoints.
    """
    store = open_store(store_path)
    try:
        ks = (
            split_keys(store, "train", None, image_wise=image_wise_split)
            if keys is None
            else [str(k) for k in keys]
        )
        if not ks:
            raise ValueError(f"{store_path}: no samples to compute normalization statistics on")
        if max_images is not None and max_images < len(ks):
            pick = np.linspace(0, len(ks) - 1, max(1, int(max_images))).round().astype(int)
            ks = [ks[i] for i in sorted(set(pick.tolist()))]
        tf = GraspTransform(input_size=input_size, depth=depth, antialias=antialias)
        S = int(input_size)
        step = max(1, int(math.sqrt(S * S / max(1, pixels_per_image))))
        grid = np.arange(step // 2, S, step)
        gy, gx = np.meshgrid(grid, grid, indexing="ij")
        total = np.zeros(3, np.float64)
        total_sq = np.zeros(3, np.float64)
        count = 0
        for key in ks:
            rgb, dep, _ = _read_arrays(store, key, depth_array)
            if rgb is None or dep is None or dep.shape != rgb.shape[:2]:
                warnings.warn(
                    f"normalization: skipping sample {key!r} (no rgb or depth, or sizes differ)",
                    BadSampleWarning,
                    stacklevel=2,
                )
                continue
            h, w = rgb.shape[:2]
            m = letterbox_matrix((w, h), (S, S))
            img = tf.rgd_input(rgb, dep, m)
            inv = np.linalg.inv(_mat3(m))[:2]
            sx = inv[0, 0] * gx + inv[0, 1] * gy + inv[0, 2]
            sy = inv[1, 0] * gx + inv[1, 1] * gy + inv[1, 2]
            inside = (sx >= -0.5) & (sx <= w - 0.5) & (sy >= -0.5) & (sy <= h - 0.5)
            v = img[gy[inside], gx[inside]].astype(np.float64) / 255.0  # (P, 3)
            total += v.sum(0)
            total_sq += (v * v).sum(0)
            count += len(v)
    finally:
        store.close()
    if count == 0:
        raise ValueError(f"{store_path}: no usable pixels to compute normalization statistics on")
    mean = total / count
    std = np.sqrt(np.maximum(total_sq / count - mean * mean, 0.0))
    std = np.maximum(std, 1e-6)
    return Normalization(tuple(float(x) for x in mean), tuple(float(x) for x in std))  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# batching and loading
# --------------------------------------------------------------------------------------------

#: fields whose size varies per sample: always kept as lists by :func:`collate`
VARIABLE_FIELDS = ("grasps",)


#: fields that :meth:`GraspDataset.__getitems__` writes into batch tensors (the large ones)
BATCH_FIELDS = ("input", "lm", "rm", "ct")


def _batch_tensor(shape: tuple[int, ...], zero: bool) -> torch.Tensor:
    """A float32 batch tensor, zeroed or not: in shared memory inside a DataLoader worker (as
    ``default_collate`` allocates its batches, so that sending it to the main process copies
    nothing), ordinary memory otherwise."""
    if get_worker_info() is not None:
        try:
            storage = (
                torch.empty(0, dtype=torch.float32)
                ._typed_storage()
                ._new_shared(math.prod(shape), device="cpu")
            )
            t = torch.empty(0, dtype=torch.float32).new(storage).view(shape)
        except (
            AttributeError,
            RuntimeError,
            TypeError,
        ):  # pragma: no cover - private torch API moved: sent by copy then
            pass
        else:
            if zero:
                t.numpy().fill(0)
            return t
    return torch.from_numpy(np.zeros(shape, np.float32) if zero else np.empty(shape, np.float32))


def _batch_buffers(n: int, tf: GraspTransform) -> dict[str, torch.Tensor]:
    """Batch tensors for ``n`` examples of ``tf``: ``input`` (uninitialised: fully written) and
    the zeroed heatmaps."""
    s = tf.input_size
    shapes = {"input": (3, s, s), **tf.heatmap_shapes}
    return {k: _batch_tensor((n, *shapes[k]), zero=k != "input") for k in BATCH_FIELDS}


class _BatchExample(dict):
    """An example from :meth:`GraspDataset.__getitems__`: an ordinary dict whose
    :data:`BATCH_FIELDS` are slot ``slot`` of the batch tensors ``batch_buffers``."""

    def __init__(self, example: dict[str, Any], batch_buffers: dict[str, torch.Tensor], slot: int):
        super().__init__(example)
        self.batch_buffers = batch_buffers
        self.slot = slot


def _shared_fields(batch: Sequence[dict[str, Any]]) -> dict[str, torch.Tensor]:
    """The batch tensors :func:`collate` can hand out as they are: those of a whole
    :meth:`GraspDataset.__getitems__` result, in order, whose examples still hold their slots
    (stacking them would copy the tensor into an equal one)."""
    bufs = getattr(batch[0], "batch_buffers", None)
    if bufs is None:
        return {}
    for j, b in enumerate(batch):
        if getattr(b, "batch_buffers", None) is not bufs or getattr(b, "slot", None) != j:
            return {}
    out = {}
    for name, t in bufs.items():
        if t.shape[0] != len(batch):
            return {}
        if all(
            isinstance(b.get(name), torch.Tensor)
            and b[name].data_ptr() == t[j].data_ptr()
            and b[name].shape == t.shape[1:]
            and b[name].dtype == t.dtype
            and b[name].is_contiguous()
            for j, b in enumerate(batch)
        ):
            out[name] = t
    return out


def collate(batch: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A list of examples -> one batch: same-shape tensors stacked (leading batch axis), numbers
    as a tensor, ``grasps`` (variable N) and strings (``key``) as lists. Examples from
    :meth:`GraspDataset.__getitems__` already hold their large tensors in batch tensors, which
    are returned as they are (the same values as stacking, without the copy).

    Raises:
        ValueError: a fixed-size field whose shapes differ across the batch.
    """
    if not batch:
        raise ValueError("collate: empty batch")
    shared = _shared_fields(batch)
    out: dict[str, Any] = {}
    for name in batch[0]:
        if name in shared:
            out[name] = shared[name]
            continue
        vals = [b[name] for b in batch]
        v0 = vals[0]
        if name in VARIABLE_FIELDS or isinstance(v0, str):
            out[name] = list(vals)
        elif isinstance(v0, torch.Tensor):
            if any(v.shape != v0.shape for v in vals):
                raise ValueError(
                    f"collate: field {name!r} has shapes {sorted({tuple(v.shape) for v in vals})} across the batch"
                )
            # torch's own stacking: inside a DataLoader worker it writes the batch straight into
            # shared memory, saving the copy that sending a private tensor to the main process costs
            out[name] = default_collate(vals)
        elif isinstance(v0, (bool, int, float, np.integer, np.floating)):
            out[name] = torch.tensor(vals)
        else:
            out[name] = list(vals)
    return out


class EpochSampler(Sampler):
    """Yields ``(epoch, index)`` pairs: a permutation from ``torch.Generator(seed, epoch)`` when
    shuffling (the same for a seed and epoch, whatever the workers), in order otherwise; with
    ``distributed``, this rank's share from :class:`torch.utils.data.DistributedSampler`.
    Call :meth:`set_epoch` before each epoch."""

    def __init__(
        self,
        dataset: Dataset,
        *,
        shuffle: bool,
        seed: int = 0,
        distributed: bool = False,
        num_replicas: int | None = None,
        rank: int | None = None,
        drop_last: bool = False,
    ):
        self.n = len(dataset)  # type: ignore[arg-type]
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.epoch = 0
        self.inner: DistributedSampler | None = None
        if distributed:
            self.inner = DistributedSampler(
                dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=drop_last
            )

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if self.inner is not None:
            self.inner.set_epoch(self.epoch)

    def __len__(self) -> int:
        return len(self.inner) if self.inner is not None else self.n

    def __iter__(self) -> Iterator[tuple[int, int]]:
        if self.inner is not None:
            order = list(self.inner)
        elif self.shuffle:
            g = torch.Generator()
            g.manual_seed(
                int(np.random.SeedSequence([self.seed, self.epoch]).generate_state(1, np.uint64)[0] >> 1)
            )
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = list(range(self.n))
        epoch = self.epoch
        for i in order:
            yield (epoch, int(i))


def worker_init(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: one OpenCV thread per worker, the worker's own store handle,
    and the global RNGs seeded from the loader's seed (we use none; third-party code might)."""
    cv2.setNumThreads(1)
    info = get_worker_info()
    if info is None:
        return
    seed = int(info.seed % 2**32)
    np.random.seed(seed)
    import random

    random.seed(seed)
    ds = info.dataset
    if isinstance(ds, GraspDataset):
        ds._store = None  # never share the parent's handle
        ds.open()


def make_loader(
    dataset: GraspDataset,
    batch_size: int,
    *,
    shuffle: bool,
    workers: int = 0,
    seed: int = 0,
    distributed: bool = False,
    num_replicas: int | None = None,
    rank: int | None = None,
    drop_last: bool = False,
    pin_memory: bool = False,
    persistent_workers: bool = True,
    prefetch_factor: int = 2,
    start_method: str = "forkserver",
    collate_fn: Callable[[Sequence[dict[str, Any]]], dict[str, Any]] = collate,
) -> DataLoader:
    """A DataLoader over ``dataset`` with an :class:`EpochSampler` (call :func:`set_epoch` before
    each epoch), an explicit ``torch.Generator(seed)``, :func:`worker_init` and :func:`collate`.
    ``distributed``: each rank gets its share (``num_replicas`` / ``rank`` default to the process
    group's).

    Workers start with ``start_method`` (``forkserver``; ``spawn`` where that is unavailable). Not
    ``fork`` by default: a forked worker inherits whatever locks the parent's threads held at that
    instant (OpenCV's thread pool, OpenMP, HDF5 state of open files), and this project's tests saw
    forked workers deadlock intermittently under load. The price is ~3 s of worker start-up
    (imports) on the first epoch (persistent workers keep it to once) and the usual
    ``if __name__ == "__main__":`` guard in scripts. Pass ``start_method="fork"`` for instant
    start-up when the parent is known to be clean."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    sampler = EpochSampler(
        dataset,
        shuffle=shuffle,
        seed=seed,
        distributed=distributed,
        num_replicas=num_replicas,
        rank=rank,
        drop_last=drop_last,
    )
    g = torch.Generator()
    g.manual_seed(int(seed))
    kw: dict[str, Any] = {}
    if workers > 0:
        methods = multiprocessing.get_all_start_methods()
        ctx = multiprocessing.get_context(start_method if start_method in methods else "spawn")
        kw = {
            "persistent_workers": persistent_workers,
            "prefetch_factor": prefetch_factor,
            "multiprocessing_context": ctx,
        }
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=int(workers),
        collate_fn=collate_fn,
        worker_init_fn=worker_init,
        generator=g,
        drop_last=drop_last,
        pin_memory=pin_memory,
        **kw,
    )


def set_epoch(loader: DataLoader, epoch: int) -> None:
    """Set the epoch of a :func:`make_loader` loader's sampler and dataset."""
    sampler = loader.sampler
    if hasattr(sampler, "set_epoch"):
        sampler.set_epoch(epoch)
    if hasattr(loader.dataset, "set_epoch"):
        loader.dataset.set_epoch(epoch)
