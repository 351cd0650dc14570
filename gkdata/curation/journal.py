"""The review journal: reviewers' decisions on Jacquard images, one JSON line per decision.

Where it lives: next to the store it reviews, ``<store>.review.jsonl`` (``jacquard.h5`` ->
``jacquard.h5.review.jsonl``), with its append lock ``<store>.review.lock`` and the folder
``<store>.review.claims/`` (the reviewers' name locks and the claims on images) beside it
(:func:`journal_path`, :func:`lock_path`, :func:`reviewer_lock_path`). The journal is a file of
its own, never part of the HDF5 store, so rewriting the store (``write_derived``) cannot lose a
decision and the store can be read while somebody reviews it.

Format (``schemas/review-journal.schema.json``): JSON lines, UTF-8, ``\\n``-terminated. The first
line is a header ``{"format": "gkdata-review-journal", "format_version": "1.0", "store": NAME,
"created": TIME}``; every other line is one decision::

    {"key": "0_1a9f...", "decision": "reject", "reason": "one_sided", "reviewer": "ana",
     "time": "2025-01-31T12:00:00Z"}

``decision`` is ``keep``, ``reject``, ``skip`` or ``undo``. ``reason`` is one of the paper's four
failure kinds (:data:`REASONS`: ``one_sided``, ``implausible``, ``sparse``,
``orientation_dependent``) or free text; it is required for ``reject`` and ``null`` otherwise
allowed. ``time`` is UTC, ISO 8601 with a ``Z``.

Append-only and crash-safe, with several writers at once: each decision is written with one
``write`` on an ``O_APPEND`` file descriptor and ``fsync``'d before :meth:`JournalWriter.record`
returns, under an exclusive ``flock`` on ``<store>.review.lock`` held only for that append (so
several reviewers' processes append whole lines, one at a time). A kill at any moment loses at
most the decision being typed. A truncated last line (a kill in the middle of a write) is ignored
on reading and reported in :attr:`JournalState.truncated`; the next writer cuts it off, under the
same lock, before appending. A malformed line anywhere else is an error naming the file and line.

One process per reviewer name: :class:`JournalWriter` takes an exclusive ``flock`` on
``<store>.review.claims/reviewer-<name>.lock`` and refuses, naming the process and host that hold
it, a second process with the same name; different names review at the same time (each image is
claimed by one of them at a time: :mod:`gkdata.curation.claims`).

Decision in force per key (:func:`replay`, :func:`settle`): per reviewer, that reviewer's last
decision on the key (an ``undo`` by reviewer R removes R's most recent not yet undone decision on
that key). The reviewers' keeps and rejects are votes; the majority settles the key, and the
settled entry names the reviewers who voted for it (``"ana,cy"``). A tie (one keep, one reject)
is a *conflict*: it settles nothing (the key stays pending, held out of the AJD by default) until
a further reviewer's vote breaks it. A skip is no vote: it is in force only while nobody voted.
With one reviewer this is that reviewer's last decision, as before.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "JOURNAL_FORMAT",
    "JOURNAL_VERSION",
    "REASONS",
    "DECISIONS",
    "JournalError",
    "JournalLockedError",
    "JournalEntry",
    "JournalState",
    "JournalWriter",
    "journal_path",
    "lock_path",
    "reviewer_lock_path",
    "host_name",
    "settle",
    "read_journal",
    "replay",
    "check_reviewer",
    "utc_now",
]

JOURNAL_FORMAT = "gkdata-review-journal"
JOURNAL_VERSION = "1.0"

#: The paper's four failure kinds of Jacquard annotations (section "Jacquard Dataset").
REASONS = ("one_sided", "implausible", "sparse", "orientation_dependent")

#: What a journal line can record.
DECISIONS = ("keep", "reject", "skip", "undo")

_REVIEWER_RE = re.compile(r"^[A-Za-z0-9_.@+-]{1,64}$")


class JournalError(Exception):
    """A journal that cannot be used: malformed line, newer format, unwritable file."""


class JournalLockedError(JournalError):
    """Somebody else is reviewing the store (the lock file is held)."""


def journal_path(store_path: str | os.PathLike[str]) -> Path:
    """``<store>.review.jsonl``: the journal of the store at ``store_path``."""
    p = Path(store_path)
    return p.with_name(p.name + ".review.jsonl")


def lock_path(store_path: str | os.PathLike[str]) -> Path:
    """``<store>.review.lock``: the lock file a journal writer holds."""
    p = Path(store_path)
    return p.with_name(p.name + ".review.lock")


def utc_now() -> str:
    """The current time, UTC, ``YYYY-MM-DDTHH:MM:SS.ffffffZ``."""
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def check_reviewer(name: str) -> str:
    """``name`` if it is a usable reviewer name: 1-64 of ``A-Z a-z 0-9 _ . @ + -`` and not
    ``rule`` (reserved for the ratio rules in reports); ValueError otherwise."""
    if not isinstance(name, str) or not _REVIEWER_RE.match(name):
        raise ValueError(f"reviewer name {name!r} is not usable: use 1-64 letters, digits or _ . @ + -")
    if name == "rule":
        raise ValueError("reviewer name 'rule' is reserved (it marks decisions made by the ratio rules)")
    return name


@dataclass(frozen=True)
class JournalEntry:
    """One decision line. ``line`` is its 1-based line number in the file (0 before writing)."""

    key: str
    decision: str
    reviewer: str
    time: str
    reason: str | None = None
    line: int = 0

    def to_json(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "decision": self.decision,
            "reason": self.reason,
            "reviewer": self.reviewer,
            "time": self.time,
        }


@dataclass
class JournalState:
    """What a journal holds, replayed.

    Attributes:
        path: the journal file.
        header: the header object (None for a missing or empty file).
        entries: every decision line in file order (undo lines included).
        effective: ``key -> entry`` in force after replaying undos (:func:`settle`: keep,
            reject, skip, or a synthetic ``conflict`` entry naming the tied reviewers).
        history: ``reviewer -> keys`` of that reviewer's decisions still in force-able order
            (most recent last): what the reviewer's next ``undo`` takes back, from the end.
        truncated: a description of an ignored truncated last line, or None.
        votes: ``key -> reviewer -> entry``: each reviewer's decision in force on the key.
    """

    path: Path
    header: dict[str, Any] | None = None
    entries: list[JournalEntry] = field(default_factory=list)
    effective: dict[str, JournalEntry] = field(default_factory=dict)
    history: dict[str, list[str]] = field(default_factory=dict)
    truncated: str | None = None
    valid_bytes: int = 0
    votes: dict[str, dict[str, JournalEntry]] = field(default_factory=dict)
    _stacks: dict[str, dict[str, list[JournalEntry]]] = field(default_factory=dict, repr=False)

    def replay(self) -> None:
        """Recompute :attr:`effective`, :attr:`history` and :attr:`votes` from :attr:`entries`."""
        self.effective, self.history, self.votes, self._stacks = {}, {}, {}, {}
        for e in self.entries:
            self.apply(e)

    def apply(self, e: JournalEntry) -> None:
        """Bring :attr:`effective`, :attr:`history` and :attr:`votes` up to date with one more
        entry (already in :attr:`entries`); the same result as :meth:`replay`, in O(1) for the
        usual entry (a writer applies each line it reads or writes, not the whole journal again)."""
        stack = self._stacks.setdefault(e.key, {}).setdefault(e.reviewer, [])
        if e.decision == "undo":
            if stack:
                stack.pop()
                keys = self.history.get(e.reviewer, [])
                for j in range(len(keys) - 1, -1, -1):
                    if keys[j] == e.key:
                        del keys[j]
                        break
        else:
            stack.append(e)
            self.history.setdefault(e.reviewer, []).append(e.key)
        v = {r: s[-1] for r, s in self._stacks[e.key].items() if s}
        settled = settle(v) if v else None
        if v:
            self.votes[e.key] = v
        else:
            self.votes.pop(e.key, None)
        if settled is None:
            self.effective.pop(e.key, None)
        else:
            self.effective[e.key] = settled


def _check_store_name(header: dict[str, Any], path: Path, where: str) -> None:
    """A journal ``<store>.review.jsonl`` must name ``<store>`` in its header: one copied from beside
    another store would apply that store's decisions here."""
    suffix = ".review.jsonl"
    if not path.name.endswith(suffix) or "store" not in header:
        return
    expected = path.name[: -len(suffix)]
    if header["store"] != expected:
        raise JournalError(
            f"{where}: the journal's header names the store {header['store']!r}, not {expected!r}: it was "
            f"written for another store. Move it away; or, if you renamed the store, set the header's "
            f'"store" to {expected!r}'
        )


def _check_header(obj: Any, where: str) -> dict[str, Any]:
    if not isinstance(obj, dict) or obj.get("format") != JOURNAL_FORMAT:
        raise JournalError(
            f"{where}: not a gkdata review journal (first line has no format {JOURNAL_FORMAT!r})"
        )
    version = str(obj.get("format_version", ""))
    if not re.match(r"^\d+\.\d+$", version):
        raise JournalError(f"{where}: bad format_version {version!r}")
    if int(version.split(".")[0]) > int(JOURNAL_VERSION.split(".")[0]):
        raise JournalError(
            f"{where}: journal format {version} is newer than this gkdata reads ({JOURNAL_VERSION}); upgrade gkdata"
        )
    return obj


def _parse_entry(obj: Any, where: str, line: int) -> JournalEntry:
    if not isinstance(obj, dict):
        raise JournalError(f"{where}: expected a JSON object, got {str(obj)[:60]!r}")
    for name in ("key", "decision", "reviewer", "time"):
        if not isinstance(obj.get(name), str) or not obj[name]:
            raise JournalError(f"{where}: missing or empty {name!r} (value {obj.get(name)!r})")
    if obj["decision"] not in DECISIONS:
        raise JournalError(
            f"{where}: unknown decision {obj['decision']!r}; expected one of {', '.join(DECISIONS)}"
        )
    reason = obj.get("reason")
    if reason is not None and not isinstance(reason, str):
        raise JournalError(f"{where}: reason must be a string or null (value {reason!r})")
    return JournalEntry(obj["key"], obj["decision"], obj["reviewer"], obj["time"], reason, line)


def settle(decisions: dict[str, JournalEntry]) -> JournalEntry | None:
    """The entry in force for one key from each reviewer's decision on it (``reviewer -> entry``).

    The keeps and rejects are votes: the majority wins, and the entry returned carries the winning
    decision, the winning voters' names sorted and joined by ``,`` (one origin per team of voters,
    whatever order they voted in), and the last winning vote's time, reason and line. A tie is a ``conflict`` entry (decision ``conflict``,
    every voter named, no reason). Without votes: the latest skip, or None.
    """
    ordered = sorted(decisions.values(), key=lambda e: e.line)
    votes = [e for e in ordered if e.decision in ("keep", "reject")]
    if not votes:
        skips = [e for e in ordered if e.decision == "skip"]
        return skips[-1] if skips else None
    keeps = sum(e.decision == "keep" for e in votes)
    rejects = len(votes) - keeps
    if keeps == rejects:
        last = votes[-1]
        return JournalEntry(
            last.key, "conflict", ",".join(sorted(e.reviewer for e in votes)), last.time, None, last.line
        )
    won = [e for e in votes if e.decision == ("keep" if keeps > rejects else "reject")]
    last = won[-1]
    return JournalEntry(
        last.key, last.decision, ",".join(sorted(e.reviewer for e in won)), last.time, last.reason, last.line
    )


def replay(entries: Iterable[JournalEntry]) -> tuple[dict[str, JournalEntry], dict[str, list[str]]]:
    """Entry in force per key (:func:`settle` over each reviewer's last decision) and
    per-reviewer undo history from decision lines in order.

    Returns:
        ``(effective, history)``: ``key -> JournalEntry`` and ``reviewer -> [key, ...]`` (keys of
        that reviewer's decisions still in force, oldest first).
    """
    state = JournalState(Path())
    state.entries = list(entries)
    state.replay()
    return state.effective, state.history


def read_journal(path: str | os.PathLike[str]) -> JournalState:
    """Read and replay the journal at ``path`` (a missing file is an empty journal).

    A last line without its ``\\n`` (or that does not parse and is the last line) is ignored and
    described in ``truncated``. Raises JournalError for a malformed line elsewhere, a file that
    is not a journal, or a newer major format version.
    """
    path = Path(path)
    state = JournalState(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return state
    except OSError as exc:
        raise JournalError(f"{path}: cannot read the review journal ({exc.strerror or exc})") from None
    _parse_into(state, data, 0)
    return state


def _parse_into(state: JournalState, data: bytes, offset: int) -> int:
    """Parse the complete lines of ``data`` (the journal's bytes from ``offset`` on, which is
    ``state.valid_bytes``) into ``state`` and replay it; returns the number of new entries. A last
    line without its newline, or that does not parse, is left (``state.truncated``)."""
    path = state.path
    pos = 0
    lineno = (0 if state.header is None else 1) + len(state.entries)
    new = 0
    state.truncated = None
    while pos < len(data):
        end = data.find(b"\n", pos)
        lineno += 1
        last = end < 0 or end == len(data) - 1
        raw = data[pos:] if end < 0 else data[pos:end]
        where = f"{path}:{lineno}"
        try:
            obj = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            if last:
                state.truncated = f"{where}: truncated last line ignored ({len(raw)} bytes: {raw[:60]!r})"
                break
            raise JournalError(f"{where}: not a JSON line ({exc})") from None
        if end < 0:  # parses, but the newline never made it: the write was cut, treat as truncated
            state.truncated = f"{where}: last line has no newline, ignored ({len(raw)} bytes)"
            break
        if lineno == 1:
            state.header = _check_header(obj, where)
            _check_store_name(state.header, path, where)
        else:
            entry = _parse_entry(obj, where, lineno)
            state.entries.append(entry)
            state.apply(entry)
            new += 1
        pos = end + 1
        state.valid_bytes = offset + pos
    if state.header is None and state.entries:
        raise JournalError(f"{path}: no header line")
    return new


def reviewer_lock_path(store_path: str | os.PathLike[str], reviewer: str) -> Path:
    """``<store>.review.claims/reviewer-<name>.lock``: held by the one process reviewing as ``name``."""
    p = Path(store_path)
    return p.with_name(p.name + ".review.claims") / f"reviewer-{reviewer}.lock"


def host_name() -> str:
    """This machine's name (in lock files, so a refusal says where the holder runs)."""
    import socket

    return socket.gethostname()


class JournalWriter:
    """Append-only writer of a store's journal for one reviewer (a context manager); several
    writers with different reviewer names may append to one journal at once.

    Opening takes an exclusive non-blocking ``flock`` on :func:`reviewer_lock_path` (raising
    :class:`JournalLockedError`, with the process and host that hold it, when another process
    reviews under the same name); then, under the journal's append lock, cuts a truncated last
    line off and writes the header when the journal is new. :meth:`record` appends one decision
    under the append lock, fsync'd, after reading what other writers appended (:meth:`refresh`).

    Args:
        store_path: the store being reviewed; the journal is :func:`journal_path` of it.
        reviewer: the name this process reviews as (shown to a second process with that name).
    """

    def __init__(self, store_path: str | os.PathLike[str], *, reviewer: str):
        self.store_path = Path(store_path)
        self.path = journal_path(store_path)
        self.reviewer = check_reviewer(reviewer)
        self._fd: int | None = None
        self._append_fd: int | None = None
        self._lock_fd: int | None = self._acquire_reviewer_lock()
        try:
            self._write_lock_info()
            self._append_fd = self._open_lock_file(lock_path(store_path))
            self._fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
            self.state = JournalState(self.path)
            with self._appending():
                if self.state.header is None:
                    header = {
                        "format": JOURNAL_FORMAT,
                        "format_version": JOURNAL_VERSION,
                        "store": self.store_path.name,
                        "created": utc_now(),
                    }
                    self._append(header)
                    self.state.header = header
                    self.state.valid_bytes = os.fstat(self._fd).st_size
        except BaseException:
            self._release()
            raise

    @staticmethod
    def _open_lock_file(path: Path) -> int:
        try:
            path.parent.mkdir(exist_ok=True)
            return os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise JournalError(f"{path}: cannot open the review lock file ({exc.strerror or exc})") from None

    def _acquire_reviewer_lock(self) -> int:
        path = reviewer_lock_path(self.store_path, self.reviewer)
        fd = self._open_lock_file(path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
            finally:
                os.close(fd)
            who = ""
            try:
                info = json.loads(holder)
                who = f" (pid {info.get('pid')} on {info.get('host')}, since {info.get('since')})"
            except ValueError:
                pass
            raise JournalLockedError(
                f"{self.store_path}: the store is being reviewed by {self.reviewer!r} already{who}; "
                f"one process per reviewer name: give another --reviewer (lock {path})"
            ) from None
        return fd

    def _write_lock_info(self) -> None:
        assert self._lock_fd is not None
        info = {"reviewer": self.reviewer, "pid": os.getpid(), "host": host_name(), "since": utc_now()}
        os.ftruncate(self._lock_fd, 0)
        os.pwrite(self._lock_fd, json.dumps(info).encode(), 0)

    def refresh(self) -> int:
        """Read what other writers appended since the last look; returns how many new entries."""
        if self._fd is None:
            raise JournalError(f"{self.path}: the journal writer is closed")
        size = os.fstat(self._fd).st_size
        if size < self.state.valid_bytes:  # cut below what was read: only a foreign rewrite does that
            raise JournalError(f"{self.path}: the journal shrank while being reviewed; it was rewritten")
        data = os.pread(self._fd, size - self.state.valid_bytes, self.state.valid_bytes)
        return _parse_into(self.state, data, self.state.valid_bytes)

    @contextlib.contextmanager
    def _appending(self) -> Iterator[None]:
        """The journal's append lock held: caught up with the other writers, a torn last line cut."""
        assert self._append_fd is not None and self._fd is not None
        fcntl.flock(self._append_fd, fcntl.LOCK_EX)
        try:
            self.refresh()
            if self.state.truncated is not None:
                os.ftruncate(self._fd, self.state.valid_bytes)
                os.fsync(self._fd)
                self.state.truncated = None
            yield
        finally:
            fcntl.flock(self._append_fd, fcntl.LOCK_UN)

    def _append(self, obj: dict[str, Any]) -> None:
        data = (json.dumps(obj, ensure_ascii=False, separators=(", ", ": ")) + "\n").encode("utf-8")
        if self._fd is None:
            raise JournalError(f"{self.path}: the journal writer is closed")
        n = os.write(self._fd, data)
        if n != len(data):
            raise JournalError(f"{self.path}: short write ({n} of {len(data)} bytes)")
        os.fsync(self._fd)

    def record(
        self, key: str, decision: str, *, reason: str | None = None, reviewer: str | None = None
    ) -> JournalEntry:
        """Append one decision (fsync'd before returning) and update :attr:`state`.

        Args:
            key: the sample key.
            decision: ``keep``, ``reject``, ``skip`` or ``undo``.
            reason: required (non-empty) for ``reject``; one of :data:`REASONS` or free text.
            reviewer: who decided (default: the writer's reviewer).

        Raises:
            ValueError: unknown decision, reject without a reason, bad reviewer name.
        """
        if decision not in DECISIONS:
            raise ValueError(f"unknown decision {decision!r}; expected one of {', '.join(DECISIONS)}")
        if decision == "reject" and not (reason and reason.strip()):
            raise ValueError("a reject needs a reason: " + ", ".join(REASONS) + " or free text")
        reviewer = check_reviewer(reviewer if reviewer is not None else self.reviewer)
        reason = reason.strip() if reason else None
        if reason is not None and ("\n" in reason or "\r" in reason):
            raise ValueError("a reason is one line of text")
        with self._appending():
            entry = JournalEntry(key, decision, reviewer, utc_now(), reason, 2 + len(self.state.entries))
            self._append(entry.to_json())
            self.state.entries.append(entry)
            self.state.apply(entry)
            self.state.valid_bytes = os.fstat(self._fd).st_size if self._fd is not None else 0
        return entry

    def _release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self._append_fd is not None:
            os.close(self._append_fd)
            self._append_fd = None
        if self._lock_fd is not None:
            try:
                os.ftruncate(self._lock_fd, 0)
            except OSError:
                pass
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None

    def close(self) -> None:
        """Release the lock and close the journal."""
        self._release()

    def __enter__(self) -> JournalWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
