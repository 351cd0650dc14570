"""The review of the pending images: the queue of a store, the decisions a reviewer types or gives
in a CSV, and the session that shows each image and records each answer.

Everything a ``gkdata review`` does apart from parsing its options and printing lives here, so
tests and other programs drive it without the command line:

- :func:`load_review`: every image's decision, the review queue and the journal of a store;
- :func:`parse_action`, :func:`parse_reason`: what a typed answer means (``k``/``keep``, ... and
  a reason's menu number or free text);
- :func:`read_decisions_csv` / :func:`apply_csv`: a CSV ``key,decision,reason,reviewer`` checked
  line by line (bad lines reported with their line number) and recorded in the journal under the
  same locks as a session: the reviewer lock of every name in the CSV (refused while a session of
  one of them runs) and each image's claim (a row whose image another session holds is left out
  and reported);
- :func:`queue_listing`: the queue as the ``--list --json`` object;
- :func:`reviewer_queue`, :func:`needs_vote`: what still needs a given reviewer's vote when several
  review one store (``--overlap``: a share of the images needs two votes; a tie needs one more);
- :func:`run_review`: one session: each queued image claimed (:mod:`.claims`: nobody else is
  shown it meanwhile; the claim lapses with the process), logged to the viewer, the answer asked
  for through a callback, recorded (fsync'd) at once, the claim given back; ``undo`` takes back
  the reviewer's last decision.

Errors: :class:`ReviewUsageError` for what the user gave wrong (a CSV without its header, bad
thresholds: the CLI's exit 2), :class:`~gkdata.curation.decisions.CurationError` for an input or
output that cannot be used (exit 3). The messages name the file, line and value.
"""

from __future__ import annotations

import csv
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from .claims import claim_holder, in_overlap, try_claim
from .decisions import CurationError, CurationParams, Decision, decide, review_queue
from .journal import (
    MAX_REASON,
    REASONS,
    JournalError,
    JournalState,
    check_reviewer,
    check_text,
    journal_path,
    read_journal,
)
from .ratio import ratios_for_store
from .writer import JournalWriter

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
    "ApplyResult",
    "queue_listing",
    "run_review",
    "reviewer_queue",
    "needs_vote",
    "votes_needed",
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
    store: str | os.PathLike[str],
    order: str,
    keep_above: float,
    drop_below: float,
    *,
    reviewer: str | None = None,
    overlap: float = 0.0,
) -> tuple[list[Decision], list[Decision], JournalState]:
    """(all decisions, review queue, journal state) of ``store`` for the rule band
    ``drop_below .. keep_above``. With ``reviewer``, the queue is that reviewer's
    (:func:`reviewer_queue`: what still needs their vote, ``overlap`` of the images needing two).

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
    if not 0.0 <= overlap <= 1.0:
        raise ReviewUsageError(f"--overlap must be a share within 0..1, got {overlap}")
    decisions = decide(table, params, state.effective)
    if reviewer is None:
        return decisions, review_queue(decisions, order=order), state
    return decisions, reviewer_queue(decisions, state, reviewer, overlap=overlap, order=order), state


def votes_needed(key: str, overlap: float) -> int:
    """Votes (keeps and rejects of distinct reviewers) an image needs: 2 for the share ``overlap``
    of the images (:func:`gkdata.curation.claims.in_overlap`), 1 for the rest."""
    return 2 if in_overlap(key, overlap) else 1


def needs_vote(key: str, state: JournalState, reviewer: str, *, overlap: float) -> bool:
    """Does image ``key`` still need ``reviewer``'s vote? Not when they voted on it; otherwise when
    it has fewer votes than :func:`votes_needed`, or its votes are tied (a conflict: a further
    reviewer settles it)."""
    votes = [e for e in state.votes.get(key, {}).values() if e.decision in ("keep", "reject")]
    if any(e.reviewer == reviewer for e in votes):
        return False
    keeps = sum(e.decision == "keep" for e in votes)
    return len(votes) < votes_needed(key, overlap) or 2 * keeps == len(votes)


def reviewer_queue(
    decisions: Sequence[Decision],
    state: JournalState,
    reviewer: str,
    *,
    overlap: float = 0.0,
    order: str = "ratio",
) -> list[Decision]:
    """The images of the rule band (``rule == "pending"``; conflicts anywhere) that still need
    ``reviewer``'s vote (:func:`needs_vote`), in :func:`~gkdata.curation.decisions.review_queue`'s
    order (never-seen first, skipped after; by ratio or key). With one reviewer and no overlap it
    is that queue."""
    band = [d for d in decisions if d.ratio is not None and (d.rule == "pending" or d.reviewed == "conflict")]
    mine = [d for d in band if needs_vote(d.key, state, reviewer, overlap=overlap)]
    as_pending = [replace(d, decision="pending") for d in mine]
    return review_queue(as_pending, order=order)


def parse_action(text: str) -> str | None:
    """``keep``, ``reject``, ``skip``, ``undo`` or ``quit`` for a typed answer, None if it is none."""
    return ACTIONS.get(text.strip().lower())


def parse_reason(text: str) -> str:
    """A reject's reason: a menu number (1-based into :data:`REASONS`) or the free text, stripped."""
    t = text.strip()
    if t.isdigit() and 1 <= int(t) <= len(REASONS):
        return REASONS[int(t) - 1]
    return t


#: One CSV decision: (key, decision, reason or None, reviewer, line number in the CSV).
CsvDecision = tuple[str, str, "str | None", str, int]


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
    from gkdata.inputs import TEXT_CAPS, InputError, excerpt, read_text

    try:
        text = read_text(path, TEXT_CAPS["csv"], what="CSV file")
    except InputError as exc:  # over the cap, a device or folder, not UTF-8, unreadable
        raise CurationError(str(exc)) from None
    try:
        rows = list(csv.reader(text.splitlines()))
    except csv.Error as exc:  # a NUL byte, a field over csv's limit
        raise ReviewUsageError(f"{path}: not a CSV file ({exc})") from None
    if not rows or [c.strip() for c in rows[0]] != CSV_HEADER:
        got = excerpt(",".join(rows[0])) if rows else "an empty file"
        raise ReviewUsageError(f"{path}:1: expected the header key,decision,reason,reviewer; got {got}")
    good: list[CsvDecision] = []
    bad: list[str] = []
    lines: dict[str, list[int]] = {}
    for n, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        checked = _csv_row(row, f"{path}:{n}", n, reviewer, known, store)
        if isinstance(checked, str):
            bad.append(checked)
            continue
        good.append(checked)
        lines.setdefault(checked[0], []).append(n)
    repeated = {k: ns for k, ns in lines.items() if len(ns) > 1}
    for k, ns in repeated.items():  # which row was meant is not ours to guess: none of them is recorded
        bad.append(
            f"{path}:{ns[0]}: sample {excerpt(k)} has {len(ns)} rows (lines {', '.join(map(str, ns))}); none recorded"
        )
    return [g for g in good if g[0] not in repeated], bad


def _csv_row(
    row: list[str], where: str, line: int, reviewer: str, known: set[str], store: str
) -> CsvDecision | str:
    """One CSV row checked: the decision, or the bad line's message (values as bounded excerpts)."""
    from gkdata.inputs import excerpt

    if len(row) != 4:
        return f"{where}: expected 4 columns key,decision,reason,reviewer; got {len(row)} (value {excerpt(','.join(row))})"
    key, decision, reason, who = (c.strip() for c in row)
    if key not in known:
        return f"{where}: no sample {excerpt(key)} in {store}"
    if decision not in ("keep", "reject"):
        return f"{where}: decision must be keep or reject (value {excerpt(decision)})"
    if decision == "reject" and not reason:
        return f"{where}: a reject needs a reason: {', '.join(REASONS)} or free text"
    try:
        who = check_reviewer(who or reviewer)
        if reason:
            check_text(reason, "reason", MAX_REASON)
    except ValueError as exc:
        return f"{where}: {exc}"
    return key, decision, reason or None, who, line


@dataclass
class ApplyResult:
    """What ``review --apply`` did: decisions recorded, bad lines (``FILE:LINE: why``), and the
    rows left out because another session held their image (``FILE:LINE: ...``, the holder named)."""

    recorded: int
    bad: list[str]
    held: list[str]


def apply_csv(store: str, path: str | os.PathLike[str], reviewer: str, known: set[str]) -> ApplyResult:
    """Record the good decisions of the CSV at ``path`` (:func:`read_decisions_csv`) in the
    journal of ``store`` (each line marked ``"source": "csv"``), under the locks an interactive
    session takes: the reviewer lock of every name the good rows record for (``reviewer`` when
    none), held for the whole apply, so a running session of one of those names refuses it; and,
    row by row, the claim on its image: a row whose image another session holds right now is not
    recorded (:attr:`ApplyResult.held`, the holder named; apply it again later).

    Raises:
        CurationError: the file, or the journal, cannot be used (a full disk: the decisions
            recorded before it stay, fsync'd; the rest are not); a reviewer of the CSV is
            reviewing the store now (kind of :class:`~gkdata.curation.journal.JournalLockedError`,
            the message names its pid and host; nothing recorded).
        ReviewUsageError: the CSV has no header.
    """
    good, bad = read_decisions_csv(path, reviewer, known, store=store)
    names = sorted({g[3] for g in good})
    held: list[str] = []
    recorded = 0
    try:
        with JournalWriter(store, reviewer=names[0] if names else reviewer, also_as=names[1:]) as w:
            for key, decision, reason, who, n in good:
                claim = try_claim(store, key, who)
                if claim is None:
                    holder = claim_holder(store, key) or " (another review session)"
                    held.append(
                        f"{path}:{n}: sample {key!r} is held by{holder} right now; not recorded (apply again later)"
                    )
                    continue
                with claim:
                    w.record(key, decision, reason=reason, reviewer=who, source="csv")
                recorded += 1
    except JournalError as exc:
        raise CurationError(str(exc)) from None
    except OSError as exc:
        raise CurationError(
            f"{store}: could not record the decisions in its journal ({exc.strerror or exc})"
        ) from None
    return ApplyResult(recorded, bad, held)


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
    overlap: float = 0.0,
    poll: float = 0.25,
) -> ReviewSummary:
    """One review session over ``queue`` (:func:`reviewer_queue`), alone or beside other
    reviewers' sessions on the same store.

    Each step claims the next image of the queue that still needs this reviewer's vote and that no
    other session holds (:mod:`gkdata.curation.claims`), checks under the claim (after reading
    what the others recorded) that it still needs the vote, logs it to the viewer, takes the
    answer from ``ask`` and records it through ``writer`` (fsync'd) before giving the claim back.
    When every image left is held by others, it waits (polling every ``poll`` s) until they are
    decided or given back. ``undo`` takes back the reviewer's last decision (of this session: its
    image comes next; of an earlier one: pending again next time). Ends when nothing needs this
    reviewer's vote, on ``quit``, or on Ctrl-C.

    Raises:
        CurationError: the store cannot be opened, or the viewer not started.
    """
    from gkdata.store import StoreError, open_store

    from .viewer import start_review_viewer

    try:
        store = open_store(store_path)
    except StoreError as exc:
        raise CurationError(str(exc)) from None
    if viewer == "save" and rrd is None:
        rrd = f"{store_path}.review.rrd"
    # the recording is written as it goes (rerun writes the path itself): never through a link
    if (
        viewer == "save"
        and rrd is not None
        and (os.path.islink(rrd) or (os.path.lexists(rrd) and not os.path.isfile(rrd)))
    ):
        store.close()
        raise CurationError(
            f"{rrd}: is a symbolic link or not a regular file; the review's recording is never written "
            "through a link (remove it, or give another --rrd)"
        )
    v = start_review_viewer(
        store,
        viewer,
        path=rrd,
        web_port=web_port,
        grpc_port=grpc_port,
        recording_id=f"review/{Path(store_path).name}",
        say=say,
    )
    try:
        session = _Session(store_path, store, writer, queue, v, ask=ask, say=say, overlap=overlap, poll=poll)
        summary = session.run()
    finally:
        v.close()
        store.close()
        if v.path is not None:
            say(f"wrote {v.path} (open it with: rerun {v.path})", True)
    summary.rrd = v.path
    return summary


class _Session:
    """The state of one review session: the queue in order, the position shown, what this session
    decided and passed (skipped), the image an undo brought back."""

    def __init__(
        self,
        store_path: str,
        store: Any,
        writer: JournalWriter,
        queue: Sequence[Decision],
        v: Any,
        *,
        ask: Ask,
        say: Say,
        overlap: float,
        poll: float,
    ):
        self.store_path, self.store, self.writer, self.v = store_path, store, writer, v
        self.ask, self.say, self.overlap, self.poll = ask, say, overlap, poll
        self.by_key = {d.key: d for d in queue}
        self.order = [d.key for d in queue]
        self.total = len(queue)
        self.pos = 0  # decisions of this session, less the ones undone
        self.decided = self.undone = 0
        self.passed: set[str] = set()  # skipped in this session: not shown again in it
        self.mine: set[str] = set()  # decided (or skipped) in this session and not undone
        self.again: str | None = None  # the image an undo brought back: shown next

    def _open(self, key: str) -> bool:
        return key not in self.passed and needs_vote(
            key, self.writer.state, self.writer.reviewer, overlap=self.overlap
        )

    def _claim_next(self) -> tuple[Any, bool]:
        """(a claim on the next image to show, or None; whether any image still needs this vote)."""
        wanted = [k for k in self.order if self._open(k)]
        if self.again is not None and self.again in wanted:
            wanted.remove(self.again)
            wanted.insert(0, self.again)
        self.again = None
        for key in wanted:
            claim = try_claim(self.store_path, key, self.writer.reviewer)
            if claim is None:
                continue
            self.writer.refresh()  # under the claim: what the others recorded until now
            if self._open(key):
                return claim, True
            claim.release()
        return None, bool(wanted)

    def run(self) -> ReviewSummary:
        waiting = False
        try:
            while True:
                self.writer.refresh()
                claim, more = self._claim_next()
                if claim is None:
                    if not more:
                        break
                    if not waiting:
                        self.say(
                            "  the images left are held by other reviewers: waiting (Ctrl-C stops)", False
                        )
                        waiting = True
                    time.sleep(self.poll)
                    continue
                waiting = False
                try:
                    if not self._step(claim.key):
                        break
                finally:
                    claim.release()
        except KeyboardInterrupt:
            self.say("", False)
        left = sum(1 for k in self.order if self._open(k))
        self.say(
            _count(self.decided, "decision")
            + (f" and {_count(self.undone, 'undo')}" if self.undone else "")
            + f" recorded in {self.writer.path}; "
            f"{left} of {self.total} left" + ("; run review again to continue" if left else ""),
            False,
        )
        return ReviewSummary(self.decided, self.undone, left, self.total, self.writer.path)

    def _step(self, key: str) -> bool:
        """Show the claimed image ``key`` and record the answer; False on quit."""
        from .viewer import log_review_item

        d = self.by_key[key]
        log_review_item(self.v.rec, self.store[key], d, position=self.pos + 1, total=self.total)
        self.v.rec.flush()
        ratio = "none" if d.ratio is None else f"{d.ratio:.3f}"
        self.say(f"[{self.pos + 1} of {self.total}] {key}  ratio {ratio}  {d.grasps} grasps", False)
        action, reason = self.ask(d, self.pos + 1, self.total)
        if action == "quit":
            return False
        if action == "undo":
            last = _undo(self.writer, self.by_key, self.say)
            if last is not None:
                self.undone += 1
                if last in self.mine:
                    self.mine.discard(last)
                    self.pos -= 1
                if last in self.by_key:
                    self.passed.discard(last)
                    self.again = last
            return True
        self.writer.record(key, action, reason=reason)
        self.decided += 1
        self.pos += 1
        self.mine.add(key)
        if action == "skip":
            self.passed.add(key)
        return True


def _count(n: int, noun: str) -> str:
    """``1 decision``, ``2 decisions``."""
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _undo(writer: JournalWriter, by_key: dict[str, Decision], say: Say) -> str | None:
    """Take back the reviewer's last decision; returns its key, None when there is nothing to undo."""
    history = writer.state.history.get(writer.reviewer, [])
    if not history:
        say("  nothing to undo", False)
        return None
    last = history[-1]
    writer.record(last, "undo")
    if last not in by_key:
        say(f"  {last} was decided in an earlier session; it is pending again for the next review", False)
    say(f"  undone: {last}", False)
    return last
