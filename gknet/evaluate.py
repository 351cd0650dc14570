"""Evaluation: the rectangle metric over a store split (``gknet eval``).

Two evaluations share the metric and the decoder:

- :func:`evaluate_oracle` (``gknet eval --oracle``): ground truth -> network-shaped outputs -> the
  real decoder -> the real metric; the ceiling of the representation.
- :func:`evaluate_model` (``gknet eval --checkpoint``, and validation during training): the
  network's outputs on the letterboxed RG-D input -> the decoder, with and without the orientation
  filter -> predictions mapped back to store pixels -> the metric against every stored grasp, with
  the prediction's height replaced by the fixed evaluation height (mean h of the train split).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, replace
from typing import Any

import numpy as np
import torch

from gkdata.geometry import affine_grasps, grasp_correct, invert_affine, letterbox_matrix
from gkdata.presets import DATASET_PRESETS, preset_name_for_source
from gkdata.render import RenderSettings, render_targets
from gkdata.splits import split_of
from gkdata.store import StoreError
from gknet.decode import PRESETS, decode
from gknet.oracle import oracle_outputs

__all__ = ["NO_GRASPS", "evaluate_oracle", "evaluate_model", "mean_height", "score_predictions"]

DEFAULT_INPUT = {name: p.input_size for name, p in DATASET_PRESETS.items()}

#: the reason an image without ground-truth grasps is left out of the oracle's ceiling
NO_GRASPS = "no ground-truth grasps"


def mean_height(store: Any, keys: list[str]) -> float:
    """Mean grasp height h (store pixels) over ``keys``: the metric's fixed prediction height."""
    hs = []
    for k in keys:
        g = store.read(k, "grasps")["grasps"]
        if g is not None and len(g):
            hs.append(g[:, 3])
    if not hs:
        raise ValueError("no grasps to take the mean height from")
    return float(np.concatenate(hs).mean())


def _oracle_keys(store: Any, split: str, height: float | None) -> tuple[list[str], float, str]:
    """The keys of ``split`` (object-wise, :func:`gkdata.splits.split_of`; ``all``: every key), the
    evaluation height (given, else the mean h of the train split, else of the evaluated samples)
    and where that height comes from."""
    objects = {k: store.object_id(k) for k in store.keys}
    splits = {k: split_of(k, None if o is None else str(o)) for k, o in objects.items()}
    keys = list(store.keys) if split == "all" else [k for k in store.keys if splits[k] == split]
    if not keys:
        raise ValueError(f"split {split!r} of {store.path} holds no samples")
    if height is not None:
        return keys, height, "given"
    train = [k for k in store.keys if splits[k] == "train"]
    if train:
        return keys, mean_height(store, train), "mean h of the train split"
    return keys, mean_height(store, keys), "mean h of the evaluated samples (the train split is empty)"


def _read_samples(store: Any, keys: list[str], unusable: list[dict[str, str]]) -> list[Any]:
    """The readable samples of ``keys`` with rgb and grasps; the others appended to ``unusable``
    (each selected image once: one that cannot be read is listed, never replaced)."""
    batch = []
    for k in keys:
        try:
            s = store[k]
        except StoreError as exc:
            unusable.append({"key": k, "reason": f"StoreError: {exc}"})
            continue
        if s.rgb is None or s.grasps is None:
            unusable.append(
                {"key": k, "reason": f"the sample has no {'rgb' if s.rgb is None else 'grasps'} array"}
            )
        elif len(s.grasps) == 0:  # nothing to be right about: not a miss of the representation
            unusable.append({"key": k, "reason": NO_GRASPS})
        else:
            batch.append(s)
    return batch


def _oracle_batch(
    batch: list[Any], settings: RenderSettings, params: Any, height: float, totals: dict[str, int]
) -> list[dict[str, Any]]:
    """Ground truth of ``batch`` -> network-shaped outputs -> decoder -> metric: one row per sample;
    the grasp counts added to ``totals``."""
    size = settings.input_size
    mats, targets = [], []
    for s in batch:
        hgt, wid = s.rgb.shape[:2]
        m = letterbox_matrix((wid, hgt), size)
        t = render_targets(affine_grasps(s.grasps, m), settings)
        mats.append(m)
        targets.append(t)
        totals["grasps"] += len(s.grasps)
        totals["kept"] += t.num_kept
        totals["dropped_collision"] += t.dropped_collision
        totals["duplicate_keypoints"] += t.duplicate_keypoints
        totals["dropped_outside"] += t.dropped_outside
    with torch.no_grad():
        out = decode(oracle_outputs(targets), params, h=float(height) * float(mats[0][0, 0]))
    rows = []
    for i, s in enumerate(batch):
        valid = out.valid[i].numpy()
        pred_in = out.grasps[i].numpy()[valid]
        pred = (
            affine_grasps(pred_in, invert_affine(mats[i])) if len(pred_in) else np.zeros((0, 5), np.float32)
        )
        top1 = bool(len(pred)) and grasp_correct(pred[0], s.grasps, h=height)
        top5 = any(grasp_correct(p, s.grasps, h=height) for p in pred[:5])
        rows.append(
            {
                "key": s.key,
                "grasps": len(s.grasps),
                "kept": targets[i].num_kept,
                "predictions": int(valid.sum()),
                "top1": top1,
                "top5": top5,
            }
        )
    return rows


def evaluate_oracle(
    store: Any,
    *,
    split: str = "all",
    preset: str | None = None,
    input_size: int | None = None,
    height: float | None = None,
    radius: str = "corrected",
    orientation_filter: bool = True,
    batch_size: int = 8,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Top-1 and any-of-top-5 rectangle accuracy of the oracle over a store split.

    The ceiling is over the images it can judge: an image that cannot be read, or that holds no
    ground-truth grasp (nothing to be right about), is listed in ``unusable`` with its key and
    reason (:data:`NO_GRASPS`) and left out of the accuracies, which are over ``samples`` of the
    ``selected`` images.

    The grasp counts are those of :func:`gkdata.render.render_store`: ``grasps`` = ``kept_grasps +
    dropped_collision + duplicate_keypoints + dropped_outside``; grasps that repeat an earlier grasp's
    keypoints (Jacquard's jaw-size variants) are ``duplicate_keypoints``, not collisions, and
    ``collision_drop_rate`` is ``dropped_collision / distinct_grasps``."""
    t0 = time.perf_counter()
    if preset is None:
        preset = preset_name_for_source(store.source)
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    params = replace(PRESETS[preset], orientation_filter=orientation_filter)
    size = input_size or DEFAULT_INPUT[preset]
    settings = RenderSettings((size, size), params.num_classes, params.stride, radius)
    keys, height, h_source = _oracle_keys(store, split, height)
    rows: list[dict[str, Any]] = []
    totals = {"grasps": 0, "kept": 0, "dropped_collision": 0, "duplicate_keypoints": 0, "dropped_outside": 0}
    unusable: list[dict[str, str]] = []
    for start in range(0, len(keys), batch_size):
        batch = _read_samples(store, keys[start : start + batch_size], unusable)
        if batch:
            rows += _oracle_batch(batch, settings, params, height, totals)
            if progress:
                progress(len(rows) + len(unusable), len(keys))
    n = len(rows)
    if not n:
        raise StoreError(
            f"{store.path}: none of the {len(keys)} samples of split {split!r} can be evaluated; "
            f"first: {unusable[0]['key']}: {unusable[0]['reason']}"
        )
    distinct = totals["kept"] + totals["dropped_collision"]
    return {
        "mode": "oracle",
        "store": str(store.path),
        "split": split,
        "samples": n,
        "selected": len(keys),
        "unusable": unusable,
        "top1_accuracy": sum(r["top1"] for r in rows) / n,
        "top5_accuracy": sum(r["top5"] for r in rows) / n,
        "height": height,
        "height_source": h_source,
        "grasps": totals["grasps"],
        "kept_grasps": totals["kept"],
        "dropped_collision": totals["dropped_collision"],
        "duplicate_keypoints": totals["duplicate_keypoints"],
        "distinct_grasps": distinct,
        "dropped_outside": totals["dropped_outside"],
        "collision_drop_rate": totals["dropped_collision"] / max(1, distinct),
        "render": settings.to_dict(),
        "decode": {**asdict(params), "preset": preset},
        "failures": [r["key"] for r in rows if not r["top1"]],
        "seconds": round(time.perf_counter() - t0, 3),
        "per_sample": rows,
    }


def score_predictions(pred_store: np.ndarray, gts: np.ndarray, height: float) -> tuple[bool, bool]:
    """(top-1 correct, any of the top 5 correct) of predictions (K, 5) in store pixels, best first."""
    if len(pred_store) == 0:
        return False, False
    top1 = grasp_correct(pred_store[0], gts, h=height)
    top5 = top1 or any(grasp_correct(p, gts, h=height) for p in pred_store[1:5])
    return bool(top1), bool(top5)


def _unusable_errors() -> tuple[type[BaseException], ...]:
    import cv2

    from gknet.data import SampleError

    return (SampleError, StoreError, OSError, KeyError, ValueError, cv2.error)


_UNUSABLE = _unusable_errors()


def _load_items(dataset: Any, indices: range, unusable: list[dict[str, str]]) -> list[dict[str, Any]]:
    """The examples of ``indices`` (each selected image once: one that cannot be read is listed in
    ``unusable``, never replaced by another)."""
    items = []
    for i in indices:
        try:
            items.append(dataset.load(i))
        except _UNUSABLE as exc:
            unusable.append({"key": str(dataset.keys[i]), "reason": f"{type(exc).__name__}: {exc}"})
    return items


def _decode_both(
    model: torch.nn.Module,
    items: list[dict[str, Any]],
    params: Any,
    height: float,
    device: torch.device,
    amp_dtype: torch.dtype | None,
) -> dict[str, Any]:
    """The network on the items' inputs, decoded with (``filter``) and without (``no_filter``)
    the orientation filter."""
    x = torch.stack([it["input"] for it in items]).to(device)
    with torch.no_grad():
        if amp_dtype is not None:
            with torch.autocast(device.type, dtype=amp_dtype):
                out = model(x)
        else:
            out = model(x)
        out = {k: v.float() for k, v in out.items()}
        scale = float(items[0]["matrix"][0, 0])
        return {
            "filter": decode(out, replace(params, orientation_filter=True), h=height * scale),
            "no_filter": decode(out, replace(params, orientation_filter=False), h=height * scale),
        }


def _score_item(
    it: dict[str, Any],
    i: int,
    gts: np.ndarray,
    dec: dict[str, Any],
    height: float,
    keep_predictions: int,
    top_k: int = 0,
) -> dict[str, Any]:
    """The row of batch item ``i``: top-1 / top-5 and prediction counts with and without the
    filter, the best score, (``keep_predictions``) the best grasps in store pixels rounded, and
    (``top_k``) the best ``top_k`` grasps with their scores, exactly as scored."""
    inv = invert_affine(it["matrix"].numpy())
    row: dict[str, Any] = {"key": it["key"], "grasps": int(len(gts))}
    for name, d in dec.items():
        valid = d.valid[i].cpu().numpy()
        pin = d.grasps[i].cpu().numpy()[valid]
        pred = affine_grasps(pin, inv) if len(pin) else np.zeros((0, 5), np.float32)
        t1, t5 = score_predictions(pred, gts, height)
        suffix = "" if name == "filter" else "_no_filter"
        row[f"top1{suffix}"], row[f"top5{suffix}"] = t1, t5
        row[f"predictions{suffix}"] = int(valid.sum())
        if top_k:
            # (cx, cy, w, h, theta) in store pixels (CONVENTIONS.md), h the evaluation height as
            # the decoder set it; float32 values written exactly, so the metric on them is the row's
            row[f"top_grasps{suffix}"] = [[float(v) for v in g] for g in pred[:top_k]]
            row[f"top_scores{suffix}"] = [float(v) for v in d.scores[i].cpu().numpy()[valid][:top_k]]
        if name == "filter":
            row["score"] = float(d.scores[i, 0]) if valid.any() else None
            if keep_predictions:
                pk = pred[:keep_predictions].copy()
                pk[:, 3] = height
                row["best"] = [[round(float(v), 3) for v in g] for g in pk]
    return row


def evaluate_model(
    model: torch.nn.Module,
    dataset: Any,
    *,
    params: Any,
    height: float,
    device: torch.device | str = "cpu",
    batch_size: int = 4,
    amp_dtype: torch.dtype | None = None,
    progress: Callable[[int, int], None] | None = None,
    keep_predictions: int = 0,
    top_k: int = 0,
) -> dict[str, Any]:
    """Top-1 / any-of-top-5 accuracy of ``model`` over ``dataset`` (a non-augmented
    :class:`gknet.data.GraspDataset`), with and without the orientation filter.

    Args:
        params: decoder parameters (:data:`gknet.decode.PRESETS` entry); its
            ``orientation_filter`` is ignored, both settings are scored.
        height: the evaluation height in store pixels (``mean_height`` of the train split).
        keep_predictions: also return the best ``keep_predictions`` grasps (store pixels) per sample.
        top_k: also return, per sample, the best ``top_k`` grasps with the filter and without it
            (``top_grasps`` (k, 5) in CONVENTIONS.md's format, store pixels, ``h`` the evaluation
            height; ``top_scores`` (k,); ``..._no_filter``), best first
            (``schemas/eval-row.schema.json``).

    Returns:
        ``{"samples", "selected", "unusable", "top1_accuracy", "top5_accuracy", "top1_accuracy_no_filter",
        "top5_accuracy_no_filter", "per_sample": [...]}``. Every selected image is evaluated once:
        one that cannot be read (no depth, a corrupt chunk) or holds no ground-truth grasp
        (:data:`NO_GRASPS`: nothing to be right about, as for the oracle) is listed in
        ``unusable`` (key and reason) and left out of the denominator: the accuracies are over
        ``samples`` images, of the ``selected``.
    """
    from gkdata.store import open_store

    device = torch.device(device)
    was_training = model.training
    model.eval()
    store = open_store(dataset.store_path)
    rows: list[dict[str, Any]] = []
    unusable: list[dict[str, str]] = []
    try:
        n = len(dataset)
        for start in range(0, n, batch_size):
            items = _load_items(dataset, range(start, min(n, start + batch_size)), unusable)
            if not items:
                continue
            dec = _decode_both(model, items, params, height, device, amp_dtype)
            for i, it in enumerate(items):
                gts = store.group(it["key"])["grasps"][()]
                if len(gts) == 0:  # nothing to be right about: left out, as the oracle's ceiling does
                    unusable.append({"key": str(it["key"]), "reason": NO_GRASPS})
                    continue
                rows.append(_score_item(it, i, gts, dec, height, keep_predictions, top_k))
            if progress:
                progress(len(rows) + len(unusable), n)
    finally:
        store.close()
        model.train(was_training)
    m = max(1, len(rows))
    return {
        "samples": len(rows),
        "selected": n,
        "unusable": unusable,
        "top1_accuracy": sum(r["top1"] for r in rows) / m,
        "top5_accuracy": sum(r["top5"] for r in rows) / m,
        "top1_accuracy_no_filter": sum(r["top1_no_filter"] for r in rows) / m,
        "top5_accuracy_no_filter": sum(r["top5_no_filter"] for r in rows) / m,
        "height": height,
        "per_sample": rows,
    }
