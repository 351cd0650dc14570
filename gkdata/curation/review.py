"""The review of the pending images: the queue of a store, the decisions a reviewer types or gives
in a CSV, and the session that shows each image and records each answer.

Everything a ``gkdata review`` does apart from parsing its options and printing lives here, so
tests and other programs drive it without the command line:

- :func:`load_review`: every image's decision, the review queue and the journal of a store;
- :func:`parse_action`, :func:`parse_reason`: what a typed answer means (``k``/``keep``, ... and
  a reason's menu number or free text);
- :func:`read_decisions_csv` / :func:`apply_csv`: a CSV ``key,decision,reason,reviewer`` checked
  line by line (bad lines reported with their line number) and recorded in the journal;
- :func:`queue_listing`: the queue as the ``--list --json`` object;
- :func:`run_review`: one session: each queued image logged to the viewer, the answer asked for
  through a callback, recorded (fsync'd) at once; ``undo`` takes back the reviewer's last decision.

Errors: :class:`ReviewUsageError` for what the user gave wrong (a CSV without its header, bad
thresholds: the CLI's exit 2), :class:`~gkdata.curation.decisions.CurationError` for an input or
output that cannot be used (exit 3). The messages name the file, line and value.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .decisions import CurationError, CurationParams, Decision, decide, review_queue
from .journal import (
    REASONS,
    JournalError,
    JournalState,
    JournalWriter,
    check_reviewer,
    journal_path,
    read_journal,
)
from .ratio import ratios_for_store

__all__ = [
    "ACTIONS",
    "ReviewUsageError",
    "ReviewSummary",
    "default_reviewer",
    "load_review",
    "parse_action",
    "parse_reason",
    "read_decisions_csv",
    "apply_csv",
    "queue_listing",
    "run_review",
]

#: What a typed answer means (the prompt's letters and words).
ACTIONS = {
    "k": "keep",
    "keep": "keep",
    "r": "reject",
    "reject": "reject",
    "s": "skip",
    "skip": "skip",
    "u": "undo",
    "undo": "undo",
    "q": "quit",
    "quit": "quit",
}

CSV_HEADER = ["key", "decision", "reason", "reviewer"]


class ReviewUsageError(CurationError):
    """Something the user gave cannot be used as given (a CSV without its header, bad thresholds)."""


def default_reviewer() -> str:
    """The login name, or ``reviewer`` when there is none."""
    import getpass

    try:
        return getpass.getuser()
    except Exception:
        return "reviewer"


def load_review(
    store: str | os.PathLike[str], order: str, keep_above: float, drop_below: float
) -> tuple[list[Decision], list[Decision], JournalState]:
    """(all decisions, review queue, journal state) of ``store`` for the rule band
    ``drop_below .. keep_above``.

    Raises:
        ReviewUsageError: thresholds that do not make a band.
        CurationError: the store or its journal cannot be read, or the ratio cache not written.
    """
    from gkdata.store import StoreError

    try:
        params = CurationParams(keep_above=keep_above, drop_below=drop_below)
    except ValueError as exc:
        raise ReviewUsageError(str(exc)) from None
    try:
        table, _ = ratios_for_store(store)
        state = read_journal(journal_path(store))
    except (StoreError, JournalError, CurationError) as exc:
        raise CurationError(str(exc)) from None
    except OSError as exc:  # a full disk while caching the ratios: the store is left as it was
        raise CurationError(f"{store}: could not cache the ratios ({exc.strerror or exc})") from None
    decisions = decide(table, params, state.effective)
    return decisions, review_queue(decisions, order=order), state


def parse_action(text: str) -> str | None:
    """``keep``, ``reject``, ``skip``, ``undo`` or ``quit`` for a typed answer, None if it is none."""
    return ACTIONS.get(text.strip().lower())


def parse_reason(text: str) -> str:
    """A reject's reason: a menu number (1-based into :data:`REASONS`) or the free text, stripped."""
    t = text.strip()
    if t.isdigit() and 1 <= int(t) <= len(REASONS):
        return REASONS[int(t) - 1]
    return t


#: One CSV decision: (key, decision, reason or None, reviewer).
CsvDecision = tuple[str, str, "str | None", str]


def read_decisions_csv(
    path: str | os.PathLike[str], reviewer: str, known: set[str], *, store: str
) -> tuple[list[CsvDecision], list[str]]:
    """The good decisions of a CSV ``key,decision,reason,reviewer`` and its bad lines.

    A line is bad (reported with ``FILE:LINE``, never recorded) when it has not 4 columns, names
    no sample of ``known``, has a decision other than keep / reject, a reject without a reason or
    an unusable reviewer name; a key on several rows records none of them. An empty reviewer
    column is ``reviewer``.

    Raises:
        CurationError: the file cannot be read (or is over the 64 MB cap).
        ReviewUsageError: its first line is not the header ``key,decision,reason,reviewer``.
    """
    from gkdata.outputs import TEXT_CAPS, InputTooLargeError, read_capped

    try:
        text = read_capped(path, TEXT_CAPS["csv"], what="CSV file").decode("utf-8-sig")
    except (OSError, UnicodeDecodeError, InputTooLargeError) as exc:
        raise CurationError(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows or [c.strip() for c in rows[0]] != CSV_HEADER:
        got = ",".join(rows[0]) if rows else "an empty file"
        raise ReviewUsageError(f"{path}:1: expected the header key,decision,reason,reviewer; got {got!r}")
    good: list[CsvDecision] = []
    bad: list[str] = []
    lines: dict[str, list[int]] = {}
    for n, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        checked = _csv_row(row, f"{path}:{n}", reviewer, known, store)
        if isinstance(checked, str):
            bad.append(checked)
            continue
        good.append(checked)
        lines.setdefault(checked[0], []).append(n)
    repeated = {k: ns for k, ns in lines.items() if len(ns) > 1}
    for k, ns in repeated.items():  # which row was meant is not ours to guess: none of them is recorded
        bad.append(
            f"{path}:{ns[0]}: sample {k!r} has {len(ns)} rows (lines {', '.join(map(str, ns))}); none recorded"
        )
    return [g for g in good if g[0] not in repeated], bad


def _csv_row(row: list[str], where: str, reviewer: str, known: set[str], store: str) -> CsvDecision | str:
    """One CSV row checked: the decision, or the bad line's message."""
    if len(row) != 4:
        return f"{where}: expected 4 columns key,decision,reason,reviewer; got {len(row)} (value {','.join(row)!r})"
    key, decision, reason, who = (c.strip() for c in row)
    if key not in known:
        return f"{where}: no sample {key!r} in {store}"
    if decision not in ("keep", "reject"):
        return f"{where}: decision must be keep or reject (value {decision!r})"
    if decision == "reject" and not reason:
        return f"{where}: a reject needs a reason: {', '.join(REASONS)} or free text"
    try:
        who = check_reviewer(who or reviewer)
    except ValueError as exc:
        return f"{where}: {exc}"
    return key, decision, reason or None, who


def apply_csv(
    store: str, path: str | os.PathLike[str], reviewer: str, known: set[str]
) -> tuple[int, list[str]]:
    """Record the good decisions of the CSV at ``path`` (:func:`read_decisions_csv`) in the
    journal of ``store``, as ``reviewer``; returns (recorded, bad lines).

    Raises:
        CurationError: the file, or the journal, cannot be used (a full disk: the decisions
            recorded before it stay, fsync'd; the rest are not).
        ReviewUsageError: the CSV has no header.
    """
    good, bad = read_decisions_csv(path, reviewer, known, store=store)
    try:
        with JournalWriter(store, reviewer=reviewer) as w:
            for key, decision, reason, who in good:
                w.record(key, decision, reason=reason, reviewer=who)
    except JournalError as exc:
        raise CurationError(str(exc)) from None
    except OSError as exc:
        raise CurationError(
            f"{store}: could not record the decisions in its journal ({exc.strerror or exc})"
        ) from None
    return len(good), bad


def queue_listing(queue: Sequence[Decision], store: str) -> dict[str, Any]:
    """The ``review --list --json`` object: the store, the pending count, each queued image."""
    return {
        "store": store,
        "pending": len(queue),
        "queue": [
            {
                "position": i + 1,
                "key": d.key,
                "ratio": d.ratio,
                "grasps": d.grasps,
                "skipped": d.reviewed == "skip",
            }
            for i, d in enumerate(queue)
        ],
    }


@dataclass
class ReviewSummary:
    """What a session did: decisions and undos recorded, images left of the queue."""

    decided: int
    undone: int
    left: int
    total: int
    journal: Path
    rrd: Path | None = None


#: ``ask(decision, position, total) -> (action, reason)``: the reviewer's answer on one image;
#: action ``keep``, ``reject`` (with a reason), ``skip``, ``undo`` or ``quit``.
Ask = Callable[[Decision, int, int], tuple[str, "str | None"]]
#: ``say(line, err)``: a line for the reviewer (``err``: for stderr).
Say = Callable[[str, bool], None]


def run_review(
    store_path: str,
    writer: JournalWriter,
    queue: Sequence[Decision],
    *,
    ask: Ask,
    say: Say,
    viewer: str = "spawn",
    rrd: str | None = None,
    web_port: int = 9090,
    grpc_port: int = 9876,
) -> ReviewSummary:
    """One review session over ``queue``: each image logged to the viewer (:mod:`.viewer`), the
    answer taken from ``ask`` and recorded through ``writer`` at once (fsync'd), until the queue
    is done or the answer is ``quit``. ``undo`` takes back the writer's reviewer's last decision
    (of this session: its image comes back next; of an earlier one: pending again next time).

    Raises:
        CurationError: the store cannot be opened, or the viewer not started.
    """
    from gkdata.store import StoreError, open_store

    from .viewer import open_review_viewer

    try:
        store = open_store(store_path)
    except StoreError as exc:
        raise CurationError(str(exc)) from None
    if viewer == "save" and rrd is None:
        rrd = f"{store_path}.review.rrd"
    try:
        v = open_review_viewer(
            viewer,
            path=rrd,
            web_port=web_port,
            grpc_port=grpc_port,
            recording_id=f"review/{Path(store_path).name}",
        )
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        store.close()
        raise CurationError(f"cannot start the viewer: {exc}") from None
    if v.url:
        say(f"rerun web viewer (this machine only): {v.url}", True)
    try:
        summary = _review_loop(store, writer, queue, v, ask=ask, say=say)
    finally:
        v.close()
        store.close()
        if v.path is not None:
            say(f"wrote {v.path} (open it with: rerun {v.path})", True)
    summary.rrd = v.path
    return summary


def _review_loop(
    store: Any, writer: JournalWriter, queue: Sequence[Decision], v: Any, *, ask: Ask, say: Say
) -> ReviewSummary:
    from .viewer import log_review_item

    total = len(queue)
    by_key = {d.key: d for d in queue}
    todo = [d.key for d in queue]  # what is left, in order
    decided = undone = 0
    pos = 0
    while pos < len(todo):
        key = todo[pos]
        d = by_key[key]
        log_review_item(v.rec, store[key], d, position=pos + 1, total=total)
        v.rec.flush()
        ratio = "none" if d.ratio is None else f"{d.ratio:.3f}"
        say(f"[{pos + 1} of {total}] {key}  ratio {ratio}  {d.grasps} grasps", False)
        action, reason = ask(d, pos + 1, total)
        if action == "quit":
            break
        if action == "undo":
            back = _undo(writer, todo, pos, by_key, say)
            if back is not None:
                undone += 1
                pos = back
            continue
        writer.record(key, action, reason=reason)
        decided += 1
        pos += 1
    left = len(todo) - pos
    say(
        f"{decided} decisions" + (f" and {undone} undos" if undone else "") + f" recorded in {writer.path}; "
        f"{left} of {total} left" + ("; run review again to continue" if left else ""),
        False,
    )
    return ReviewSummary(decided, undone, left, total, writer.path)


def _undo(
    writer: JournalWriter, todo: list[str], pos: int, by_key: dict[str, Decision], say: Say
) -> int | None:
    """Take back the reviewer's last decision; its image (when in this queue) moves to where the
    session goes on, so it is shown next. Returns the new queue position, None when there is
    nothing to undo."""
    history = writer.state.history.get(writer.reviewer, [])
    if not history:
        say("  nothing to undo", False)
        return None
    last = history[-1]
    writer.record(last, "undo")
    if last in by_key:
        idx = todo.index(last)
        if idx < pos:
            todo.pop(idx)
            pos -= 1
            todo.insert(pos, last)
        else:
            todo.insert(pos, todo.pop(idx))
    else:
        say(f"  {last} was decided in an earlier session; it is pending again for the next review", False)
    say(f"  undone: {last}", False)
    return pos
