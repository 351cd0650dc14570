"""The journal's writer: one reviewer's process appending decisions to a store's journal
(:mod:`gkdata.curation.journal` has the format, reading and replay), and the reviewer's name
lock it holds.

One process per reviewer name: :class:`ReviewerLock` is an exclusive non-blocking ``flock`` on
``<store>.review.claims/reviewer-<name>.lock`` (:func:`~gkdata.curation.journal.reviewer_lock_path`);
a second process with the same name is refused, naming the process and host that hold it.
:class:`JournalWriter` holds the locks of the names it records for, then appends whole lines under
``<store>.review.lock``, each ``fsync``'d. Every file here is opened with
:func:`~gkdata.curation.journal.open_companion_file` (``O_NOFOLLOW``, regular files only): a
planted symbolic link is refused, naming it, and its target is never truncated nor written.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from gkdata.inputs import TEXT_CAPS

from .grasp_votes import GRASP_DECISIONS, check_grasp_id, check_suggestion
from .journal import (
    DECISIONS,
    JOURNAL_FORMAT,
    JOURNAL_VERSION,
    MAX_KEY,
    MAX_REASON,
    REASONS,
    SOURCES,
    JournalEntry,
    JournalError,
    JournalLockedError,
    JournalState,
    check_reviewer,
    check_text,
    companion_dir,
    host_name,
    journal_path,
    lock_path,
    open_companion_file,
    parse_lines,
    read_holder,
    reviewer_lock_path,
    utc_now,
)

__all__ = ["ReviewerLock", "JournalWriter"]


class ReviewerLock:
    """The exclusive ``flock`` on :func:`reviewer_lock_path` of one reviewer name: held by the one
    process reviewing (or applying decisions) as that name; the file holds its pid, host and start
    time for the refusal a second process gets. :meth:`release` (or the process's end) drops it.

    Raises:
        JournalLockedError: another process holds the name (the message names its pid and host).
        JournalError: the lock file is a link or not a regular file (refused, untouched), or
            cannot be opened.
    """

    def __init__(self, store_path: str | os.PathLike[str], reviewer: str):
        self.store_path = Path(store_path)
        self.reviewer = check_reviewer(reviewer)
        self.path = reviewer_lock_path(store_path, self.reviewer)
        companion_dir(self.path.parent)
        fd = open_companion_file(self.path, os.O_RDWR | os.O_CREAT, "reviewer lock file")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                who = read_holder(fd)
            finally:
                os.close(fd)
            raise JournalLockedError(
                f"{self.store_path}: the store is being reviewed by {self.reviewer!r} already{who}; "
                f"one process per reviewer name: give another --reviewer (lock {self.path})"
            ) from None
        self._fd: int | None = fd
        info = {"reviewer": self.reviewer, "pid": os.getpid(), "host": host_name(), "since": utc_now()}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(info).encode(), 0)
        except OSError:
            pass  # the lock is the flock; the text is for people

    def release(self) -> None:
        """Drop the lock (its text emptied first)."""
        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)
        except OSError:
            pass
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None


class JournalWriter:
    """Append-only writer of a store's journal for one reviewer (a context manager); several
    writers with different reviewer names may append to one journal at once.

    Opening takes the :class:`ReviewerLock` of ``reviewer`` and of each name of ``also_as``
    (raising :class:`JournalLockedError`, with the process and host that hold it, when another
    process reviews under one of those names; then none is held); then, under the journal's
    append lock, cuts a truncated last line off and writes the header when the journal is new.
    :meth:`record` appends one decision under the append lock, fsync'd, after reading what other
    writers appended (:meth:`refresh`). The journal and its append lock are opened with
    :func:`open_companion_file` (never through a link).

    Args:
        store_path: the store being reviewed; the journal is :func:`journal_path` of it.
        reviewer: the name this process reviews as (shown to a second process with that name).
        also_as: further names this writer records decisions for (``review --apply`` of a CSV
            naming several reviewers): their locks are held too, so no session of theirs runs
            meanwhile.
    """

    def __init__(self, store_path: str | os.PathLike[str], *, reviewer: str, also_as: Sequence[str] = ()):
        self.store_path = Path(store_path)
        self.path = journal_path(store_path)
        self.reviewer = check_reviewer(reviewer)
        self._fd: int | None = None
        self._append_fd: int | None = None
        self._locks: list[ReviewerLock] = []
        try:
            for name in sorted({self.reviewer, *(check_reviewer(n) for n in also_as)}):
                self._locks.append(ReviewerLock(store_path, name))
            self._append_fd = open_companion_file(
                lock_path(store_path), os.O_RDWR | os.O_CREAT, "review lock file"
            )
            self._fd = open_companion_file(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT, "review journal")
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

    def refresh(self) -> int:
        """Read what other writers appended since the last look; returns how many new entries."""
        if self._fd is None:
            raise JournalError(f"{self.path}: the journal writer is closed")
        size = os.fstat(self._fd).st_size
        if size < self.state.valid_bytes:  # cut below what was read: only a foreign rewrite does that
            raise JournalError(f"{self.path}: the journal shrank while being reviewed; it was rewritten")
        if size > TEXT_CAPS["journal"]:
            raise JournalError(
                f"{self.path}: the review journal is larger than the {TEXT_CAPS['journal'] // 2**20} MB cap; not read"
            )
        data = os.pread(self._fd, size - self.state.valid_bytes, self.state.valid_bytes)
        return parse_lines(self.state, data, self.state.valid_bytes)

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
        self,
        key: str,
        decision: str,
        *,
        reason: str | None = None,
        reviewer: str | None = None,
        source: str | None = None,
        grasp: str | None = None,
        suggestion: dict[str, Any] | None = None,
    ) -> JournalEntry:
        """Append one decision (fsync'd before returning) and update :attr:`state`.

        Args:
            key: the sample key.
            decision: ``keep``, ``reject``, ``skip`` or ``undo`` (an image); with ``grasp``, one
                of :data:`~gkdata.curation.grasp_votes.GRASP_DECISIONS`.
            reason: required (non-empty) for ``reject`` and ``grasp_drop``; one of
                :data:`REASONS` (a rule's name for a grasp) or free text.
            reviewer: who decided (default: the writer's reviewer; another name must be one the
                writer holds the lock of: ``reviewer`` or ``also_as``).
            source: ``csv`` for a decision applied from a CSV (:data:`SOURCES`), None when typed.
            grasp: the content id of the grasp decided on (:mod:`gkdata.grasp_ids`), None for
                the image.
            suggestion: a ``grasp_add``'s suggestion (``values``, ``score``, ``checkpoint``).

        Raises:
            ValueError: unknown decision or source, reject or drop without a reason, an add
                without its suggestion, bad reviewer name, or a reviewer whose lock this writer
                does not hold.
        """
        allowed = DECISIONS if grasp is None else GRASP_DECISIONS
        if decision not in allowed:
            raise ValueError(f"unknown decision {decision!r}; expected one of {', '.join(allowed)}")
        if decision in ("reject", "grasp_drop") and not (reason and reason.strip()):
            raise ValueError(
                f"a {decision} needs a reason: " + ", ".join(REASONS) + ", a rule's name or free text"
            )
        if (decision == "grasp_add") != (suggestion is not None):
            raise ValueError("a grasp_add, and only a grasp_add, carries the suggestion it accepts")
        if suggestion is not None:
            suggestion = check_suggestion(suggestion)
        if grasp is not None:
            check_grasp_id(grasp)
        reviewer = check_reviewer(reviewer if reviewer is not None else self.reviewer)
        if reviewer not in {lock.reviewer for lock in self._locks}:
            raise ValueError(
                f"reviewer {reviewer!r}: this writer holds the lock of {', '.join(lk.reviewer for lk in self._locks)} "
                "only (open it with also_as=[...])"
            )
        if source is not None and source not in SOURCES:
            raise ValueError(f"unknown source {source!r}; expected one of {', '.join(SOURCES)}")
        reason = check_text(reason.strip(), "reason", MAX_REASON) if reason else None
        check_text(key, "key", MAX_KEY)
        with self._appending():
            entry = JournalEntry(
                key,
                decision,
                reviewer,
                utc_now(),
                reason,
                2 + len(self.state.entries),
                source,
                grasp,
                suggestion,
            )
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
        while self._locks:
            self._locks.pop().release()

    def close(self) -> None:
        """Release the lock and close the journal."""
        self._release()

    def __enter__(self) -> JournalWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
