"""Loaders: :class:`EpochSampler` (``(epoch, index)`` items), :func:`worker_init`,
:func:`make_loader` and :func:`set_epoch`.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import (
    DataLoader,
    Dataset,
    DistributedSampler,
    Sampler,
    get_worker_info,
)

from .batch import collate
from .dataset import GraspDataset

__all__ = ["EpochSampler", "make_loader", "set_epoch", "worker_init"]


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
