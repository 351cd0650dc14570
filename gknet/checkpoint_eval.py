"""``gknet eval --checkpoint``: a saved checkpoint evaluated on a store split, as one call.

The checkpoint says how its inputs were made (input size, classes, normalisation, depth array,
preprocessing, its k-fold split); :func:`evaluate_checkpoint` rebuilds exactly that dataset for
the asked split, runs :func:`gknet.evaluate.evaluate_model` and, if asked, times batch-1 inference.
"""

from __future__ import annotations

from typing import Any

from gknet.device import resolve_device

__all__ = ["evaluate_checkpoint", "summary_of", "SUMMARY_FORMAT"]

#: the ``eval-SPLIT.json`` summary (``schemas/eval-summary.schema.json``)
SUMMARY_FORMAT = {"format": "gknet-eval-summary", "format_version": "1.0"}


def evaluate_checkpoint(
    checkpoint: str,
    store_path: str,
    split: str = "test",
    *,
    height: float | None = None,
    device: str = "auto",
    speed_runs: int = 0,
    split_mode: str | None = None,
) -> dict[str, Any]:
    """The evaluation report of ``checkpoint`` on ``split`` of ``store_path``.

    ``split``: train | val | test | all; a checkpoint trained on one fold of a k-fold split is
    evaluated on that fold's part. ``height``: the metric's fixed prediction height (default: the
    checkpoint's, the mean h of its training split). ``split_mode``: object | image, overriding the
    checkpoint's. Raises CheckpointError, StoreError, DeviceError, ValueError or KeyError for a
    checkpoint or store that cannot be used.
    """
    from gknet.data import GraspDataset, Normalization, transform_options
    from gknet.evaluate import evaluate_model
    from gknet.predict import _params, load_model, time_inference

    dev = resolve_device(device)
    model, ck = load_model(checkpoint, dev)
    cfg = ck.get("config", {})
    keys, split_arg, split_name = None, (None if split == "all" else split), split
    if cfg.get("folds") and split in ("train", "val", "test"):  # the checkpoint's k-fold split
        from gknet.train import fold_keys

        keys, split_arg = fold_keys({**cfg, "store": store_path}, split), None
        split_name = f"{split} (fold {cfg['fold']} of {cfg['folds']}, {cfg['fold_mode']}-wise)"
    image_wise = bool(cfg.get("image_wise_split")) if split_mode is None else split_mode == "image"
    ds = GraspDataset(
        store_path,
        keys,
        split=split_arg,
        input_size=int(ck["input_size"]),
        num_classes=int(ck["num_classes"]),
        norm=Normalization.from_dict(ck["normalization"]),
        max_grasps=int(cfg.get("max_grasps") or 128),
        depth_array=str(cfg.get("depth_array", "depth")),
        image_wise_split=image_wise,
        **transform_options(ck.get("preprocess")),
    )
    h = float(ck["height"]) if height is None else float(height)
    rep = evaluate_model(model, ds, params=_params(ck, True), height=h, device=dev)
    rep.update(
        {
            "mode": "checkpoint",
            "checkpoint": checkpoint,
            "store": store_path,
            "split": split_name,
            "arch": ck["arch"],
            "epoch": ck.get("epoch"),
            "height_source": "given" if height is not None else "checkpoint (mean h of its training split)",
        }
    )
    if speed_runs:
        xs = [ds[i]["input"] for i in range(min(len(ds), speed_runs))]
        rep["speed"] = time_inference(model, ck, xs * max(1, speed_runs // max(1, len(xs))), device=dev)
    return rep


def summary_of(rep: dict[str, Any]) -> dict[str, Any]:
    """The evaluation report without its per-sample rows (they go to the JSON-lines file), tagged with
    its format: what ``gknet eval --checkpoint`` writes as ``eval-SPLIT.json`` and ``gknet report`` reads."""
    return {**SUMMARY_FORMAT, **{k: v for k, v in rep.items() if k != "per_sample"}}
