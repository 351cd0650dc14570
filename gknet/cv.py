"""``gknet cv``: k-fold cross-validation on a store (the paper's Cornell protocol, after Chu et
al. 2018: five folds, image-wise or object-wise).

For each fold ``i`` of ``k`` (:func:`gkdata.splits.kfold_keys`): train on the other folds with
model selection on their hashed validation part (``best.pt`` is the best on it; the test fold is
never seen in training or selection), then evaluate ``best.pt`` on fold ``i``: top-1 with and
without the orientation filter, any-of-top-5, and batch-1 frames per second (forward + decode).
The mean and the sample standard deviation (``ddof = 1``) over the folds close the table.

Files in ``out``::

    fold-I/     the fold's training run (gknet train's files)
    cv.json     the settings, each finished fold (its test keys, scores, fps, device), mean and std
                (``schemas/cv.schema.json``; ``gknet report`` reads it), rewritten atomically
                after every fold

Folds as given: ``split_file`` (``gknet cv --split-file FILE``), a fold file
``{"folds": [[keys], ...]}`` (:mod:`gkdata.splits`): fold ``i``'s test keys are the file's ``i``-th
list, its training keys the other lists' (a hashed 10 % of them its validation part). The folds
are called object-wise only when they are (every key with an object id, no object in two folds,
some object with several images), whether drawn from hashes or given: ``folds_kind``.

Resumable: a fold listed in ``cv.json`` is not redone; a fold whose run folder holds a ``last.pt``
(a killed run) resumes from it; the others start. A ``cv.json`` of different settings (store,
folds, mode, recipe) is refused rather than mixed with.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import asdict, fields
from functools import partial
from pathlib import Path
from typing import Any

from gkdata.outputs import atomic_write, dumps

__all__ = ["CVError", "run_cv", "CV_FORMAT", "METRICS", "summarise", "format_cv"]

#: ``cv.json``'s format (``schemas/cv.schema.json``)
CV_FORMAT = {"format": "gknet-cv", "format_version": "1.1"}

#: the per-fold scores averaged over the folds
METRICS = ("top1", "top1_no_filter", "top5", "top5_no_filter", "fps")

#: what identifies a cross-validation (a cv.json of other values is another one)
_IDENTITY = ("store", "folds", "mode", "recipe", "split_file")


class CVError(ValueError):
    """A cross-validation that cannot run (no object ids for object-wise folds, a folder holding
    another cross-validation, bad settings)."""


def _check_store(store: str, folds: int, mode: str) -> tuple[int, str, str]:
    """(the number of samples, the store's source, the folds' kind: image or object); refuses
    object-wise folds over samples without object ids."""
    from gkdata.splits import split_kind
    from gkdata.store import open_store

    if folds < 2:
        raise CVError(f"--folds must be at least 2, got {folds}")
    if mode not in ("image", "object"):
        raise CVError(f"--mode must be image or object, got {mode!r}")
    s = open_store(store)
    try:
        keys = list(s.keys)
        source = str(s.source)
        objects = [s.object_id(k) for k in keys]
        lacking = [k for k, o in zip(keys, objects) if o is None]
    finally:
        s.close()
    if mode == "object" and lacking:
        raise CVError(
            f"{store}: {len(lacking)} of {len(keys)} samples have no object id (e.g. {lacking[0]!r}), so "
            "object-wise folds are impossible; ingest Cornell with its z.txt / an object map, or use --mode image"
        )
    if len(keys) < folds:
        raise CVError(f"{store}: {len(keys)} samples cannot make {folds} folds")
    from gkdata.splits import kfold_keys

    objs = [(k, None if o is None else str(o)) for k, o in zip(keys, objects)]
    tests = []
    for fold in range(folds):
        parts = kfold_keys(objs, folds, fold, object_wise=mode == "object")
        tests.append(parts["test"])
        if not parts["test"] or not parts["train"]:
            raise CVError(
                f"{store}: fold {fold} of {folds} {mode}-wise folds has {len(parts['test'])} test and "
                f"{len(parts['train'])} training samples ({len(keys)} samples"
                + (f", {len(set(o for _, o in objs))} objects" if mode == "object" else "")
                + "); use fewer folds or a larger store"
            )
    return len(keys), source, split_kind(tests, dict(objs)) if mode == "object" else "image"


def _store_source(store: str) -> str:
    from gkdata.store import open_store

    s = open_store(store)
    try:
        return str(s.source)
    finally:
        s.close()


def _read_fold_file(
    path: str, store: str, folds: int | None, mode: str | None
) -> tuple[dict[str, Any], int, str, str, int]:
    """(the fold file's record, its fold count, the mode, the folds' kind, the store's sample
    count); CVError (exit 2) for a file that is not a fold file of this store or does not fit
    ``folds`` / ``mode``."""
    from gkdata.splits import SplitFileError, read_split_file, split_kind
    from gkdata.store import open_store

    s = open_store(store)
    try:
        keys = list(s.keys)
        objects = {k: (None if s.object_id(k) is None else str(s.object_id(k))) for k in keys}
    finally:
        s.close()
    try:
        rec = read_split_file(path, keys, store)
    except SplitFileError as exc:
        raise CVError(str(exc)) from None
    if rec["form"] != "folds":
        raise CVError(
            f'{path}: gknet cv needs a fold file, {{"folds": [[keys], ...]}}; this one gives '
            + ("train / val / test parts" if rec["form"] == "parts" else "a key list")
            + " (gknet train / eval take those)"
        )
    n = len(rec["folds"])
    if folds is not None and folds != n:
        raise CVError(f"{path}: holds {n} folds, --folds {folds} asked; leave --folds out or give {n}")
    kind = split_kind(rec["folds"], objects)
    if mode == "object" and kind == "image":
        raise CVError(
            f"{path}: its folds are not object-wise (an object in two folds, a key without an object id, or one "
            "image per object); leave --mode out"
        )
    return rec, n, mode or kind, kind, len(keys)


def _fold_config(
    base: dict[str, Any],
    store: str,
    folds: int,
    fold: int,
    mode: str,
    out: Path,
    *,
    source: str,
    user_steps: bool,
    split_file: dict[str, Any] | None = None,
) -> Any:
    """The checked config of one fold; CVError for a setting that cannot be used (exit 2), with
    the bounds that need the store's preset (``num_classes``; ``lr_steps`` inside the epochs when
    the user gave them, ``user_steps``)."""
    from gknet.training import TrainConfig
    from gknet.training.config import check_schedule

    known = {f.name for f in fields(TrainConfig)}
    try:
        cfg = TrainConfig(**{k: v for k, v in base.items() if k in known})
        cfg.store, cfg.out = store, str(out / f"fold-{fold}")
        cfg.folds, cfg.fold, cfg.fold_mode = folds, fold, mode
        cfg.image_wise_split = mode == "image" or cfg.image_wise_split
        cfg.split_file = split_file
        cfg.check()
        cfg.resolved(source)
        if user_steps:
            check_schedule(cfg, source)
    except (TypeError, ValueError) as exc:
        raise CVError(str(exc)) from None
    return cfg


def _read_previous(path: Path, identity: dict[str, Any]) -> list[dict[str, Any]]:
    """The finished folds of an earlier ``cv.json`` of the same cross-validation."""
    from gkdata.inputs import read_json

    if not path.exists():
        return []
    doc = read_json(path, what="cross-validation file")  # InputError (a ValueError) names the file
    from gkdata.schemas import load_schema, validate

    errors = validate(doc, load_schema("cv"))
    if errors:
        first = errors[0] if len(errors[0]) <= 160 else errors[0][:157] + "..."
        raise CVError(f"{path}: not a valid cv.json ({first}); repair it or choose another --out")
    theirs = {k: doc.get(k) for k in _IDENTITY}
    if theirs != identity:
        diff = ", ".join(
            f"{k} {theirs[k]!r} there, {identity[k]!r} asked" for k in _IDENTITY if theirs[k] != identity[k]
        )
        raise CVError(f"{path} holds another cross-validation ({diff}); choose another --out")
    return list(doc.get("fold_results", []))


def _train_fold(cfg: Any, say: Callable[[str], None], progress: bool) -> dict[str, Any]:
    from gknet.training import train

    resume = (Path(cfg.out) / "last.pt").exists()
    if resume:
        say(f"fold {cfg.fold}: resuming its run from {Path(cfg.out) / 'last.pt'}")
    return train(cfg, resume=resume, say=say, progress=progress)


def _evaluate_fold(cfg: Any, summary: dict[str, Any], speed_runs: int) -> dict[str, Any]:
    """The fold's record: its test keys and ``best.pt``'s scores on them."""
    from gknet.checkpoint_eval import evaluate_checkpoint
    from gknet.training import fold_keys

    best = Path(cfg.out) / "best.pt"
    rep = evaluate_checkpoint(str(best), cfg.store, "test", device=cfg.device, speed_runs=speed_runs)
    test_keys = fold_keys(cfg, "test")
    speed = rep.get("speed", {})
    return {
        "fold": cfg.fold,
        "run": cfg.out,
        "test_keys": test_keys,
        "train_samples": summary["train_samples"],
        "val_samples": summary["val_samples"],
        "test_samples": rep["samples"],
        "best_epoch": summary["best"]["epoch"],
        "top1": rep["top1_accuracy"],
        "top1_no_filter": rep["top1_accuracy_no_filter"],
        "top5": rep["top5_accuracy"],
        "top5_no_filter": rep["top5_accuracy_no_filter"],
        "fps": speed.get("fps"),
        "device": speed.get("device", summary["device"]),
    }


def summarise(fold_results: list[dict[str, Any]]) -> tuple[dict[str, float | None], dict[str, float | None]]:
    """(mean, standard deviation) of :data:`METRICS` over the folds; the sample standard
    deviation (ddof 1), None with fewer than two folds (or a metric some fold lacks)."""
    mean: dict[str, float | None] = {}
    std: dict[str, float | None] = {}
    for m in METRICS:
        vals = [r[m] for r in fold_results if r.get(m) is not None]
        if not vals or len(vals) != len(fold_results):
            mean[m] = std[m] = None
            continue
        mu = sum(vals) / len(vals)
        mean[m] = mu
        std[m] = math.sqrt(sum((v - mu) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else None
    return mean, std


def run_cv(
    store: str | os.PathLike[str],
    *,
    out: str | os.PathLike[str],
    folds: int | None = None,
    mode: str | None = None,
    recipe: str | None = None,
    split_file: str | None = None,
    settings: dict[str, Any] | None = None,
    speed_runs: int = 20,
    say: Callable[[str], None] = print,
    progress: bool = True,
) -> dict[str, Any]:
    """Train and evaluate every fold (module docstring); returns ``cv.json``'s document.

    Args:
        folds: k (default 5; a fold file's own count, which must match when given).
        mode: image or object (default image; a fold file's: object only when its folds are).
        split_file: a fold file giving the folds (module docstring).
        settings: TrainConfig settings over the recipe's (recorded as command-line overrides).
        speed_runs: batch-1 timings of the fps figure (0: no fps).

    Raises:
        CVError: bad folds / mode, object-wise folds without object ids, ``out`` holding another
            cross-validation. TrainingError, CheckpointError, StoreError as training and
            evaluation raise them.
    """
    from gknet.training.recipes import compose_settings

    store, out_dir = os.fspath(store), Path(out)
    rec = None
    if split_file is not None:
        rec, folds, mode, kind, n = _read_fold_file(split_file, store, folds, mode)
        source = _store_source(store)
    else:
        folds, mode = folds or 5, mode or "image"
        n, source, kind = _check_store(store, folds, mode)
    base = compose_settings(recipe=recipe, command_line=dict(settings or {}))
    given = None if rec is None else {"path": rec["path"], "sha256": rec["sha256"]}
    identity = {"store": store, "folds": folds, "mode": mode, "recipe": base["recipe"], "split_file": given}
    user_steps = "lr_steps" in (settings or {})
    fold_cfg = partial(_fold_config, source=source, user_steps=user_steps, split_file=rec)
    # the settings checked before any work; a recipe's lr without starting weights said once
    first = fold_cfg(base, store, folds, 0, mode, out_dir)
    from gknet.training.recipes import scratch_note

    note = scratch_note(first)
    if note:
        say(note)
    path = out_dir / "cv.json"
    done = {int(r["fold"]): r for r in _read_previous(path, identity)}
    out_dir.mkdir(parents=True, exist_ok=True)
    why = " (every object has one image)" if mode == "object" and kind == "image" else ""
    say(f"cross-validation: {folds} {kind}-wise folds{why} of {n} samples of {store} into {out_dir}")
    if rec is not None:
        named = sum(len(f) for f in rec["folds"])
        say(
            f"split: {rec['path']} ({folds} folds of "
            + " / ".join(str(len(f)) for f in rec["folds"])
            + " test keys"
            + (f"; {n - named} store keys in no fold, not used)" if n > named else ")")
        )
    doc: dict[str, Any] = {}
    for fold in range(folds):
        cfg = fold_cfg(base, store, folds, fold, mode, out_dir)
        if fold in done:
            say(f"fold {fold}: done before (top-1 {100 * done[fold]['top1']:.1f} %), not redone")
        else:
            summary = _train_fold(cfg, say, progress)
            done[fold] = _evaluate_fold(cfg, summary, speed_runs)
        doc = _document(identity, base, cfg, done, folds, kind)
        atomic_write(path, dumps(doc, indent=1))
    return doc


def _document(
    identity: dict[str, Any],
    base: dict[str, Any],
    cfg: Any,
    done: dict[int, dict[str, Any]],
    folds: int,
    kind: str,
) -> dict[str, Any]:
    """cv.json's document; ``config`` is a fold run's resolved config.json (all folds share it
    but ``fold``), which ``gknet report`` reads the network and dataset from."""
    from gkdata.inputs import read_json

    results = [done[f] for f in sorted(done)]
    mean, std = summarise(results)
    run_cfg = (
        read_json(Path(results[-1]["run"]) / "config.json", what="run config") if results else asdict(cfg)
    )
    config = {k: v for k, v in run_cfg.items() if k not in ("store", "out", "fold")}
    devices = sorted({str(r["device"]) for r in results if r.get("device")})
    return {
        **CV_FORMAT,
        **identity,
        "folds_kind": kind,
        "arch": config.get("arch"),
        "dataset": config.get("preset"),
        "device": ", ".join(devices) or None,
        "overrides": base["overrides"],
        "config": config,
        "finished": len(results) == folds,
        "fold_results": results,
        "mean": mean,
        "std": std,
    }


def format_cv(doc: dict[str, Any]) -> str:
    """``cv.json`` as a text table: one line per fold, then mean +- std (percent, fps)."""

    def pct(v: float | None) -> str:
        return "-" if v is None else f"{100 * v:.1f}"

    lines = [f"{'fold':>4}  {'test':>5}  {'top-1':>6}  {'no filter':>9}  {'top-5':>6}  {'fps':>7}  device"]
    for r in doc["fold_results"]:
        fps = "-" if r["fps"] is None else f"{r['fps']:.1f}"
        lines.append(
            f"{r['fold']:>4}  {r['test_samples']:>5}  {pct(r['top1']):>6}  {pct(r['top1_no_filter']):>9}  "
            f"{pct(r['top5']):>6}  {fps:>7}  {r['device']}"
        )
    mean, std = doc["mean"], doc["std"]

    def pm(m: str, scale: float) -> str:
        if mean[m] is None:
            return "-"
        s = "" if std[m] is None else f" +- {scale * std[m]:.1f}"
        return f"{scale * mean[m]:.1f}{s}"

    # under 80 columns a line (a terminal's width, a pipe's): the mean on lines of its own
    lines.append(
        f"mean +- std over {len(doc['fold_results'])} of {doc['folds']} {doc.get('folds_kind', doc['mode'])}-wise folds: "
        f"top-1 {pm('top1', 100)} %,"
    )
    lines.append(f"  without the orientation filter {pm('top1_no_filter', 100)} %,")
    lines.append(f"  top-5 {pm('top5', 100)} %, fps {pm('fps', 1)}")
    return "\n".join(lines) + "\n"
