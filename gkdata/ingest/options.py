"""What an ingest job is: its options (and the job record a resume must match), its errors, and
the problem records of its report (what ingest did about each problem)."""

from __future__ import annotations

import hashlib
from collections.abc import Container, Sequence
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from gkdata.sample import Problem

__all__ = [
    "JOB_VERSION",
    "DROP_KINDS",
    "IngestError",
    "IngestOptions",
    "StrictError",
    "options_dict",
    "problem_action",
    "problem_records",
    "now_utc",
]

JOB_VERSION = 2  # 2: flat shard files (gkdata.store.shard) instead of HDF5 shards
#: problem kinds that mean one rectangle / grasp line was dropped
DROP_KINDS = (
    "nan_corner",
    "malformed_line",
    "incomplete_rectangle",
    "degenerate_rectangle",
    "non_finite",
    "out_of_range",
)


def problem_action(p: Problem, ingested: Container[str]) -> str:
    """What ingest did about one problem, in a few words: ``sample skipped`` (an error on a
    sample that is not in the store), ``file not used`` (an error that left the sample, or no
    sample, in: a duplicate copy, an unreadable z.txt or archive, a refused member),
    ``grasp dropped`` (a rectangle / grasp line, :data:`DROP_KINDS`; ``line ignored`` in an
    object or background map), ``read as Latin-1``
    (non-UTF-8 text), or ``sample kept`` (a warning: the sample is in the store without the faulty
    part, e.g. no negative grasps, no depth, no object id)."""
    if p.severity == "error":
        return "sample skipped" if p.key is not None and p.key not in ingested else "file not used"
    if p.kind in DROP_KINDS:
        return (
            "grasp dropped" if p.key is not None else "line ignored"
        )  # key None: an object / background map line
    if p.kind == "non_utf8":
        return "read as Latin-1"
    return "sample kept"


def problem_records(problems: Sequence[Problem], ingested: Container[str]) -> list[dict[str, Any]]:
    """Every problem as a record of schemas/ingest-report.schema.json ``$defs/problem`` with its
    ``action`` (:func:`problem_action`; ``ingested``: the keys in the store), the skipped samples
    first, then by file and line."""
    rows = [dict(p.to_dict(), action=problem_action(p, ingested)) for p in problems]
    rows.sort(key=lambda r: (r["action"] != "sample skipped", r["file"], r["line"] or 0))
    return rows


class IngestError(Exception):
    """An ingest that cannot start or go on (bad source, existing output, mismatched resume)."""


class StrictError(IngestError):
    """A problem was found and ``strict`` was set; nothing was written at the output path."""

    def __init__(self, problem: Problem):
        super().__init__(f"--strict: {problem}")
        self.problem = problem


@dataclass(frozen=True)
class IngestOptions:
    """What to ingest and how.

    Args:
        fmt: ``cornell`` or ``jacquard``.
        src: dataset root: a folder, a zip file, or a folder of zip files.
        out: store path to write.
        workers: worker processes reading and writing samples (1: in this process).
        resume: continue an interrupted ingest of the same job.
        strict: any problem is fatal.
        overwrite: replace an existing store at ``out``.
        codec: store codec (see gkdata.store).
        object_map: Cornell object map file (image -> object id).
        shard_size: samples per shard (the unit of resumable work).
    """

    fmt: str
    src: str
    out: str
    workers: int = 1
    resume: bool = False
    strict: bool = False
    overwrite: bool = False
    codec: str = "gzip"
    object_map: str | None = None
    shard_size: int = 32

    def job(self, keys: list[str]) -> dict[str, Any]:
        """What must match for a resume to continue a previous run."""
        return {
            "job_version": JOB_VERSION,
            "format": self.fmt,
            "src": str(Path(self.src).resolve()),
            "codec": self.codec,
            "object_map": None if self.object_map is None else str(Path(self.object_map).resolve()),
            "shard_size": self.shard_size,
            "samples": len(keys),
            "keys_sha256": hashlib.sha256("\n".join(keys).encode()).hexdigest(),
        }


def now_utc() -> str:
    """The current UTC time as ISO 8601 to the second (``2026-12-22T15:30:00+00:00``)."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def options_dict(opts: IngestOptions) -> dict[str, Any]:
    return asdict(opts)
