"""``gknet report``: our results in the layout of the paper's tables, the paper's numbers beside them.

The paper's published numbers are data (``gknet/paper_results.json``, each table with the table of
the paper it comes from). Our results are read from the folders the commands write:

- a training run (``gknet train --out RUN``): its ``config.json`` says the network, the dataset
  (18 orientation classes: Cornell; 36: the AJD) and the split (image- or object-wise), and every
  evaluation ``gknet eval --checkpoint RUN/best.pt [--split S]`` wrote beside it,
  ``eval-S.json`` (the summary, with the speed and the device it was measured on; any split,
  named in the output) or, from older runs, only ``eval-test.jsonl`` (per-sample rows:
  accuracies, no speed); a run without one gets a ``gknet eval`` command that works on it (a
  split of its store that holds images);
- a cross-validation (``gknet cv --out DIR``): ``DIR/cv.json``, whose mean over the folds is the
  result and whose standard deviation is shown beside it.

Every file is read capped (:func:`gkdata.inputs.read_json`) and checked before use: ``cv.json``
and the summaries against their schemas (accuracies are fractions in [0, 1]), a summary's image
counts and top-5 >= top-1, a cross-validation's mean and sample standard deviation against its
folds within :data:`CV_TOLERANCE`, and the fields of ``config.json`` the report uses. A file
that fails is a :class:`ReportError` naming it and the field (a JSON pointer).

Only held-out test results (a run's test split, a cross-validation's test folds) sit beside the
paper's rows; every other result given is still shown, in ``unplaced`` ("your runs"), with its
split and the reason. Accuracies are percentages (the paper's unit); a difference is ours minus
the paper's, in percentage points (and fps). The paper's speeds come from its GPU; ours from the
device named.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from gkdata.inputs import excerpt
from gknet.report_inputs import ReportError, link_note, read_result_json, refuse_constant

__all__ = [
    "CV_TOLERANCE",
    "Result",
    "TABLES",
    "build_report",
    "eval_hint",
    "is_test_split",
    "load_result",
    "load_results",
    "paper_tables",
]

#: the tables ``--table`` accepts, in the paper's order
TABLES = ("backbone-cornell", "backbone-ajd", "cornell", "ajd")

_METRICS = ("top1", "top1_no_filter", "top5", "fps")


@dataclass
class Result:
    """One of our results: a run's test evaluation, or a cross-validation's mean over its folds.

    ``metrics``: top1, top1_no_filter, top5 (percent) and fps, each None when not measured;
    ``spread``: the standard deviation over folds of the same names (cross-validations only)."""

    path: str
    kind: str  # "run" | "cv"
    arch: str
    dataset: str  # "cornell" | "ajd"
    split_mode: str  # "image" | "object"
    metrics: dict[str, float | None]
    spread: dict[str, float | None] = field(default_factory=dict)
    device: str | None = None
    folds: int | None = None
    samples: int | None = None
    split: str | None = None  # the evaluated split (eval summary ``split``), named in the output
    source: str | None = None  # the file the numbers come from


def paper_tables() -> dict[str, Any]:
    """The paper's tables as shipped in ``gknet/paper_results.json``."""
    return json.loads((resources.files("gknet") / "paper_results.json").read_text())


def _bounded(text: str, limit: int = 160) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _check_schema(doc: Any, schema: str, path: Path) -> None:
    """Refuse ``doc`` unless it conforms to ``schemas/<schema>.schema.json``: the first error names
    the field (a JSON pointer) and what is wrong."""
    from gkdata.schemas import load_schema, validate

    if not isinstance(doc, dict):
        raise ReportError(f"{path}: /: a {schema} file is a JSON object, this one is a {type(doc).__name__}")
    errors = validate(doc, load_schema(schema))
    if errors:
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise ReportError(f"{path}: not a valid {schema} file: {_bounded(errors[0])}{more}")


#: the config.json fields the report uses, checked against the train-config schema's definitions
_CONFIG_FIELDS = ("arch", "preset", "num_classes", "image_wise_split", "folds", "fold", "fold_mode", "store")


def _read_config(path: Path) -> dict[str, Any]:
    """A run's config.json, its fields that the report uses checked (an absent or null one is
    the preset's / off, except ``arch``, which must be there)."""
    from gkdata.schemas import load_schema, validate

    cfg = read_result_json(path, "run config")
    if not isinstance(cfg, dict):
        raise ReportError(f"{path}: the run config must be a JSON object, got {type(cfg).__name__}")
    props = load_schema("train-config")["properties"]
    for name in _CONFIG_FIELDS:
        if cfg.get(name) is None:
            if name == "arch":
                raise ReportError(f"{path}: /arch: the run config names no network")
            continue
        errors = validate(cfg[name], props[name])
        if errors:
            raise ReportError(f"{path}: /{name}: {_bounded(errors[0].removeprefix('/: '))}")
    return cfg


#: what a cross-validation's mean and standard deviation may differ from the folds' by (fractions
#: and fps; JSON keeps every float exactly, so only another writer's rounding is allowed for)
CV_TOLERANCE = 1e-6


def _check_summary(doc: dict[str, Any], path: Path) -> None:
    """An eval summary's own arithmetic: its images (evaluated + unusable = selected) and any-of-top-5
    at least top-1 (the top-1 prediction is one of the five)."""
    if doc["samples"] + len(doc["unusable"]) != doc["selected"]:
        raise ReportError(
            f"{path}: /samples: {doc['samples']} evaluated + {len(doc['unusable'])} unusable images "
            f"are not the {doc['selected']} selected"
        )
    for top1, top5 in (
        ("top1_accuracy", "top5_accuracy"),
        ("top1_accuracy_no_filter", "top5_accuracy_no_filter"),
    ):
        a, b = doc[top1], doc[top5]
        if a is not None and b is not None and b < a - CV_TOLERANCE:
            raise ReportError(f"{path}: /{top5}: {b} is below /{top1} {a} (the top-1 is one of the top 5)")


def _check_cv(cv: dict[str, Any], path: Path) -> None:
    """A cross-validation's folds against its header, and its mean / std against its folds."""
    folds = cv["fold_results"]
    numbers = [f["fold"] for f in folds]
    if len(set(numbers)) != len(numbers) or any(n >= cv["folds"] for n in numbers):
        raise ReportError(
            f"{path}: /fold_results: fold numbers {_bounded(str(numbers), 60)} must be distinct and below "
            f"folds {cv['folds']}"
        )
    if cv["finished"] != (len(folds) == cv["folds"]):
        raise ReportError(
            f"{path}: /finished: {cv['finished']} but {len(folds)} of {cv['folds']} folds are done"
        )
    if not folds:
        raise ReportError(f"{path}: no fold is finished yet (run the same gknet cv again to go on)")
    for m in ("top1", "top1_no_filter", "top5", "top5_no_filter", "fps"):
        vals = [f[m] for f in folds]
        if any(v is None for v in vals):
            want_mean = want_std = None
        else:
            want_mean = sum(vals) / len(vals)
            want_std = (
                math.sqrt(sum((v - want_mean) ** 2 for v in vals) / (len(vals) - 1))
                if len(vals) > 1
                else None
            )
        for part, want in (("mean", want_mean), ("std", want_std)):
            got = cv[part][m]
            if (got is None) != (want is None) or (
                got is not None and want is not None and abs(got - want) > CV_TOLERANCE
            ):
                what = "the mean" if part == "mean" else "the sample standard deviation"
                raise ReportError(
                    f"{path}: /{part}/{m}: {got} is not {what} of the {len(vals)} fold results "
                    f"({want}; tolerance {CV_TOLERANCE:g})"
                )


def _dataset(cfg: dict[str, Any], where: Path) -> str:
    if cfg.get("preset") in ("cornell", "ajd"):
        return str(cfg["preset"])
    classes = cfg.get("num_classes")
    if classes in (18, 36):
        return "cornell" if classes == 18 else "ajd"
    raise ReportError(
        f"{where}: cannot tell the dataset (preset {excerpt(cfg.get('preset'))}, num_classes {excerpt(classes)})"
    )


def _cv_dataset(cv: dict[str, Any], path: Path) -> str:
    """A cross-validation's dataset: its ``dataset``, which must agree with what its config says
    (the ``preset``, else the ``num_classes``: 18 Cornell, 36 the AJD) when the config says it."""
    cfg = cv["config"] if isinstance(cv.get("config"), dict) else {}
    said = cv.get("dataset")
    if not said:
        return _dataset(cfg, path)
    preset, classes = cfg.get("preset"), cfg.get("num_classes")
    if preset in ("cornell", "ajd") and preset != said:
        raise ReportError(f"{path}: /dataset: {excerpt(said)} but its config's preset is {excerpt(preset)}")
    if (
        preset not in ("cornell", "ajd")
        and classes in (18, 36)
        and said != ("cornell" if classes == 18 else "ajd")
    ):
        raise ReportError(
            f"{path}: /dataset: {excerpt(said)} but its config's num_classes is {classes} "
            f"({'Cornell' if classes == 18 else 'the AJD'})"
        )
    return str(said)


def _split_mode(cfg: dict[str, Any]) -> str:
    if cfg.get("folds"):
        return str(cfg.get("fold_mode") or "image")
    return "image" if cfg.get("image_wise_split") else "object"


def _pct(x: Any) -> float | None:
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else 100.0 * float(x)


def is_test_split(split: str | None) -> bool:
    """Whether an evaluation's ``split`` (eval-summary ``split``) is held-out test images: ``test``,
    or a fold's test part (``test (fold 2 of 5, image-wise)``); only those sit beside the paper's rows."""
    return split is not None and (split == "test" or split.startswith("test ("))


def _from_summary(run: Path, cfg: dict[str, Any], path: Path) -> Result:
    rep = read_result_json(path, "evaluation summary")
    _check_schema(rep, "eval-summary", path)
    _check_summary(rep, path)
    speed = rep.get("speed") or {}
    return Result(
        path=str(run),
        kind="run",
        arch=str(cfg["arch"]),
        dataset=_dataset(cfg, run / "config.json"),
        split_mode=_split_mode(cfg),
        metrics={
            "top1": _pct(rep["top1_accuracy"]),
            "top1_no_filter": _pct(rep["top1_accuracy_no_filter"]),
            "top5": _pct(rep["top5_accuracy"]),
            "fps": speed.get("fps"),
        },
        device=speed.get("device"),
        samples=rep["samples"],
        split=str(rep["split"]),
        source=str(path),
    )


def _from_rows(run: Path, cfg: dict[str, Any], rows_file: Path) -> Result:
    """An older run's evaluation: only its per-sample rows (``eval-test.jsonl``; accuracies, no speed)."""
    from gkdata.inputs import TEXT_CAPS, InputError, read_text

    try:
        text = read_text(rows_file, TEXT_CAPS["json"], what="per-sample results")
    except InputError as exc:
        raise ReportError(str(exc)) from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if line.strip():
            try:
                row = json.loads(line, parse_constant=refuse_constant)
            except (json.JSONDecodeError, RecursionError):
                raise ReportError(f"{rows_file}:{n}: not a JSON row") from None
            except ValueError as exc:  # NaN / Infinity
                raise ReportError(f"{rows_file}:{n}: {exc}") from None
            if not isinstance(row, dict) or not all(isinstance(row.get(k), bool) for k in _ROW_FLAGS):
                raise ReportError(f"{rows_file}:{n}: a row needs true / false {', '.join(_ROW_FLAGS)}")
            rows.append(row)
    if not rows:
        raise ReportError(f"{rows_file}: no evaluated samples")

    def mean(k: str) -> float:
        return 100.0 * sum(r[k] for r in rows) / len(rows)

    return Result(
        path=str(run),
        kind="run",
        arch=str(cfg["arch"]),
        dataset=_dataset(cfg, run / "config.json"),
        split_mode=_split_mode(cfg),
        metrics={
            "top1": mean("top1"),
            "top1_no_filter": mean("top1_no_filter"),
            "top5": mean("top5"),
            "fps": None,
        },
        samples=len(rows),
        split="test",
        source=str(rows_file),
    )


_ROW_FLAGS = ("top1", "top1_no_filter", "top5")


def _load_run(run: Path, only: Path | None = None) -> list[Result]:
    """The run's evaluations: every ``eval-*.json`` summary in it (or only ``only``), else an
    older run's ``eval-test.jsonl``; none: a ReportError whose hint is a command that works."""
    cfg = _read_config(run / "config.json")
    summaries = [only] if only is not None else sorted(run.glob("eval-*.json"))
    if summaries:
        found = [_from_summary(run, cfg, p) for p in summaries]
        return sorted(found, key=lambda r: not is_test_split(r.split))  # the test evaluation first
    if (run / "eval-test.jsonl").is_file():
        return [_from_rows(run, cfg, run / "eval-test.jsonl")]
    raise ReportError(f"{run}: not evaluated yet: {eval_hint(run, cfg)}")


def eval_hint(run: Path, cfg: dict[str, Any]) -> str:
    """What to run so that ``run`` has an evaluation: a ``gknet eval --checkpoint`` command with the
    run's checkpoint and store and a split that holds images of that store (test; else val, else
    all, said so), or what is missing for one."""
    import shlex

    ck = next((run / n for n in ("best.pt", "last.pt") if (run / n).is_file()), None)
    if ck is None:
        return f"it holds no checkpoint (best.pt / last.pt): let gknet train finish an epoch in {run}"
    store = cfg.get("store")
    cmd = f"gknet eval --checkpoint {shlex.quote(str(ck))} --store "
    if not isinstance(store, str) or not Path(store).is_file():
        return (
            f"run '{cmd}STORE' with the store it was trained on (config.json's store "
            f"{excerpt(store)} is not a file here)"
        )
    cmd += shlex.quote(store)
    counts = _split_counts(cfg, store)
    if counts is None or counts.get("test"):
        return f"run '{cmd}' (it writes {run / 'eval-test.json'}, which this report reads)"
    if counts.get("val"):
        return (
            f"its store's test split holds no images: run '{cmd} --split val' (the images that chose "
            f"best.pt: not held out, shown apart from the paper's rows), or train on a larger store"
        )
    return (
        f"its store's test and val splits hold no images: run '{cmd} --split all' (every image, the "
        f"training images included: shown apart from the paper's rows), or train on a larger store"
    )


def _split_counts(cfg: dict[str, Any], store: str) -> dict[str, int] | None:
    """Images in the run's test and val splits of ``store`` (None when they cannot be counted)."""
    from gkdata.store import StoreError, open_store

    try:
        if cfg.get("folds"):
            from gknet.training.config import fold_keys

            return {part: len(fold_keys(cfg, part)) for part in ("test", "val")}
        from gknet.data import split_keys

        s = open_store(store)
        try:
            image_wise = bool(cfg.get("image_wise_split"))
            return {part: len(split_keys(s, part, image_wise=image_wise)) for part in ("test", "val")}
        finally:
            s.close()
    except (StoreError, OSError, ValueError, KeyError, TypeError):
        return None


def _load_cv(path: Path) -> Result:
    cv = read_result_json(path, "cross-validation file")
    _check_schema(cv, "cv", path)
    _check_cv(cv, path)
    cfg = cv["config"]
    mean, std = cv["mean"], cv["std"]

    def pick(d: dict[str, Any], k: str) -> float | None:
        v = d.get(k)
        if v is None:
            return None
        return float(v) if k == "fps" else _pct(v)

    done = cv["fold_results"]
    devices = sorted({f["device"] for f in done if f.get("device")})
    arch = cv["arch"] or cfg.get("arch")
    if not isinstance(arch, str):
        raise ReportError(f"{path}: /arch: the cross-validation names no network")
    return Result(
        path=str(path.parent),
        kind="cv",
        arch=arch,
        dataset=_cv_dataset(cv, path),
        split_mode=str(cv["mode"]),
        metrics={k: pick(mean, k) for k in _METRICS},
        spread={k: pick(std, k) for k in _METRICS},
        device=cv["device"] or ", ".join(devices) or None,
        folds=len(done),
        samples=sum(int(f["test_samples"]) for f in done),
        split=f"test folds ({len(done)} of {cv['folds']})",
        source=str(path),
    )


def load_results(path: str | Path) -> list[Result]:
    """Our results in ``path``: a cross-validation (its folder or ``cv.json``: one result), a
    training run folder (one result per ``eval-*.json`` in it, the test evaluation first) or one
    ``eval-*.json`` file of a run."""
    p = Path(path)
    # a cv.json / eval-*.json that is no regular file (a link to /dev/zero, a folder, a broken
    # link) is still read: the reader's error says what it is
    if os.path.lexists(p) and not p.is_dir() and p.name == "cv.json":
        return [_load_cv(p)]
    if os.path.lexists(p) and not p.is_dir() and p.name.startswith("eval-") and p.suffix == ".json":
        if not (p.parent / "config.json").is_file():
            raise ReportError(f"{p}: no config.json beside it (a run folder of gknet train holds both)")
        return _load_run(p.parent, only=p)
    if not os.path.lexists(p):
        raise ReportError(f"{p}: no such file or folder")
    if not p.is_dir():
        raise ReportError(
            f"{p}: not a run folder, a cross-validation folder, cv.json or eval-*.json{link_note(p)}"
        )
    if os.path.lexists(p / "cv.json"):
        return [_load_cv(p / "cv.json")]
    if os.path.lexists(p / "config.json"):
        return _load_run(p)
    raise ReportError(f"{p}: holds neither cv.json (gknet cv) nor config.json (gknet train)")


def load_result(path: str | Path) -> Result:
    """The first of :func:`load_results` (a run's test evaluation when it has one)."""
    return load_results(path)[0]


def _diff(ours: float | None, paper: float | None) -> float | None:
    return None if ours is None or paper is None else ours - paper


def _row(
    approach: str, arch: str, paper: dict[str, Any], cols: list[str], ours: dict[str, Any]
) -> dict[str, Any]:
    """One table row: per column ours (with the result it came from), the paper's, the difference."""
    cells = {}
    for c in cols:
        o = ours.get(c)
        value = None if o is None else o[0]
        cells[c] = {
            "ours": value,
            "spread": None if o is None else o[1],
            "paper": paper.get(c),
            "difference": _diff(value, paper.get(c)),
            "from": None if o is None else o[2],
        }
    devices = sorted({o[3] for o in ours.values() if o is not None and o[3]})
    return {"approach": approach, "arch": arch, "cells": cells, "device": ", ".join(devices) or None}


def _cell(r: Result, metric: str) -> tuple[float | None, float | None, str, str | None]:
    return (r.metrics.get(metric), r.spread.get(metric), r.path, r.device if metric == "fps" else None)


def _prefer(results: list[Result]) -> Result | None:
    """Of several results for one cell: the cross-validation with the most folds, else the first."""
    if not results:
        return None
    return max(results, key=lambda r: (r.kind == "cv", r.folds or 0, -results.index(r)))


def _fill(table: dict[str, Any], name: str, results: list[Result]) -> tuple[list[dict[str, Any]], list[str]]:
    """The table's rows with ours filled from ``results`` (held-out test results only); and the
    sources of the results used."""
    rows, used = [], set()
    results = [r for r in results if _comparable(r)]
    for paper in table["rows"]:
        mine = [r for r in results if r.arch == paper["arch"] and r.dataset == table["dataset"]]
        ours: dict[str, Any] = {}
        if name == "cornell":  # image-wise and object-wise columns from results of each split
            for col, mode in (("top1_image", "image"), ("top1_object", "object")):
                best = _prefer([r for r in mine if r.split_mode == mode])
                if best is not None:
                    ours[col] = _cell(best, "top1")
                    used.add(str(best.source))
            fps_from = _prefer([r for r in mine if r.metrics.get("fps") is not None])
            if fps_from is not None:
                ours["fps"] = _cell(fps_from, "fps")
                used.add(str(fps_from.source))
        else:
            if table.get("split_mode"):
                mine = [r for r in mine if r.split_mode == table["split_mode"]]
            best = _prefer(mine)
            if best is not None:
                ours = {c: _cell(best, c) for c in table["columns"]}
                used.add(str(best.source))
        rows.append(_row(paper["approach"], paper["arch"], paper, table["columns"], ours))
    return rows, sorted(used)


def _comparable(r: Result) -> bool:
    """Whether ``r`` may sit beside the paper's numbers: a cross-validation's test folds, or a run
    evaluated on its held-out test split."""
    return r.kind == "cv" or is_test_split(r.split)


def _why_unplaced(r: Result, paper: dict[str, Any], shown: list[str]) -> str:
    """Why ``r`` is in no row of the tables shown (``shown``)."""
    if not _comparable(r):
        return (
            f"evaluated on split {r.split!r}, not on held-out test images (the paper's numbers are "
            "test results)"
        )
    archs = {row["arch"] for t in paper["tables"].values() for row in t["rows"]}
    if r.arch not in archs:
        return f"{r.arch} is none of the paper's networks ({', '.join(sorted(archs))})"
    fits = [
        n
        for n, t in paper["tables"].items()
        if t["dataset"] == r.dataset
        and (not t.get("split_mode") or t["split_mode"] == r.split_mode)
        and any(row["arch"] == r.arch for row in t["rows"])
    ]
    if fits:
        return f"its rows are in {', '.join(fits)}, not in the table shown ({', '.join(shown) or 'none'})"
    return f"{r.arch} on {r.dataset} ({r.split_mode}-wise) is in no row of the paper's tables"


def build_report(paths: list[str | Path], table: str | None = None) -> dict[str, Any]:
    """The report over our results in ``paths``: every table of the paper that one of them fills
    (or only ``table``), each row the paper's with ours, the difference and our device beside it.

    Only held-out test results fill the paper's rows. Every other result (another split, a network
    or dataset the paper's tables do not have, a table not shown) is in ``unplaced`` with its
    numbers and the reason, so that every result given is shown."""
    if table is not None and table not in TABLES:
        raise ReportError(f"unknown table {table!r}; the tables are {', '.join(TABLES)}")
    results = [r for p in paths for r in load_results(p)]
    paper = paper_tables()
    out_tables, placed = [], set()
    for name in TABLES if table is None else (table,):
        t = paper["tables"][name]
        rows, used = _fill(t, name, results)
        if table is None and not used:
            continue
        placed |= set(used)
        out_tables.append({"table": name, "source": t["source"], "columns": t["columns"], "rows": rows})
    shown = [t["table"] for t in out_tables]
    unplaced = [
        {**r.__dict__, "reason": _why_unplaced(r, paper, shown)}
        for r in results
        if str(r.source) not in placed
    ]
    return {
        "format": "gknet-report",
        "format_version": "1.1",
        "paper": paper["paper"],
        "paper_fps_device": paper["fps_device"],
        "results": [r.__dict__ for r in results],
        "tables": out_tables,
        "unplaced": unplaced,
    }
