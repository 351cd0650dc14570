"""``gknet report``: our results in the layout of the paper's tables, the paper's numbers beside them.

The paper's published numbers are data (``gknet/paper_results.json``, each table with the table of
the paper it comes from). Our results are read from the folders the commands write:

- a training run (``gknet train --out RUN``): its ``config.json`` says the network, the dataset
  (18 orientation classes: Cornell; 36: the AJD) and the split (image- or object-wise), and the
  evaluation ``gknet eval --checkpoint RUN/best.pt`` wrote beside it: ``eval-test.json`` (the
  summary, with the speed and the device it was measured on) or, from older runs, only
  ``eval-test.jsonl`` (per-sample rows: accuracies, no speed);
- a cross-validation (``gknet cv --out DIR``): ``DIR/cv.json``, whose mean over the folds is the
  result and whose standard deviation is shown beside it.

Accuracies are percentages (the paper's unit); a difference is ours minus the paper's, in
percentage points (and fps). The paper's speeds come from its GPU; ours from the device named.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = ["Result", "ReportError", "TABLES", "load_result", "paper_tables", "build_report"]

#: the tables ``--table`` accepts, in the paper's order
TABLES = ("backbone-cornell", "backbone-ajd", "cornell", "ajd")

_METRICS = ("top1", "top1_no_filter", "top5", "fps")


class ReportError(ValueError):
    """A folder that holds no result we can read (the folder and what is missing named)."""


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


def paper_tables() -> dict[str, Any]:
    """The paper's tables as shipped in ``gknet/paper_results.json``."""
    return json.loads((resources.files("gknet") / "paper_results.json").read_text())


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"{path}: cannot be read: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path}:{exc.lineno}: not JSON: {exc.msg}") from exc


def _dataset(cfg: dict[str, Any], where: Path) -> str:
    if cfg.get("preset") in ("cornell", "ajd"):
        return str(cfg["preset"])
    classes = cfg.get("num_classes")
    if classes in (18, 36):
        return "cornell" if classes == 18 else "ajd"
    raise ReportError(
        f"{where}: cannot tell the dataset (preset {cfg.get('preset')!r}, num_classes {classes!r})"
    )


def _split_mode(cfg: dict[str, Any]) -> str:
    if cfg.get("folds"):
        return str(cfg.get("fold_mode") or "image")
    return "image" if cfg.get("image_wise_split") else "object"


def _pct(x: Any) -> float | None:
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else 100.0 * float(x)


def _run_metrics(run: Path) -> tuple[dict[str, float | None], str | None, int | None]:
    summary = run / "eval-test.json"
    if summary.is_file():
        rep = _read_json(summary)
        speed = rep.get("speed") or {}
        metrics = {
            "top1": _pct(rep.get("top1_accuracy")),
            "top1_no_filter": _pct(rep.get("top1_accuracy_no_filter")),
            "top5": _pct(rep.get("top5_accuracy")),
            "fps": speed.get("fps"),
        }
        return metrics, speed.get("device"), rep.get("samples")
    rows_file = run / "eval-test.jsonl"
    if not rows_file.is_file():
        raise ReportError(
            f"{run}: no evaluation: run 'gknet eval --checkpoint {run / 'best.pt'}' first "
            "(it writes eval-test.json there)"
        )
    rows = []
    for n, line in enumerate(rows_file.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ReportError(f"{rows_file}:{n}: not JSON: {exc.msg}") from exc
    if not rows:
        raise ReportError(f"{rows_file}: no evaluated samples")

    def mean(k: str) -> float:
        return 100.0 * sum(bool(r[k]) for r in rows) / len(rows)

    return (
        {"top1": mean("top1"), "top1_no_filter": mean("top1_no_filter"), "top5": mean("top5"), "fps": None},
        None,
        len(rows),
    )


def _load_run(run: Path) -> Result:
    cfg = _read_json(run / "config.json")
    metrics, device, samples = _run_metrics(run)
    return Result(
        path=str(run),
        kind="run",
        arch=str(cfg.get("arch")),
        dataset=_dataset(cfg, run / "config.json"),
        split_mode=_split_mode(cfg),
        metrics=metrics,
        device=device,
        samples=samples,
    )


def _load_cv(path: Path) -> Result:
    cv = _read_json(path)
    cfg = cv.get("config") or {}
    mean, std = cv.get("mean") or {}, cv.get("std") or {}

    def pick(d: dict[str, Any], k: str) -> float | None:
        v = d.get(k)
        if v is None:
            return None
        return float(v) if k == "fps" else _pct(v)

    done = cv.get("fold_results") or []
    devices = sorted({f["device"] for f in done if isinstance(f, dict) and f.get("device")})
    return Result(
        path=str(path.parent),
        kind="cv",
        arch=str(cv.get("arch") or cfg.get("arch")),
        dataset=str(cv.get("dataset") or _dataset(cfg, path)),
        split_mode=str(cv.get("mode") or _split_mode(cfg)),
        metrics={k: pick(mean, k) for k in _METRICS},
        spread={k: pick(std, k) for k in _METRICS},
        device=cv.get("device") or ", ".join(devices) or None,
        folds=len(done),
    )


def load_result(path: str | Path) -> Result:
    """Our result in ``path``: a cross-validation folder (``cv.json``) or a training run folder."""
    p = Path(path)
    if p.is_file() and p.name == "cv.json":
        return _load_cv(p)
    if not p.is_dir():
        raise ReportError(f"{p}: not a run or cross-validation folder")
    if (p / "cv.json").is_file():
        return _load_cv(p / "cv.json")
    if (p / "config.json").is_file():
        return _load_run(p)
    raise ReportError(f"{p}: holds neither cv.json (gknet cv) nor config.json (gknet train)")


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
    rows, used = [], set()
    for paper in table["rows"]:
        mine = [r for r in results if r.arch == paper["arch"] and r.dataset == table["dataset"]]
        ours: dict[str, Any] = {}
        if name == "cornell":  # image-wise and object-wise columns from results of each split
            for col, mode in (("top1_image", "image"), ("top1_object", "object")):
                best = _prefer([r for r in mine if r.split_mode == mode])
                if best is not None:
                    ours[col] = _cell(best, "top1")
                    used.add(best.path)
            fps_from = _prefer([r for r in mine if r.metrics.get("fps") is not None])
            if fps_from is not None:
                ours["fps"] = _cell(fps_from, "fps")
                used.add(fps_from.path)
        else:
            if table.get("split_mode"):
                mine = [r for r in mine if r.split_mode == table["split_mode"]]
            best = _prefer(mine)
            if best is not None:
                ours = {c: _cell(best, c) for c in table["columns"]}
                used.add(best.path)
        rows.append(_row(paper["approach"], paper["arch"], paper, table["columns"], ours))
    return rows, sorted(used)


def build_report(paths: list[str | Path], table: str | None = None) -> dict[str, Any]:
    """The report over our results in ``paths``: every table of the paper that one of them fills
    (or only ``table``), each row the paper's with ours, the difference and our device beside it.

    Results that fill no cell are listed in ``unplaced`` with the reason."""
    if table is not None and table not in TABLES:
        raise ReportError(f"unknown table {table!r}; the tables are {', '.join(TABLES)}")
    results = [load_result(p) for p in paths]
    paper = paper_tables()
    out_tables, placed = [], set()
    for name in TABLES if table is None else (table,):
        t = paper["tables"][name]
        rows, used = _fill(t, name, results)
        if table is None and not used:
            continue
        placed |= set(used)
        out_tables.append({"table": name, "source": t["source"], "columns": t["columns"], "rows": rows})
    unplaced = [
        {
            "path": r.path,
            "reason": f"{r.arch} on {r.dataset} ({r.split_mode}-wise) is in no row of the tables shown",
        }
        for r in results
        if r.path not in placed
    ]
    return {
        "format": "gknet-report",
        "format_version": "1.0",
        "paper": paper["paper"],
        "paper_fps_device": paper["fps_device"],
        "results": [r.__dict__ for r in results],
        "tables": out_tables,
        "unplaced": unplaced,
    }
