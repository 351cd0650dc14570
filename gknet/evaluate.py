"""Evaluation: the rectangle metric over a store split (``gknet eval``).

For now the oracle evaluation (``gknet eval --oracle``): ground truth -> network-shaped outputs
-> the real decoder -> the real metric. Checkpoint evaluation lands with the network.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, replace
from typing import Any

import numpy as np
import torch

from gkdata.geometry import affine_grasps, grasp_correct, invert_affine, letterbox_matrix
from gkdata.render import RenderSettings, render_targets
from gkdata.splits import split_of
from gknet.decode import PRESETS, decode
from gknet.oracle import oracle_outputs

__all__ = ["evaluate_oracle", "mean_height"]

DEFAULT_INPUT = {"cornell": 256, "ajd": 512}


def mean_height(store: Any, keys: list[str]) -> float:
    """Mean grasp height h (store pixels) over ``keys``: the metric's fixed prediction height."""
    hs = [store.h5["samples"][k]["grasps"][:, 3] for k in keys]
    hs = [h for h in hs if len(h)]
    if not hs:
        raise ValueError("no grasps to take the mean height from")
    return float(np.concatenate(hs).mean())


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
    """Top-1 and any-of-top-5 rectangle accuracy of the oracle over a store split."""
    t0 = time.perf_counter()
    if preset is None:
        preset = "cornell" if store.source == "cornell" else "ajd"
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    params = replace(PRESETS[preset], orientation_filter=orientation_filter)
    size = input_size or DEFAULT_INPUT[preset]
    settings = RenderSettings((size, size), params.num_classes, params.stride, radius)
    objects = {k: store.h5["samples"][k].attrs.get("object_id") for k in store.keys}
    splits = {k: split_of(k, None if o is None else str(o)) for k, o in objects.items()}
    keys = list(store.keys) if split == "all" else [k for k in store.keys if splits[k] == split]
    if not keys:
        raise ValueError(f"split {split!r} of {store.path} holds no samples")
    h_source = "given"
    if height is None:
        train = [k for k in store.keys if splits[k] == "train"]
        if train:
            height, h_source = mean_height(store, train), "mean h of the train split"
        else:
            height, h_source = mean_height(store, keys), "mean h of the evaluated samples (the train split is empty)"
    rows: list[dict[str, Any]] = []
    totals = {"grasps": 0, "kept": 0, "dropped_collision": 0, "dropped_outside": 0}
    for start in range(0, len(keys), batch_size):
        batch = [store[k] for k in keys[start : start + batch_size]]
        mats, targets = [], []
        for s in batch:
            hgt, wid = s.rgb.shape[:2]
            m = letterbox_matrix((wid, hgt), (size, size))
            t = render_targets(affine_grasps(s.grasps, m), settings)
            mats.append(m)
            targets.append(t)
            totals["grasps"] += len(s.grasps)
            totals["kept"] += t.num_kept
            totals["dropped_collision"] += t.dropped_collision
            totals["dropped_outside"] += t.dropped_outside
        with torch.no_grad():
            out = decode(oracle_outputs(targets), params, h=float(height) * float(mats[0][0, 0]))
        for i, s in enumerate(batch):
            valid = out.valid[i].numpy()
            pred_in = out.grasps[i].numpy()[valid]
            pred = affine_grasps(pred_in, invert_affine(mats[i])) if len(pred_in) else np.zeros((0, 5), np.float32)
            top1 = bool(len(pred)) and grasp_correct(pred[0], s.grasps, h=height)
            top5 = any(grasp_correct(p, s.grasps, h=height) for p in pred[:5])
            rows.append({"key": s.key, "grasps": len(s.grasps), "kept": targets[i].num_kept, "predictions": int(valid.sum()),
                         "top1": top1, "top5": top5})
        if progress:
            progress(len(rows), len(keys))
    n = len(rows)
    return {
        "mode": "oracle",
        "store": str(store.path),
        "split": split,
        "samples": n,
        "top1_accuracy": sum(r["top1"] for r in rows) / n,
        "top5_accuracy": sum(r["top5"] for r in rows) / n,
        "height": height,
        "height_source": h_source,
        "grasps": totals["grasps"],
        "kept_grasps": totals["kept"],
        "dropped_collision": totals["dropped_collision"],
        "dropped_outside": totals["dropped_outside"],
        "collision_drop_rate": totals["dropped_collision"] / max(1, totals["grasps"]),
        "render": settings.to_dict(),
        "decode": {**asdict(params), "preset": preset},
        "failures": [r["key"] for r in rows if not r["top1"]],
        "seconds": round(time.perf_counter() - t0, 3),
        "per_sample": rows,
    }
