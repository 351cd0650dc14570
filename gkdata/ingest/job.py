"""The job folder of an ingest (``<out>.partial/``): its lock, the record of the job that a resume
must match, the check that the output may be written, and the cleaning of what a killed run left."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from gkdata.ingest.options import IngestError, IngestOptions
from gkdata.inputs import TEXT_CAPS, InputError, read_text
from gkdata.store.shard import SUFFIX, ShardError, verify_shard

__all__ = ["check_output", "prepare_output", "clean_job"]


def _lock(work: Path) -> Any:
    """Hold an exclusive lock on the job folder for this process's life (released even by kill -9)."""
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks; concurrent ingests to one output are not detected
        return None
    fh = open(work / "lock", "a")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise IngestError(f"{work}: another gkdata ingest is writing this output right now") from None
    return fh


def check_output(opts: IngestOptions) -> None:
    """Refuse (:class:`~gkdata.outputs.OutputConflictError`) an output that is the source, the object
    map, a file inside the source folder, or an existing path that is not a regular file."""
    from gkdata.outputs import OutputConflictError, check_outputs, check_replaceable

    check_outputs([("-o", opts.out)], [("the source", opts.src), ("the object map", opts.object_map)])
    src = os.path.realpath(opts.src)
    if (
        os.path.isdir(src)
        and os.path.realpath(opts.out).startswith(src.rstrip(os.sep) + os.sep)
        and os.path.lexists(opts.out)
    ):
        raise OutputConflictError(
            f"-o {opts.out} is a file inside the source folder {opts.src}; it would be overwritten"
        )
    check_replaceable(opts.out)


def _recorded_job(job_file: Path) -> Any:
    """The job a stage recorded (None when its record is missing or unreadable)."""
    try:
        return json.loads(read_text(job_file, TEXT_CAPS["json"], what="ingest job record"))
    except (InputError, ValueError):
        return None


def prepare_output(
    opts: IngestOptions, job: dict[str, Any], *, notes: list[str] | None = None
) -> tuple[Path, bool, Any]:
    """The job folder ``<out>.partial`` to write (made, or resumed with ``opts.resume``), whether
    it is resumed, and its lock. The stage of an interrupted ingest (its lock free: the process that
    held it is gone) is continued when it recorded the same job, and removed when it recorded
    another (nothing is lost: a different job's shards are of no use to this one); either way a
    line saying so is appended to ``notes``. One that a running ingest holds is left alone
    (IngestError)."""
    out = Path(opts.out)
    work = out.with_name(out.name + ".partial")
    if not out.parent.exists():
        raise IngestError(f"{out.parent}: output folder does not exist")
    if out.exists() and not opts.overwrite and not opts.resume:
        raise IngestError(f"{out}: already exists (use --overwrite to replace it)")
    job_file = work / "job.json"
    for trash in out.parent.glob(out.name + ".partial.done-*"):
        shutil.rmtree(trash, ignore_errors=True)  # left by a kill while cleaning up a finished run
    if work.exists() and not job_file.exists() and not any(work.glob("shard-*" + SUFFIX)):
        held = _lock(work)  # a live ingest that has not recorded its job yet holds it: IngestError
        if held is not None:
            held.close()
        shutil.rmtree(work)  # killed before the job was recorded: nothing to keep
        if notes is not None:
            notes.append(f"removed {work}: the empty stage of an interrupted ingest")
    if work.exists():
        lock = _lock(work)
        if not opts.resume:
            if lock is None:  # no advisory locks here: a live ingest cannot be told from a dead one
                raise IngestError(
                    f"{work}: an interrupted ingest is here; use --resume to continue it, or remove the folder"
                )
            shards = len(list(work.glob("shard-*" + SUFFIX)))
            if _recorded_job(job_file) == job:  # the same job: continue it, nothing is lost
                if notes is not None:
                    notes.append(
                        f"continued {work}: the stage of an interrupted ingest of the same job "
                        f"({shards} committed shards)"
                    )
                return work, True, lock
            lock.close()
            shutil.rmtree(work)
            if notes is not None:
                notes.append(
                    f"removed {work}: the stage of an interrupted ingest of another job ({shards} committed "
                    "shards)"
                )
            return prepare_output(opts, job, notes=notes)
        old = _recorded_job(job_file)
        if old != job:
            diff = [k for k in job if old is None or old.get(k) != job[k]]
            raise IngestError(
                f"{work}: holds a different ingest job (differs in {', '.join(diff)}); remove it to start again"
            )
        return work, True, lock
    if out.exists() and opts.resume and not opts.overwrite:
        return work, False, None  # finished before: caller reports
    work.mkdir()
    lock = _lock(work)
    tmp = job_file.with_suffix(".tmp")
    tmp.write_text(json.dumps(job, indent=1))
    os.replace(tmp, job_file)
    return work, False, lock


def clean_job(work: Path, out: Path, shard_paths: list[Path]) -> list[str]:
    """Remove what a killed run left half-written (shard and store temporaries; we hold the job's
    lock) and every committed shard whose bytes changed since it was written; returns why each
    of those was removed (the report's ``damaged_shards``)."""
    for p in work.glob(f"shard-*{SUFFIX}.tmp-*"):
        p.unlink(missing_ok=True)
    for p in out.parent.glob(out.name + ".tmp-*"):
        p.unlink(missing_ok=True)  # an assembler's file of a killed run
    damaged = []
    for p in shard_paths:
        if p.exists():
            try:
                verify_shard(p)  # a committed shard is trusted only if its bytes are those written
            except ShardError as exc:
                damaged.append(str(exc))
                p.unlink()
    return damaged
