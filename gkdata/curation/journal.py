"""The review journal: reviewers' decisions on Jacquard images, one JSON line per decision.

Where it lives: next to the store it reviews, ``<store>.review.jsonl`` (``jacquard.h5`` ->
``jacquard.h5.review.jsonl``), with its lock file ``<store>.review.lock`` beside it
(:func:`journal_path`, :func:`lock_path`). The journal is a file of its own, never part of the
HDF5 store, so rewriting the store (``write_derived``) cannot lose a decision and the store can be
read while somebody reviews it.

Format (``schemas/review-journal.schema.json``): JSON lines, UTF-8, ``\\n``-terminated. The first
line is a header ``{"format": "gkdata-review-journal", "format_version": "1.0", "store": NAME,
"created": TIME}``; every other line is one decision::

    {"key": "0_1a9f...", "decision": "reject", "reason": "one_sided", "reviewer": "ana",
     "time": "2025-01-31T12:00:00Z"}

``decision`` is ``keep``, ``reject``, ``skip`` or ``undo``. ``reason`` is one of the paper's four
failure kinds (:data:`REASONS`: ``one_sided``, ``implausible``, ``sparse``,
``orientation_dependent``) or free text; it is required for ``reject`` and ``null`` otherwise
allowed. ``time`` is UTC, ISO 8601 with a ``Z``.

Append-only and crash-safe: each decision is written with one ``write`` on an ``O_APPEND`` file
descriptor and ``fsync``'d before :meth:`JournalWriter.record` returns, so a kill at any moment
loses at most the decision being typed. A truncated last line (a kill in the middle of a write)
is ignored on reading and reported in :attr:`JournalState.truncated`; the next writer cuts it off
before appending. A malformed line anywhere else is an error naming the file and line.

One writer at a time: :class:`JournalWriter` takes an exclusive ``flock`` on the lock file and
refuses, naming the reviewer and process that hold it, when somebody else is reviewing the store.

Effective decisions (:func:`replay`): per key, the last decision wins, whoever made it; an
``undo`` by reviewer R removes R's most recent not yet undone decision on that key (so the
decision before it, possibly another reviewer's, is in force again).
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import os
import re
from collections.abc import Iterable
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
        effective: ``key -> entry`` in force (keep, reject or skip) after replaying undos.
        history: ``reviewer -> keys`` of that reviewer's decisions still in force-able order
            (most recent last): what the reviewer's next ``undo`` takes back, from the end.
        truncated: a description of an ignored truncated last line, or None.
    """

    path: Path
    header: dict[str, Any] | None = None
    entries: list[JournalEntry] = field(default_factory=list)
    effective: dict[str, JournalEntry] = field(default_factory=dict)
    history: dict[str, list[str]] = field(default_factory=dict)
    truncated: str | None = None
    valid_bytes: int = 0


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


def replay(entries: Iterable[JournalEntry]) -> tuple[dict[str, JournalEntry], dict[str, list[str]]]:
    """Effective decision per key and per-reviewer undo history from decision lines in order.

    Per key a stack of decisions; keep/reject/skip push, ``undo`` by reviewer R removes R's most
    recent decision on that key from the stack (an undo with nothing to take back is ignored).
    The effective decision is the top of the stack.

    Returns:
        ``(effective, history)``: ``key -> JournalEntry`` and ``reviewer -> [key, ...]`` (keys of
        that reviewer's decisions still on a stack, oldest first).
    """
    stacks: dict[str, list[JournalEntry]] = {}
    history: dict[str, list[str]] = {}
    for e in entries:
        stack = stacks.setdefault(e.key, [])
        if e.decision == "undo":
            for i in range(len(stack) - 1, -1, -1):
                if stack[i].reviewer == e.reviewer:
                    del stack[i]
                    keys = history.get(e.reviewer, [])
                    for j in range(len(keys) - 1, -1, -1):
                        if keys[j] == e.key:
                            del keys[j]
                            break
                    break
        else:
            stack.append(e)
            history.setdefault(e.reviewer, []).append(e.key)
    effective = {k: s[-1] for k, s in stacks.items() if s}
    return effective, history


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
    pos = 0
    lineno = 0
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
            state.entries.append(_parse_entry(obj, where, lineno))
        pos = end + 1
        state.valid_bytes = pos
    if state.header is None and state.entries:
        raise JournalError(f"{path}: no header line")
    state.effective, state.history = replay(state.entries)
    return state


class JournalWriter:
    """Exclusive, append-only writer of a store's journal (a context manager).

    Opening takes an exclusive non-blocking ``flock`` on ``<store>.review.lock`` (raising
    :class:`JournalLockedError`, with who holds it, when taken), cuts a truncated last line off,
    and writes the header when the journal is new. :meth:`record` appends one decision, fsync'd.

    Args:
        store_path: the store being reviewed; the journal is :func:`journal_path` of it.
        reviewer: who holds the lock (shown to a second reviewer who is refused).
    """

    def __init__(self, store_path: str | os.PathLike[str], *, reviewer: str):
        self.store_path = Path(store_path)
        self.path = journal_path(store_path)
        self.reviewer = check_reviewer(reviewer)
        self._fd: int | None = None
        self._lock_fd: int | None = self._acquire_lock(lock_path(store_path), self.store_path)
        try:
            self._write_lock_info()
            self.state = read_journal(self.path)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            if self.state.truncated is not None:
                os.ftruncate(self._fd, self.state.valid_bytes)
                os.fsync(self._fd)
            if self.state.header is None:
                if self.state.valid_bytes == 0:
                    os.ftruncate(self._fd, 0)
                header = {
                    "format": JOURNAL_FORMAT,
                    "format_version": JOURNAL_VERSION,
                    "store": self.store_path.name,
                    "created": utc_now(),
                }
                self._append(header)
                self.state.header = header
            self._lines = self._count_lines()
        except BaseException:
            self._release()
            raise

    @staticmethod
    def _acquire_lock(path: Path, store: Path) -> int:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise JournalError(f"{path}: cannot open the review lock file ({exc.strerror or exc})") from None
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
                who = f" by {info.get('reviewer')!r} (pid {info.get('pid')}, since {info.get('since')})"
            except ValueError:
                pass
            raise JournalLockedError(
                f"{store}: the store is being reviewed{who}; one reviewer at a time (lock {path})"
            ) from None
        return fd

    def _write_lock_info(self) -> None:
        assert self._lock_fd is not None
        info = json.dumps({"reviewer": self.reviewer, "pid": os.getpid(), "since": utc_now()}).encode()
        os.ftruncate(self._lock_fd, 0)
        os.pwrite(self._lock_fd, info, 0)

    def _count_lines(self) -> int:
        return 1 + len(self.state.entries)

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
        self._lines += 1
        entry = JournalEntry(key, decision, reviewer, utc_now(), reason, self._lines)
        self._append(entry.to_json())
        self.state.entries.append(entry)
        self.state.effective, self.state.history = replay(self.state.entries)
        return entry

    def _release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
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
