"""Samples skipped as bad while training or evaluating, reported once instead of line by line.

:class:`gknet.data.GraspDataset` replaces a sample it cannot use (no depth, unreadable arrays,
sizes that differ) by the next index and warns with a :class:`BadSampleWarning` that names the
key and the reason, the first time that key fails in a process. On a store where many samples are
bad (the real Cornell samples: 9 of 15 frames lack depth) that is still one line per key, each
with Python's source excerpt; :func:`collect_bad_samples` gathers them instead, so that a command
prints one summary line (:meth:`BadSampleLog.summary`: the count, the keys, the first reason) when
it ends. ``gknet`` installs it around every command.

With ``--workers N`` the samples are read in DataLoader worker processes, which cannot add to the
parent's log: a worker shows Python's usual warning, once per bad key per worker (gknet's
training loader starts its workers with ``forkserver``, so they do not inherit the hook; a
``fork``-ed process inside the context prints one plain line instead). With the default of 0
workers every bad sample is in the summary. No torch here, so that the CLI can install it before
it imports torch.
"""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

__all__ = ["BadSampleWarning", "BadSampleLog", "collect_bad_samples"]

#: keys named in a summary line before "... (N more)"
SUMMARY_KEYS = 12
#: characters of the first reason shown in a summary line
REASON_CHARS = 200


class BadSampleWarning(UserWarning):
    """A sample was skipped and replaced by the next one: ``key`` (the sample's key) and
    ``reason`` (the error, ``Type: message``)."""

    def __init__(self, message: str, key: str = "", reason: str = "") -> None:
        super().__init__(message)
        self.key = key
        self.reason = reason


@dataclass
class BadSampleLog:
    """The bad samples met inside :func:`collect_bad_samples`: ``samples`` maps each key to its
    first reason, in the order met."""

    samples: dict[str, str] = field(default_factory=dict)

    def add(self, key: str, reason: str) -> None:
        self.samples.setdefault(key, reason)

    def summary(self) -> str | None:
        """One line: the count, the keys (the first :data:`SUMMARY_KEYS`), the first reason; None
        when no sample was bad."""
        if not self.samples:
            return None
        keys = list(self.samples)
        n = len(keys)
        shown = ", ".join(keys[:SUMMARY_KEYS]) + (
            f", ... ({n - SUMMARY_KEYS} more)" if n > SUMMARY_KEYS else ""
        )
        reason = " ".join(self.samples[keys[0]].split())
        if len(reason) > REASON_CHARS:
            reason = reason[: REASON_CHARS - 3] + "..."
        noun = "sample" if n == 1 else "samples"
        return f"{n} bad {noun} skipped, each replaced by the next one: {shown} (first: {reason})"


@contextmanager
def collect_bad_samples() -> Iterator[BadSampleLog]:
    """Inside the context, every :class:`BadSampleWarning` of this process goes to the yielded
    :class:`BadSampleLog` instead of being printed; other warnings are shown as usual. The
    warning filters and ``warnings.showwarning`` are restored on exit."""
    log = BadSampleLog()
    pid = os.getpid()
    with warnings.catch_warnings():
        original = warnings.showwarning
        warnings.simplefilter("always", BadSampleWarning)  # every key counts, whatever the call site

        def show(message, category, filename, lineno, file=None, line=None):  # type: ignore[no-untyped-def]
            if not issubclass(category, BadSampleWarning):
                original(message, category, filename, lineno, file, line)
            elif os.getpid() == pid:
                log.add(
                    getattr(message, "key", "") or str(message),
                    getattr(message, "reason", "") or str(message),
                )
            else:  # a forked DataLoader worker: one plain line, no source excerpt
                print(f"warning: {message}", file=sys.stderr if file is None else file)

        warnings.showwarning = show
        yield log
