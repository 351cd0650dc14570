""":class:`GraspTransform`: RGB + depth + grasps of one image -> one training example (RG-D, one
affine for image and grasps, targets, whitening: the package docstring, steps 2-5), and
:func:`transform_options`, its keyword arguments from a checkpoint's ``preprocess``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import torch

from gkdata.geometry import affine_grasps, letterbox_matrix
from gkdata.render import RenderSettings, pad_targets, render_targets
from gkdata.rgd import DepthOptions, rgd_image

from .augment import AugmentOptions, augment_matrix
from .color import ColorOptions, color_augment
from .normalization import Normalization
from .rgd import FeedScratch, rgd_into_scratch
from .warp import compose_affine, warp_image

__all__ = ["GraspTransform", "transform_options"]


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
        antialias: prefilter downscales (see :func:`warp_image`).
        channels: what input indices 0, 1, 2 hold: ``"RGD"`` (gknet's) or ``"DGR"`` (the GKNet
            release's networks: its RG-D PNGs read by cv2 in BGR order); whitening is by index.
        depth_border: the depth channel's value in the letterbox padding (None: ``depth.fill``;
            the release pads every channel with 0).
        color: the release's colour augmentation (:mod:`gknet.data.color`), applied with
            ``augment`` after the warp, before whitening; None: off.
    """

    def __init__(
        self,
        *,
        input_size: int = 512,
        num_classes: int = 36,
        stride: int = 4,
        radius: str = "corrected",
        augment: bool = False,
        aug: AugmentOptions = AugmentOptions(),  # noqa: B008 (frozen dataclass)
        norm: Normalization | str | Sequence[Sequence[float]] | None = None,
        max_grasps: int = 128,
        depth: DepthOptions = DepthOptions(),  # noqa: B008 (frozen dataclass)
        antialias: bool = True,
        channels: str = "RGD",
        depth_border: int | None = None,
        color: ColorOptions | None = None,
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
        self.color = color
        self._lut = self.norm.lut()
        self._scratch = FeedScratch()

    # -- pickling (DataLoader workers): the per-thread work arrays stay behind --
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_scratch", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._scratch = FeedScratch()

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
        return warp_image(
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
        return warp_image(
            rgd_into_scratch(rgb, depth, self.depth, sc),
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

    def whiten_float(self, v: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``(S, S, 3)`` float RG-D in [0, 1] (say, colour-augmented) -> ``(3, S, S)`` float32
        ``(v - mean) / std``, by input index as :meth:`whiten`."""
        h, w = v.shape[:2]
        if out is None:
            out = np.empty((3, h, w), np.float32)
        for c, src in enumerate(_CHANNEL_ORDERS[self.channels]):
            np.subtract(v[:, :, src], np.float32(self.norm.mean[c]), out=out[c])
            out[c] /= np.float32(self.norm.std[c])
        return out

    def _input(self, img: np.ndarray, rng: np.random.Generator | None, out: np.ndarray | None) -> np.ndarray:
        """The whitened input of the warped RG-D ``img``, colour-augmented when configured."""
        if self.augment and self.color is not None and rng is not None:
            v = img.astype(np.float32)
            v *= np.float32(1.0 / 255.0)
            return self.whiten_float(color_augment(v, rng, self.color), out=out)
        return self.whiten(img, out=out)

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
            x = torch.from_numpy(self._input(img, rng, None))
            heat = {"lm": torch.from_numpy(t.lm), "rm": torch.from_numpy(t.rm), "ct": torch.from_numpy(t.ct)}
        else:
            bufs = {
                k: out[k] if isinstance(out[k], torch.Tensor) else torch.from_numpy(out[k])
                for k in ("input", "lm", "rm", "ct")
            }
            t = render_targets(
                g, self.settings, out=tuple(bufs[k].numpy() for k in ("lm", "rm", "ct")), clear=clear
            )
            self._input(img, rng, bufs["input"].numpy())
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
