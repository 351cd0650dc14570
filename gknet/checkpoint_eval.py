"""``gknet eval --checkpoint``: a saved checkpoint evaluated on a store split, as one call.

The checkpoint says how its inputs were made (input size, classes, normalisation, depth array,
preprocessing, its k-fold split); :func:`evaluate_checkpoint` rebuilds exactly that dataset for
the asked split, runs :func:`gknet.evaluate.evaluate_model` and, if asked, times batch-1 inference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gknet.device import resolve_device

__all__ = ["evaluate_checkpoint", "summary_of", "write_eval_files", "SUMMARY_FORMAT"]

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
    split_file: str | None = None,
    top_k: int = 0,
) -> dict[str, Any]:
    """The evaluation report of ``checkpoint`` on ``split`` of ``store_path``.

    ``split``: train | val | test | all; a checkpoint trained on one fold of a k-fold split is
    evaluated on that fold's part, one trained on a split file on that file's part.
    ``split_file``: a split file (:mod:`gkdata.splits`) whose part ``split`` is evaluated, over the
    checkpoint's (a fold file: the checkpoint's fold). ``height``: the metric's fixed prediction
    height (default: the checkpoint's, the mean h of its training split). ``split_mode``: object |
    image, overriding the checkpoint's. ``top_k``: each row's best ``top_k`` grasps and scores
    (:func:`gknet.evaluate.evaluate_model`). Raises CheckpointError, StoreError, DeviceError,
    SplitFileError, ValueError or KeyError for a checkpoint, store or split file that cannot be used.
    """
    from gknet.data import GraspDataset, Normalization, transform_options
    from gknet.evaluate import evaluate_model
    from gknet.predict import decode_params, load_model, time_inference

    dev = resolve_device(device)
    model, ck = load_model(checkpoint, dev)
    cfg = ck.get("config", {})
    keys, split_arg, split_name = None, (None if split == "all" else split), split
    rec = _split_record(split_file, cfg, store_path)
    if rec is not None and split in ("train", "val", "test"):  # a split file's part, exactly
        keys, split_arg, split_name = _split_file_keys(rec, cfg, split)
    elif cfg.get("folds") and split in ("train", "val", "test"):  # the checkpoint's k-fold split
        from gknet.training import fold_keys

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
    rep = evaluate_model(model, ds, params=decode_params(ck, True), height=h, device=dev, top_k=top_k)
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
    if rec is not None:
        rep["split_file"] = {"path": rec["path"], "sha256": rec["sha256"]}
    if speed_runs:
        xs = [ds[i]["input"] for i in range(min(len(ds), speed_runs))]
        rep["speed"] = time_inference(model, ck, xs * max(1, speed_runs // max(1, len(xs))), device=dev)
    return rep


def _split_record(split_file: str | None, cfg: dict[str, Any], store_path: str) -> dict[str, Any] | None:
    """The split file's record (given, else the checkpoint's) with the store's keys and object ids
    (``"store_objects"``), its keys checked on the store; None without one."""
    from gkdata.splits import check_split_record, read_split_file
    from gkdata.store import open_store

    if split_file is None and not cfg.get("split_file"):
        return None
    s = open_store(store_path)
    try:
        objs = [(k, None if s.object_id(k) is None else str(s.object_id(k))) for k in s.keys]
    finally:
        s.close()
    keys = [k for k, _ in objs]
    if split_file is not None:
        rec = read_split_file(split_file, keys, store_path)
    else:
        rec = dict(cfg["split_file"])
        check_split_record(rec, keys, store_path)
    return {**rec, "store_objects": objs}


def _split_file_keys(rec: dict[str, Any], cfg: dict[str, Any], split: str) -> tuple[list[str], None, str]:
    """(the keys of part ``split``, no hashed split, the split's name) of a split record; a fold
    file's test part is the checkpoint's fold."""
    from gkdata.splits import SplitFileError, describe_split, split_file_parts

    fold = None
    if rec["form"] == "folds":
        n = len(rec["folds"])
        if int(cfg.get("folds") or 0) != n:
            raise SplitFileError(
                f"{rec['path']}: a fold file of {n} folds, but the checkpoint was not trained on one of {n} "
                f"folds (its folds: {cfg.get('folds') or 0}), so which fold is its test part is unknown",
                kind="form",
            )
        fold = int(cfg["fold"])
    parts = split_file_parts(
        rec, rec["store_objects"], fold=fold, object_wise=cfg.get("fold_mode") == "object"
    )
    if not parts[split]:
        raise SplitFileError(f"{rec['path']}: its {split} part holds no keys", kind="empty")
    return parts[split], None, f"{split} ({describe_split(rec, parts, fold)})"


def summary_of(rep: dict[str, Any]) -> dict[str, Any]:
    """The evaluation report without its per-sample rows (they go to the JSON-lines file), tagged with
    its format: what ``gknet eval --checkpoint`` writes as ``eval-SPLIT.json`` and ``gknet report`` reads."""
    return {**SUMMARY_FORMAT, **{k: v for k, v in rep.items() if k != "per_sample"}}


def write_eval_files(rep: dict[str, Any], per_sample: str | Path, summary: str | Path) -> dict[str, Any]:
    """Write an evaluation report as ``gknet eval --checkpoint`` does: its per-sample rows as JSON
    lines at ``per_sample`` (``schemas/eval-row.schema.json``), then its summary at ``summary``
    (:func:`summary_of`, what ``gknet report`` reads), each atomically. Sets ``per_sample_file``
    and ``summary_file`` in ``rep``; returns the summary. Raises OSError naming the file."""
    from gkdata.outputs import atomic_write, dumps

    try:
        atomic_write(per_sample, "".join(dumps(row) + "\n" for row in rep["per_sample"]))
    except OSError as exc:
        raise OSError(f"{per_sample}: could not write the per-sample results: {exc}") from exc
    rep["per_sample_file"] = str(per_sample)
    rep["summary_file"] = str(summary)
    out = summary_of(rep)
    try:
        atomic_write(summary, dumps(out, indent=2) + "\n")
    except OSError as exc:
        raise OSError(f"{summary}: could not write the summary: {exc}") from exc
    return out
