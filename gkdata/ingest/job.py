"""The job folder of an ingest (``<out>.partial/``): its lock, the record of the job that a resume
must match, the check that the output may be written, and the cleaning of what a killed run left."""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
from pathlib import Path
from typing import Any

from gkdata.ingest.options import IngestError, IngestOptions
from gkdata.inputs import TEXT_CAPS, InputError, open_companion, read_text
from gkdata.outputs import atomic_write
from gkdata.store.shard import SUFFIX, ShardError, verify_shard

__all__ = ["check_output", "prepare_output", "clean_job", "foreign_entry"]


def _lock(work: Path) -> Any:
    """Hold an exclusive lock on the job folder for this process's life (released even by kill -9).
    The lock file is opened with :func:`gkdata.inputs.open_companion`: a planted link is refused."""
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks; concurrent ingests to one output are not detected
        return None
    try:
        fd = open_companion(work / "lock", os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    except InputError as exc:
        raise IngestError(f"{exc}; the ingest stage {work} is not ours: nothing was removed") from None
    fh = os.fdopen(fd, "a")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise IngestError(f"{work}: another gkdata ingest is writing this output right now") from None
    return fh


#: the names an ingest writes in its stage: the job record (and its temporaries), the lock, the
#: committed shards and theirs (``.tmp-PID``), the assembler's log
_STAGE_NAMES = re.compile(
    r"job\.json|job\.tmp|\.job\.json\.\d+-[0-9a-f]+\.tmp|lock|shard-\d+\.shard(\.tmp-\d+)?|assembler-\d+\.log"
)


def _is_job_record(doc: Any) -> bool:
    """Whether ``doc`` (a parsed job.json) is the record of an ingest job (:meth:`IngestOptions.job`)."""
    return isinstance(doc, dict) and isinstance(doc.get("job_version"), int) and "keys_sha256" in doc


def foreign_entry(work: Path) -> str | None:
    """Why the folder ``work`` is not provably an ingest's stage (the first path that is not ours),
    or None when it is: a real folder (not a link), holding only regular files with our names
    (:data:`_STAGE_NAMES`), its ``job.json`` (if any) an ingest's job record."""
    try:
        st = os.lstat(work)
    except FileNotFoundError:
        return None
    if stat.S_ISLNK(st.st_mode):
        return f"{work} is a symbolic link"
    if not stat.S_ISDIR(st.st_mode):
        return f"{work} is not a folder"
    for entry in sorted(os.scandir(work), key=lambda e: e.name):
        if not _STAGE_NAMES.fullmatch(entry.name) or not entry.is_file(follow_symlinks=False):
            return f"{entry.path} is not a file an ingest writes"
        if entry.name == "job.json" and not _is_job_record(_recorded_job(Path(entry.path))):
            return f"{entry.path} is not an ingest's job record"
    return None


def _refuse_foreign(work: Path) -> None:
    """Raise IngestError (exit 3) when ``work`` is not provably our stage; nothing is removed."""
    why = foreign_entry(work)
    if why is not None:
        raise IngestError(
            f"{work}: is in the way of the ingest's stage and is not one ({why}); nothing was removed: "
            "move it away or choose another -o"
        )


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
    (IngestError). A folder (or link) at ``<out>.partial`` that is not provably an ingest's stage
    (:func:`foreign_entry`: a user's file in it, a link, a job.json that is no job record) is
    never removed nor written into: IngestError naming the first foreign path (exit 3)."""
    out = Path(opts.out)
    work = out.with_name(out.name + ".partial")
    if not out.parent.exists():
        raise IngestError(f"{out.parent}: output folder does not exist")
    if out.exists() and not opts.overwrite and not opts.resume:
        raise IngestError(f"{out}: already exists (use --overwrite to replace it)")
    job_file = work / "job.json"
    for trash in out.parent.glob(out.name + ".partial.done-*"):
        if (
            re.fullmatch(re.escape(out.name) + r"\.partial\.done-\d+", trash.name)
            and foreign_entry(trash) is None
        ):
            shutil.rmtree(trash, ignore_errors=True)  # left by a kill while cleaning up a finished run
    _refuse_foreign(work)  # a user's folder (or a link) named like the stage: never removed nor written into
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
    atomic_write(job_file, json.dumps(job, indent=1))
    return work, False, lock


def clean_job(work: Path, out: Path, shard_paths: list[Path]) -> list[str]:
    """Remove what a killed run left half-written (shard and store temporaries; we hold the job's
    lock) and every committed shard whose bytes changed since it was written; returns why each
    of those was removed (the report's ``damaged_shards``)."""
    for p in work.glob(f"shard-*{SUFFIX}.tmp-*"):
        p.unlink(missing_ok=True)
    for p in out.parent.glob(out.name + ".tmp-*"):
        if re.fullmatch(re.escape(out.name) + r"\.tmp-\d+", p.name) and p.is_file() and not p.is_symlink():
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
