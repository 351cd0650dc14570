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
allowed. ``time`` is UTC, ISO 8601 with a ``Z``. Since format 1.1 a line may carry ``"source":
"csv"``: the decision was applied from a CSV (``review --apply``), not typed, so its time is no
reviewer's pace (``--stats`` counts such lines apart). 1.0 readers never see the field on a 1.0
journal; a 1.1 reader reads 1.0 journals unchanged.

Since format 1.2 a line may decide on one grasp of the image (the per-grasp review)::

    {"key": "0_1a9f...", "decision": "grasp_drop", "grasp": "3f2a9c01b7e4", "reason": "off_object",
     "reviewer": "ana", "time": "..."}

``grasp`` is the grasp's content id (:mod:`gkdata.grasp_ids`: it survives re-ingest and
reordering); ``decision`` is one of :data:`GRASP_DECISIONS`: ``grasp_keep``, ``grasp_drop`` (a
reason required: a rule's name or free text), ``grasp_add`` (a model's suggestion accepted as a
new annotation: the line carries ``"suggestion": {"values": [cx, cy, w, h, theta], "score": S,
"checkpoint": {"sha256": ..., "name": ...}}`` and ``grasp`` is the content id of those values),
``grasp_skip`` or ``grasp_undo`` (takes back the reviewer's most recent decision on that grasp).
Their words differ from the image's on purpose: a 1.1 reader refuses such a line (unknown
decision, naming the line) instead of reading a grasp's keep as the image's. A 1.2 reader reads
1.0 and 1.1 journals unchanged; a writer appending to an older journal keeps its header (the
journal is append-only), so the header names the version a journal was created with.

Votes per grasp, as per image: each reviewer's last decision on ``(key, grasp)``; ``grasp_keep``
and ``grasp_add`` vote for the grasp, ``grasp_drop`` against it (for a suggestion: it is not
added); the majority settles it, a tie is a conflict (pending), a skip is no vote
(:func:`settle_grasp`).

Every companion file (the journal, ``<store>.review.lock``, the claims folder and the files in it)
is opened with :func:`gkdata.inputs.open_companion`: never through a symbolic link, regular files
only (a planted link is refused, naming it, and its target is left untouched), and the journal is
read under the ``journal`` cap of :data:`gkdata.inputs.TEXT_CAPS` (256 MB).

Append-only and crash-safe, with several writers at once: each decision is written with one
``write`` on an ``O_APPEND`` file descriptor and ``fsync``'d before :meth:`JournalWriter.record`
returns, under an exclusive ``flock`` on ``<store>.review.lock`` held only for that append (so
several reviewers' processes append whole lines, one at a time). A kill at any moment loses at
most the decision being typed. A truncated last line (a kill in the middle of a write) is ignored
on reading and reported in :attr:`JournalState.truncated`; the next writer cuts it off, under the
same lock, before appending. A malformed line anywhere else is an error naming the file and line.

One process per reviewer name: :class:`gkdata.curation.writer.JournalWriter` (the writer, in a
module of its own) takes an exclusive ``flock`` on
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

import datetime as _dt
import json
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gkdata.inputs import TEXT_CAPS, InputError, excerpt, open_companion, read_capped

from .grasp_votes import GRASP_DECISIONS, GraspTarget, check_grasp_id, check_suggestion, settle_grasp

__all__ = [
    "JOURNAL_FORMAT",
    "JOURNAL_VERSION",
    "REASONS",
    "DECISIONS",
    "JournalError",
    "JournalLockedError",
    "JournalEntry",
    "JournalState",
    "journal_path",
    "lock_path",
    "reviewer_lock_path",
    "SOURCES",
    "companion_dir",
    "open_companion_file",
    "read_holder",
    "host_name",
    "settle",
    "read_journal",
    "parse_lines",
    "replay",
    "check_reviewer",
    "check_text",
    "MAX_KEY",
    "MAX_REASON",
    "utc_now",
]

JOURNAL_FORMAT = "gkdata-review-journal"
JOURNAL_VERSION = "1.2"

#: The paper's four failure kinds of Jacquard annotations (section "Jacquard Dataset").
REASONS = ("one_sided", "implausible", "sparse", "orientation_dependent")

#: What a journal line can record about an image.
DECISIONS = ("keep", "reject", "skip", "undo")

#: Where a decision line came from, when not typed at the prompt (the line's ``source``).
SOURCES = ("csv",)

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
        raise ValueError(
            f"reviewer name {excerpt(name)} is not usable: use 1-64 letters, digits or _ . @ + -"
        )
    if name == "rule":
        raise ValueError("reviewer name 'rule' is reserved (it marks decisions made by the ratio rules)")
    return name


#: The longest sample key and reason text a journal line holds (characters).
MAX_KEY, MAX_REASON = 512, 1000


def check_text(value: str, what: str, limit: int) -> str:
    """``value`` if it is one line of printable text of at most ``limit`` characters (no control
    characters: a terminal escape in a journal would reach the screen of whoever runs --stats);
    ValueError naming ``what`` otherwise."""
    if not value.isprintable():
        raise ValueError(f"{what} {excerpt(value)} holds control characters; use printable text on one line")
    if len(value) > limit:
        raise ValueError(f"{what} of {len(value)} characters is over the {limit}-character limit")
    return value


@dataclass(frozen=True)
class JournalEntry:
    """One decision line. ``line`` is its 1-based line number in the file (0 before writing)."""

    key: str
    decision: str
    reviewer: str
    time: str
    reason: str | None = None
    line: int = 0
    source: str | None = None
    #: the grasp's content id (a per-grasp line, format 1.2), None for an image's line
    grasp: str | None = None
    #: a ``grasp_add``'s suggestion: ``{"values": [5 floats], "score": float, "checkpoint": {...}}``
    suggestion: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        obj: dict[str, Any] = {"key": self.key, "decision": self.decision}
        if self.grasp is not None:
            obj["grasp"] = self.grasp
        obj.update(reason=self.reason, reviewer=self.reviewer, time=self.time)
        if self.suggestion is not None:
            obj["suggestion"] = self.suggestion
        if self.source is not None:
            obj["source"] = self.source
        return obj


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
        grasp_votes / grasp_effective: the same per grasp, ``(key, grasp id) -> ...``
            (:func:`settle_grasp`; a ``conflict`` entry for a tie).
        recent: ``reviewer -> [(key, grasp id or None), ...]``: that reviewer's decisions in
            force, image and grasp ones together, most recent last (what a per-grasp session's
            ``undo`` takes back).
    """

    path: Path
    header: dict[str, Any] | None = None
    entries: list[JournalEntry] = field(default_factory=list)
    effective: dict[str, JournalEntry] = field(default_factory=dict)
    history: dict[str, list[str]] = field(default_factory=dict)
    truncated: str | None = None
    valid_bytes: int = 0
    votes: dict[str, dict[str, JournalEntry]] = field(default_factory=dict)
    grasp_votes: dict[GraspTarget, dict[str, JournalEntry]] = field(default_factory=dict)
    grasp_effective: dict[GraspTarget, JournalEntry] = field(default_factory=dict)
    recent: dict[str, list[tuple[str, str | None]]] = field(default_factory=dict)
    _stacks: dict[str, dict[str, list[JournalEntry]]] = field(default_factory=dict, repr=False)
    _grasp_stacks: dict[GraspTarget, dict[str, list[JournalEntry]]] = field(default_factory=dict, repr=False)

    def replay(self) -> None:
        """Recompute :attr:`effective`, :attr:`history` and :attr:`votes` from :attr:`entries`."""
        self.effective, self.history, self.votes, self._stacks = {}, {}, {}, {}
        self.grasp_votes, self.grasp_effective, self.recent, self._grasp_stacks = {}, {}, {}, {}
        for e in self.entries:
            self.apply(e)

    def _recent(self, e: JournalEntry, undo: bool) -> None:
        mine = self.recent.setdefault(e.reviewer, [])
        target = (e.key, e.grasp)
        if not undo:
            mine.append(target)
            return
        for j in range(len(mine) - 1, -1, -1):
            if mine[j] == target:
                del mine[j]
                break

    def _apply_grasp(self, e: JournalEntry) -> None:
        assert e.grasp is not None
        t = (e.key, e.grasp)
        stack = self._grasp_stacks.setdefault(t, {}).setdefault(e.reviewer, [])
        if e.decision == "grasp_undo":
            if stack:
                stack.pop()
                self._recent(e, True)
        else:
            stack.append(e)
            self._recent(e, False)
        v = {r: s[-1] for r, s in self._grasp_stacks[t].items() if s}
        settled = settle_grasp(v) if v else None
        if v:
            self.grasp_votes[t] = v
        else:
            self.grasp_votes.pop(t, None)
        if settled is None:
            self.grasp_effective.pop(t, None)
        else:
            self.grasp_effective[t] = settled

    def apply(self, e: JournalEntry) -> None:
        """Bring :attr:`effective`, :attr:`history` and :attr:`votes` up to date with one more
        entry (already in :attr:`entries`); the same result as :meth:`replay`, in O(1) for the
        usual entry (a writer applies each line it reads or writes, not the whole journal again)."""
        if e.grasp is not None:
            self._apply_grasp(e)
            return
        stack = self._stacks.setdefault(e.key, {}).setdefault(e.reviewer, [])
        if e.decision == "undo":
            if stack:
                stack.pop()
                self._recent(e, True)
                keys = self.history.get(e.reviewer, [])
                for j in range(len(keys) - 1, -1, -1):
                    if keys[j] == e.key:
                        del keys[j]
                        break
        else:
            stack.append(e)
            self.history.setdefault(e.reviewer, []).append(e.key)
            self._recent(e, False)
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
            f"{where}: the journal's header names the store {excerpt(header['store'])}, not {expected!r}: it was "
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
        raise JournalError(f"{where}: bad format_version {excerpt(version)}")
    if int(version.split(".")[0]) > int(JOURNAL_VERSION.split(".")[0]):
        raise JournalError(
            f"{where}: journal format {version} is newer than this gkdata reads ({JOURNAL_VERSION}); upgrade gkdata"
        )
    return obj


def _parse_entry(obj: Any, where: str, line: int) -> JournalEntry:
    if not isinstance(obj, dict):
        raise JournalError(f"{where}: expected a JSON object, got {excerpt(obj)}")
    for name in ("key", "decision", "reviewer", "time"):
        if not isinstance(obj.get(name), str) or not obj[name]:
            raise JournalError(f"{where}: missing or empty {name!r} (value {excerpt(obj.get(name))})")
    grasp = obj.get("grasp")
    allowed = DECISIONS if grasp is None else GRASP_DECISIONS
    if obj["decision"] not in allowed:
        raise JournalError(
            f"{where}: unknown decision {excerpt(obj['decision'])}"
            + (" for an image" if grasp is None else " for a grasp")
            + f"; expected one of {', '.join(allowed)}"
        )
    suggestion = _parse_grasp_fields(obj, grasp, where)
    reason = obj.get("reason")
    if reason is not None and not isinstance(reason, str):
        raise JournalError(f"{where}: reason must be a string or null (value {excerpt(reason)})")
    source = obj.get("source")
    if source is not None and source not in SOURCES:
        raise JournalError(f"{where}: unknown source {excerpt(source)}; expected one of {', '.join(SOURCES)}")
    try:
        check_reviewer(obj["reviewer"])
        check_text(obj["key"], "key", MAX_KEY)
        if reason is not None:
            check_text(reason, "reason", MAX_REASON)
    except ValueError as exc:
        raise JournalError(f"{where}: {exc}") from None
    return JournalEntry(
        obj["key"], obj["decision"], obj["reviewer"], obj["time"], reason, line, source, grasp, suggestion
    )


def _parse_grasp_fields(obj: dict[str, Any], grasp: Any, where: str) -> dict[str, Any] | None:
    """A per-grasp line's ``grasp`` id and ``suggestion`` checked; the suggestion (None without)."""
    suggestion = obj.get("suggestion")
    if grasp is None:
        if suggestion is not None:
            raise JournalError(f"{where}: a suggestion on a line without a grasp")
        return None
    try:
        check_grasp_id(grasp)
    except ValueError as exc:
        raise JournalError(f"{where}: {exc}") from None
    if obj["decision"] == "grasp_drop" and not (isinstance(obj.get("reason"), str) and obj["reason"].strip()):
        raise JournalError(f"{where}: a grasp_drop needs a reason")
    if (obj["decision"] == "grasp_add") != (suggestion is not None):
        raise JournalError(f"{where}: a grasp_add, and only a grasp_add, carries a suggestion")
    if suggestion is None:
        return None
    try:
        return check_suggestion(suggestion)
    except ValueError as exc:
        raise JournalError(f"{where}: {exc}") from None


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
        fd = open_companion_file(path, os.O_RDONLY, "review journal")
    except FileNotFoundError:
        return state
    with os.fdopen(fd, "rb") as f:
        try:
            data = read_capped(f, TEXT_CAPS["journal"], what="review journal", name=str(path))
        except InputError as exc:
            raise JournalError(str(exc)) from None
        except OSError as exc:
            raise JournalError(f"{path}: cannot read the review journal ({exc.strerror or exc})") from None
    parse_lines(state, data, 0)
    return state


def companion_dir(path: Path) -> Path:
    """The companion folder ``path`` (the claims folder), created if missing; never a link.

    Raises:
        JournalError: ``path`` is a symbolic link (refused, its target untouched), not a folder,
            or cannot be created.
    """
    if path.is_symlink():
        raise JournalError(
            f"{path}: is a symbolic link; a companion folder is never followed through a link (remove the link)"
        )
    if path.exists() and not path.is_dir():
        raise JournalError(f"{path}: is not a folder; cannot open the claim files in it (move it away)")
    try:
        path.mkdir(exist_ok=True)
    except OSError as exc:
        raise JournalError(f"{path}: cannot open or create the folder ({exc.strerror or exc})") from None
    if path.is_symlink() or not path.is_dir():  # replaced between the check and mkdir
        raise JournalError(f"{path}: is not a folder (or became a link); not used")
    return path


def open_companion_file(path: Path, flags: int, what: str) -> int:
    """:func:`gkdata.inputs.open_companion` of a journal companion, its refusals as JournalError.

    Raises:
        FileNotFoundError: ``path`` is missing and ``flags`` has no ``O_CREAT``.
        JournalError: a link, not a regular file (one line naming it), or any other OSError.
    """
    try:
        return open_companion(path, flags)
    except InputError as exc:
        raise JournalError(str(exc)) from None
    except FileNotFoundError:
        if flags & os.O_CREAT:
            raise JournalError(f"{path}: cannot create the {what} (its folder is missing)") from None
        raise
    except OSError as exc:
        raise JournalError(f"{path}: cannot open the {what} ({exc.strerror or exc})") from None


def read_holder(fd: int, *, with_name: bool = False) -> str:
    """`` (pid P on HOST, since TIME)`` (``with_name``: `` (REVIEWER, pid P on HOST, since TIME)``)
    from the JSON a lock or claim file holds, or ``""``: at most :data:`gkdata.inputs.TEXT_CAPS`
    ``claim`` bytes are read, and each value is shown as a bounded excerpt."""
    raw = os.pread(fd, TEXT_CAPS["claim"], 0)
    try:
        info = json.loads(raw.decode("utf-8", "replace").strip())
    except (ValueError, RecursionError):
        return ""
    if not isinstance(info, dict):
        return ""
    name = f"{excerpt(info.get('reviewer'), 66)}, " if with_name else ""
    return (
        f" ({name}pid {excerpt(info.get('pid'), 20)} on {excerpt(info.get('host'), 60)}, "
        f"since {excerpt(info.get('since'), 40)})"
    )


def parse_lines(state: JournalState, data: bytes, offset: int) -> int:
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
        except RecursionError:  # 100,000 nested [: no journal line nests
            raise JournalError(f"{where}: not a journal line (it nests too deeply to read)") from None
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
