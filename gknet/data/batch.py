"""Batching: :func:`collate` and the batch tensors :meth:`GraspDataset.__getitems__` writes
examples straight into (in shared memory inside a DataLoader worker).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import default_collate, get_worker_info

from .transform import GraspTransform

__all__ = ["BATCH_FIELDS", "VARIABLE_FIELDS", "collate", "new_batch_buffers", "BatchExample"]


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


def new_batch_buffers(n: int, tf: GraspTransform) -> dict[str, torch.Tensor]:
    """Batch tensors for ``n`` examples of ``tf``: ``input`` (uninitialised: fully written) and
    the zeroed heatmaps."""
    s = tf.input_size
    shapes = {"input": (3, s, s), **tf.heatmap_shapes}
    return {k: _batch_tensor((n, *shapes[k]), zero=k != "input") for k in BATCH_FIELDS}


class BatchExample(dict):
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
