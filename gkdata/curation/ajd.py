"""Writing the AJD store: the kept images resized, incrementally and never half-written; its report.

The settled per-grasp decisions of the journal (``review --grasps``) are applied to each image
written (:mod:`gkdata.curation.grasp_apply`: drops and additions); every grasp of the AJD carries
its origin in ``/derived/grasp_origins``; the report counts the grasps dropped and added by
reason (``grasp_edits``). The ratios (and so the rule decisions) are the source's, before edits.
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .decisions import CurationError, CurationParams, Decision, decide, ratio_histogram
from .grasp_apply import AppliedGrasps, EditCounts, apply_grasp_edits, edits_digest
from .grasp_review import grasp_edits
from .journal import JournalError, JournalState, journal_path, read_journal, utc_now
from .ratio import RATIO_PARAMS, Progress, RatioTable, ratios_for_store
from .resize import RESIZE_VERSION, resize_sample

if TYPE_CHECKING:  # pragma: no cover
    from gkdata.store import Store

REPORT_FORMAT = "gkdata-ajd-report"
REPORT_VERSION = "1.2"

#: version of /derived/grasp_origins (recorded in /derived/curation attrs)
GRASP_ORIGINS_VERSION = 1


def _sample_attr(store: Store, key: str, name: str) -> str | None:
    """A sample group attribute as stored (the provenance ``files`` JSON, say), without reading arrays."""
    a = store.group(key).attrs
    return str(a[name]) if name in a else None


def _extra_of(d: Decision, digest: str | None = None) -> dict[str, Any]:
    """A sample's ``extra``: its decision, and the digest of the grasp edits applied to it."""
    extra = {"ratio": d.ratio, "decision": d.decision, "origin": d.origin, "reason": d.reason}
    if digest is not None:
        extra["grasp_edits"] = digest
    return extra


def decisions_csv(decisions: Sequence[Decision]) -> str:
    """The ``--report`` CSV: header ``key,ratio,grasps,decision,origin``, one row per image in store
    order; ratio with 6 decimals, empty when the image has none."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["key", "ratio", "grasps", "decision", "origin"])
    for d in decisions:
        w.writerow([d.key, "" if d.ratio is None else f"{d.ratio:.6f}", d.grasps, d.decision, d.origin])
    return buf.getvalue()


def _report(
    decisions: Sequence[Decision],
    selected: Sequence[Decision],
    params: CurationParams,
    *,
    source: Path,
    output: Path,
    cached: bool,
    ratio_seconds: float,
    journal: dict[str, Any],
    applied: Mapping[str, AppliedGrasps],
    edit_counts: EditCounts,
) -> dict[str, Any]:
    counts = Counter(d.decision for d in decisions)
    by_reason: Counter[str] = Counter()
    for d in decisions:
        if d.decision == "drop":
            by_reason["reviewer" if d.origin != "rule" else (d.reason or "ratio_below")] += 1
    total = int(sum(d.grasps for d in decisions))
    g_out = [len(applied[d.key].grasps) for d in selected]
    return {
        "format": REPORT_FORMAT,
        "format_version": REPORT_VERSION,
        "source": str(source),
        "output": str(output),
        "params": asdict(params),
        "samples": len(decisions),
        "kept": counts.get("keep", 0),
        "dropped": counts.get("drop", 0),
        "pending": counts.get("pending", 0),
        "in_output": len(selected),
        "dropped_by_reason": dict(sorted(by_reason.items())),
        "decided_by": dict(sorted(Counter(d.origin for d in decisions).items())),
        "conflicts": sum(d.decision == "pending" and d.reason == "conflict" for d in decisions),
        "ratio_histogram": ratio_histogram([d.ratio for d in decisions if d.ratio is not None]),
        "grasps": {
            "total": total,
            "in_output": int(sum(g_out)),
            "share_in_output": (sum(g_out) / total) if total else 0.0,
            "per_image_in_output": {
                "min": int(min(g_out, default=0)),
                "mean": float(np.mean(g_out)) if g_out else 0.0,
                "max": int(max(g_out, default=0)),
            },
            "per_image_all": {
                "min": int(min((d.grasps for d in decisions), default=0)),
                "mean": float(np.mean([d.grasps for d in decisions])) if decisions else 0.0,
                "max": int(max((d.grasps for d in decisions), default=0)),
            },
        },
        "ratios": {"cached": cached, "seconds": round(ratio_seconds, 4)},
        "journal": journal,
        "grasp_edits": edit_counts.to_json(),
    }


def build_ajd(
    source: str | os.PathLike[str],
    out: str | os.PathLike[str],
    params: CurationParams,
    *,
    progress: Progress | None = None,
) -> tuple[dict[str, Any], list[Decision]]:
    """Build (or bring up to date) the AJD store at ``out`` from the Jacquard store ``source``.

    1. ratios: from the source's cache, else computed and cached (:func:`ratios_for_store`);
    2. decisions: rules, then the reviewers' decisions of the journal ``<source>.review.jsonl``;
    3. the kept images (and the pending ones with ``pending="include"``), in source order, resized
       to ``params.size`` (:func:`resize_sample`) with ``extra = {ratio, decision, origin, reason}``.

    Incremental and idempotent: a sample already in an AJD store at ``out`` that was built with the
    same size and resize version from the same source files is copied as it is stored (no
    re-resizing; only its ``extra`` is updated); only new samples are resized. When nothing at all
    changed the file is left untouched (``report["written"]`` is False). The store is written by
    :class:`gkdata.store.StoreBuilder`: ``out`` is never half-written.

    The ratio cache is written into ``source`` only after the AJD store is complete, so a build
    that fails leaves ``source`` as it was.

    Returns:
        ``(report, decisions)``: the report (``schemas/ajd-report.schema.json``) and every
        image's decision in source order.

    Raises:
        CurationError: ``out`` is the source, or exists and is not an AJD store built by this
            function; the source or the journal cannot be read.
    """
    deferred: list[Callable[[], None]] = []
    result = _build_ajd(source, out, params, progress=progress, defer=deferred)
    for write in deferred:
        write()
    return result


def _build_ajd(
    source: str | os.PathLike[str],
    out: str | os.PathLike[str],
    params: CurationParams,
    *,
    progress: Progress | None,
    defer: list[Callable[[], None]],
) -> tuple[dict[str, Any], list[Decision]]:
    """:func:`build_ajd` with the cache write of the ratios appended to ``defer``."""
    from gkdata.store import open_store

    t0 = time.perf_counter()
    src_path, out_path = Path(source), Path(out)
    _check_source(src_path, out_path)
    table, cached, jstate = _ratios_and_journal(src_path, progress, defer)
    t_ratio = time.perf_counter() - t0
    decisions = decide(table, params, jstate.effective)
    selected = [
        d
        for d in decisions
        if d.decision == "keep" or (params.pending == "include" and d.decision == "pending")
    ]
    build = {"size": params.size, "resize_version": RESIZE_VERSION, "ratio_params": RATIO_PARAMS}
    journal = _journal_summary(jstate, set(table.keys))
    edits = grasp_edits(jstate)
    store = open_store(src_path)
    existing: Store | None = None
    try:
        counts = EditCounts()
        applied = {
            d.key: apply_grasp_edits(
                d.key,
                store.read(d.key, "grasps", writeable=False)["grasps"],
                edits.get(d.key),
                files_attr=_sample_attr(store, d.key, "files"),
                problems_attr=_sample_attr(store, d.key, "problems"),
                counts=counts,
            )
            for d in selected
        }
        extras = {d.key: _extra_of(d, edits_digest(edits.get(d.key))) for d in selected}
        existing, derived = _existing_ajd(out_path, build)
        reuse, up_to_date, unchanged = _plan(store, existing, derived, selected, params, extras)
        report = _report(
            decisions,
            selected,
            params,
            source=src_path,
            output=out_path,
            cached=cached,
            ratio_seconds=t_ratio,
            journal=journal,
            applied=applied,
            edit_counts=counts,
        )
        report.update(
            resized=0 if up_to_date else sum(not r for r in reuse.values()),
            copied=len(selected) if up_to_date else sum(reuse.values()),
            unchanged_samples=unchanged,
            written=not up_to_date,
            finished=utc_now(),
            seconds=round(time.perf_counter() - t0, 4),
        )
        if not up_to_date:
            derived_attrs = {
                "votes": _votes_json(decisions, jstate),
                "params": asdict(params),
                "build": build,
                "source": src_path.name,
                "journal_entries": len(jstate.entries),
                "grasp_origins_version": GRASP_ORIGINS_VERSION,
            }
            _write_ajd(
                out_path,
                src_path,
                store,
                existing,
                decisions,
                selected,
                reuse,
                derived_attrs,
                report,
                progress,
                t0,
                applied,
                extras,
            )
        return report, decisions
    finally:
        store.close()
        if existing is not None:
            existing.close()


def _plan(
    store: Store,
    existing: Store | None,
    derived: tuple[dict[str, np.ndarray], dict[str, Any]] | None,
    selected: Sequence[Decision],
    params: CurationParams,
    extras: Mapping[str, dict[str, Any]],
) -> tuple[dict[str, bool], bool, int]:
    """``(reuse, up_to_date, unchanged)``: per selected key, may its sample be copied from
    ``existing`` (the same source files and the same grasp edits); is ``existing`` already
    exactly what this build would write; how many reusable samples keep their ``extra`` too."""
    old_extra = {k: existing.extra(k) for k in existing.keys} if existing is not None else {}
    reuse = {
        d.key: existing is not None
        and d.key in old_extra
        and _sample_attr(existing, d.key, "files") == _sample_attr(store, d.key, "files")
        and (old_extra[d.key] or {}).get("grasp_edits") == extras[d.key].get("grasp_edits")
        for d in selected
    }
    up_to_date = (
        existing is not None
        and list(existing.keys) == [d.key for d in selected]
        and all(reuse.values())
        and all(old_extra[d.key] == extras[d.key] for d in selected)
        and derived is not None
        and derived[1].get("params") == asdict(params)
        and derived[1].get("grasp_origins_version") == GRASP_ORIGINS_VERSION
    )
    unchanged = sum(1 for d in selected if reuse[d.key] and old_extra.get(d.key) == extras[d.key])
    return reuse, up_to_date, unchanged


def _votes_json(decisions: Sequence[Decision], jstate: JournalState) -> list[str]:
    """Per image (in ``decisions``' order) the reviewers' votes in force as JSON text,
    ``{"ana": "keep", "bo": "reject"}`` (``{}`` without votes): who decided, kept in the AJD store."""
    out = []
    for d in decisions:
        v = jstate.votes.get(d.key, {})
        out.append(json.dumps({r: e.decision for r, e in v.items() if e.decision in ("keep", "reject")}))
    return out


def _journal_summary(jstate: JournalState, keys: set[str]) -> dict[str, Any]:
    """The report's ``journal`` part: file, decision lines, an ignored torn line, unknown keys."""
    return {
        "path": str(jstate.path),
        "entries": len(jstate.entries),
        "truncated": jstate.truncated,
        "unknown_keys": len({k for k in jstate.effective if k not in keys}),
    }


def _check_source(src_path: Path, out_path: Path) -> None:
    """Refuse an output that is the source, and a source that is not a Jacquard store."""
    from gkdata.store import StoreError, open_store

    if out_path.resolve() == src_path.resolve():
        raise CurationError(f"{out_path}: the AJD store cannot be the source store itself; choose another -o")
    try:
        with open_store(src_path) as s:
            kind = s.source
    except StoreError as exc:
        raise CurationError(str(exc)) from None
    if kind != "jacquard":
        raise CurationError(
            f"{src_path}: a {kind} store; build-ajd curates a Jacquard store (gkdata ingest jacquard)"
        )


def _ratios_and_journal(
    src_path: Path, progress: Progress | None, defer: list[Callable[[], None]]
) -> tuple[RatioTable, bool, JournalState]:
    """The source's ratios (cached or computed; the cache write deferred) and its journal."""
    from gkdata.store import StoreError

    try:
        table, cached = ratios_for_store(src_path, progress=progress, defer=defer)
    except StoreError as exc:
        raise CurationError(str(exc)) from None
    try:
        jstate = read_journal(journal_path(src_path))
    except JournalError as exc:
        raise CurationError(str(exc)) from None
    return table, cached, jstate


def _existing_ajd(
    out_path: Path, build: dict[str, Any]
) -> tuple[Store | None, tuple[dict[str, np.ndarray], dict[str, Any]] | None]:
    """``(store, its /derived/curation)`` of an AJD store already at ``out_path`` whose samples may
    be copied (built with the same ``build`` parameters); ``(None, derived)`` when it must be
    resized anew, ``(None, None)`` when there is none. Anything else at ``out_path`` is refused."""
    from gkdata.store import StoreError, open_store, read_derived

    if not out_path.exists():
        return None, None
    try:
        existing = open_store(out_path)
        derived = read_derived(existing, "curation")
    except StoreError as exc:
        raise CurationError(
            f"{out_path} exists and is not a gkdata store ({exc}); remove it or choose another -o"
        ) from None
    if derived is None or existing.source != "ajd":
        existing.close()
        raise CurationError(
            f"{out_path} exists and is not an AJD store made by build-ajd; remove it or choose another -o"
        )
    if derived[1].get("build") != build:
        existing.close()
        return None, derived  # other size or resize version: resize everything again
    return existing, derived


def _write_ajd(
    out_path: Path,
    src_path: Path,
    store: Store,
    existing: Store | None,
    decisions: Sequence[Decision],
    selected: Sequence[Decision],
    reuse: Mapping[str, bool],
    derived_attrs: dict[str, Any],
    report: dict[str, Any],
    progress: Progress | None,
    t0: float,
    applied: Mapping[str, AppliedGrasps],
    extras: Mapping[str, dict[str, Any]],
) -> None:
    """Write the AJD store (StoreBuilder: never half-written): the reusable samples copied from
    ``existing``, the others resized from ``store`` with their grasps edited (``applied``); the
    decisions of every image as ``/derived/curation``, every grasp's origin as
    ``/derived/grasp_origins``; the report."""
    from gkdata.store import StoreBuilder

    votes = derived_attrs.pop("votes")
    curation_arrays = {
        "keys": np.asarray([d.key for d in decisions], dtype=object),
        "ratio": np.asarray([np.nan if d.ratio is None else d.ratio for d in decisions], np.float64),
        "grasps": np.asarray([d.grasps for d in decisions], np.int64),
        "decision": np.asarray([d.decision for d in decisions], dtype=object),
        "origin": np.asarray([d.origin for d in decisions], dtype=object),
        "votes": np.asarray(votes, dtype=object),
    }
    with StoreBuilder(
        out_path, source="ajd", codec=str(store.h5.attrs.get("codec", "gzip")), creator="gkdata build-ajd"
    ) as b:
        for i, d in enumerate(selected):
            if reuse[d.key]:
                assert existing is not None
                b.copy_sample(existing, d.key, extra=extras[d.key])
            else:
                sample = store[d.key]
                sample.grasps = applied[d.key].grasps
                try:
                    resized, _ = resize_sample(sample, derived_attrs["params"]["size"])
                except ValueError as exc:  # a sample the store lost its image of
                    raise CurationError(f"{src_path}: {exc}; the store is damaged") from None
                b.add_sample(resized, extra=extras[d.key])
            if progress is not None:
                progress("build", i + 1, len(selected))
        b.set_derived("curation", curation_arrays, derived_attrs)
        got = [applied[d.key] for d in selected]
        b.set_derived(
            "grasp_origins",
            {
                "keys": np.asarray([d.key for d in selected], dtype=object),
                "offsets": np.cumsum([0] + [len(a.grasps) for a in got]).astype(np.int64),
                "origin": np.asarray([o for a in got for o in a.origins], dtype=object),
                "grasp_id": np.asarray([i for a in got for i in a.ids], dtype=object),
                "added": np.asarray([x for a in got for x in a.added], bool),
            },
            {"version": GRASP_ORIGINS_VERSION},
        )
        report["seconds"] = round(time.perf_counter() - t0, 4)
        b.set_report(report)


def _json_default(o: Any) -> Any:  # pragma: no cover - numpy scalars in reports
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o).__name__)


def report_json(report: Mapping[str, Any]) -> str:
    """The report as indented strict JSON (numpy scalars converted, non-finite floats as null)."""
    from gkdata.outputs import dumps

    return dumps(report, indent=2, default=_json_default)
