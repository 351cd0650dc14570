"""The store-backed :class:`GraspDataset` (lazy per-process store handle, bad-sample replacement),
the object-wise :func:`split_keys`, and :func:`compute_normalization` (RG-D statistics of a store).
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from gkdata.geometry import letterbox_matrix
from gkdata.render import RenderSettings
from gkdata.rgd import DepthOptions
from gkdata.splits import DEFAULT_FRACTIONS, SPLITS, split_of
from gkdata.store import Store, StoreError, open_store
from gknet.bad_samples import BadSampleWarning

from .augment import AugmentOptions, sample_rng
from .batch import BatchExample, new_batch_buffers
from .color import ColorOptions
from .normalization import Normalization
from .transform import GraspTransform
from .warp import mat3

__all__ = ["SampleError", "GraspDataset", "split_keys", "compute_normalization"]


class SampleError(Exception):
    """A store sample that cannot be turned into a training example (key and reason in the text)."""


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
            antialias, channels, depth_border, color: see :class:`GraspTransform`.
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
        aug: AugmentOptions = AugmentOptions(),  # noqa: B008 (frozen dataclass)
        norm: Normalization | str | Sequence[Sequence[float]] | None = None,
        max_grasps: int = 128,
        seed: int = 0,
        depth: DepthOptions = DepthOptions(),  # noqa: B008 (frozen dataclass)
        depth_array: str = "depth",
        antialias: bool = True,
        channels: str = "RGD",
        depth_border: int | None = None,
        color: ColorOptions | None = None,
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
            color=color,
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
        bufs = new_batch_buffers(len(items), self.transform)
        return [
            BatchExample(self._fetch(item, {k: v[j] for k, v in bufs.items()}), bufs, j)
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
                if key in self.bad_samples:
                    continue  # warned the first time (gknet.bad_samples gathers them into one line)
                reason = f"{type(exc).__name__}: {exc}"
                self.bad_samples[key] = reason
                warnings.warn(
                    BadSampleWarning(
                        f"skipping bad sample {key!r} ({reason}); using the next index "
                        f"({len(self.bad_samples)} bad so far in this process)",
                        key,
                        reason,
                    ),
                    stacklevel=3,
                )
        raise SampleError(
            f"{self.store_path}: {self.max_skips + 1} consecutive bad samples from index {index}; last: {last}"
        ) from last


def compute_normalization(
    store_path: str | os.PathLike[str],
    keys: Sequence[str] | None = None,
    *,
    input_size: int = 512,
    depth: DepthOptions = DepthOptions(),  # noqa: B008 (frozen dataclass)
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
                reason = "normalization statistics: no rgb or depth, or sizes differ"
                warnings.warn(
                    BadSampleWarning(f"normalization: skipping sample {key!r} ({reason})", key, reason),
                    stacklevel=2,
                )
                continue
            h, w = rgb.shape[:2]
            m = letterbox_matrix((w, h), (S, S))
            img = tf.rgd_input(rgb, dep, m)
            inv = np.linalg.inv(mat3(m))[:2]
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
