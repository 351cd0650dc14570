"""Ingest a dataset tree into a store: discover -> read -> shards -> store.

Longer than 600 lines because its three ways of running a job (samples fed to the assembler
process, shards written in this process, worker processes) share one job's state (options, shards,
resume lock, report) and are one protocol with :mod:`gkdata.store.assembler`. It sits beside
:mod:`gkdata.readers`, not inside :mod:`gkdata.store`, so that the store never imports a reader.

Crash safety: samples are written in fixed shards (``shard_size`` samples in discovery order) to
``<out>.partial/shard-NNNNNN.shard`` (flat files of compressed chunks, :mod:`gkdata.store.shard`); a
shard is renamed into place only when complete and fsync'd. Who writes what:

- jobs of ASSEMBLE_AHEAD_SHARDS shards or more, one reading process (``workers=1``): this process
  only reads and decodes; it hands every sample (image arrays through shared memory) to a second
  process (``python -m gkdata.store.assembler``), which compresses it, appends it to its shard, stores
  it in ``<out>.tmp-<pid>`` and commits each shard this process closes. Measured: the reading
  slowed by 13 % when a thread of the same process compressed beside it, by 4 % when another
  process did (a GIL shared with the compressing and h5py-calling thread; BENCHMARKS.md);
- ``workers >= 2``: worker processes read and write whole shards; the second process stores each
  committed shard in ``<out>.tmp-<pid>`` as soon as it appears;
- smaller jobs: this process reads, a thread of it writes the shards, and they are merged into
  ``<out>.tmp`` at the end (no second interpreter to start).

The store file is renamed to ``<out>`` at the very end. After a crash (``kill -9`` included)
``resume=True`` keeps every committed shard, redoes the rest and assembles the same content an
uninterrupted run writes. ``out`` never holds a half-written file.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import shutil
import time
from collections import Counter
from collections.abc import Callable, Container, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from gkdata.readers import SampleError, SampleRef, make_reader
from gkdata.sample import Problem
from gkdata.store.shard import SUFFIX, ShardError, verify_shard

__all__ = [
    "IngestOptions",
    "IngestError",
    "StrictError",
    "ingest",
    "DROP_KINDS",
    "problem_action",
    "problem_records",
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


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


# -- worker side -----------------------------------------------------------------------------

_progress_queue: Any = None


def _init_worker(queue: Any) -> None:
    global _progress_queue
    _progress_queue = queue


class _Committer:
    """Publishes finished shards (fsync + rename, :meth:`gkdata.store.shard.ShardWriter.publish`) in a
    thread of its own, so that the reading of the next shard goes on during the fsync (measured:
    the fsyncs of 300 Cornell frames took 0.14-0.33 s of the reading thread). Used by the
    in-process path; :meth:`drain` waits for every publish and re-raises the first failure."""

    def __init__(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="gkdata-commit")
        self._pending: list[Future[None]] = []

    def submit(self, writer: Any) -> None:
        """Queue ``writer``'s publish; first re-raise the failure of an earlier one (a full disk
        stops the ingest at the next shard, not after reading everything)."""
        done = [f for f in self._pending if f.done()]
        self._pending = [f for f in self._pending if not f.done()]
        for f in done:
            f.result()
        self._pending.append(self._pool.submit(writer.publish))

    def drain(self) -> None:
        try:
            for f in self._pending:
                f.result()
        finally:
            self._pending.clear()

    def close(self) -> None:
        """Let what was submitted finish (a shard that was read whole is kept), then stop."""
        self._pool.shutdown(wait=True)


def _run_shard(
    opts: IngestOptions,
    index: int,
    refs: list[SampleRef],
    workdir: str,
    tick: Callable[[], None] | None = None,
    committer: _Committer | None = None,
    sink: _AheadAssembler | None = None,
) -> dict[str, Any]:
    """Read ``refs`` as shard ``index``; returns the shard's summary. The samples go to ``sink``
    (the assembler process, which writes and commits the shard) when given; else this process
    writes the shard and commits it (with ``committer``: hands the fsync and rename to it and
    returns before they are done)."""
    from gkdata.store.shard import ShardWriter

    reader = make_reader(opts.fmt, opts.src, object_map=None)
    writer = (
        None
        if sink is not None
        else ShardWriter(Path(workdir) / f"shard-{index:06d}{SUFFIX}", codec=opts.codec)
    )
    results: list[dict[str, Any]] = []
    # one writer thread: sample i is compressed and written while sample i+1 is read and decoded
    # (OpenCV, hashlib and ISA-L release the GIL); at most two samples are in memory
    pool = ThreadPoolExecutor(max_workers=1)
    writing: Future[None] | None = None
    try:
        for ref in refs:
            sample, result = _read_sample(reader, ref)
            results.append(result)
            if sample is not None:
                if opts.strict and sample.problems:
                    raise StrictError(sample.problems[0])
                if sink is not None:
                    sink.send_sample(index, sample)
                else:
                    assert writer is not None
                    if writing is not None:
                        writing.result()
                    writing = pool.submit(writer.write, sample)
            if opts.strict and results[-1]["status"] != "ok":
                raise StrictError(Problem.from_dict(results[-1]["problems"][0]))
            if tick is not None:
                tick()
            elif _progress_queue is not None:
                _progress_queue.put(1)
        if writing is not None:
            writing.result()
        if sink is not None:
            sink.close_shard(index, results)
        elif committer is None:
            writer.commit(results)
        else:
            writer.close(results)
            committer.submit(writer)
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        if writer is not None:
            writer.abort()
        raise
    finally:
        pool.shutdown(wait=True)
        reader.tree.close()
    return {"index": index, "results": results}


def _result(key: str, status: str, problems: list[dict[str, Any]], sample: Any = None) -> dict[str, Any]:
    """One sample's entry in its shard's results (``sample``: the sample read, for an ok one)."""
    ok = sample is not None
    return {
        "key": key,
        "status": status,
        "problems": problems,
        "bytes_in": sum(f.bytes for f in sample.files) if ok else 0,
        "grasps": 0 if not ok or sample.grasps is None else int(len(sample.grasps)),
        "neg_grasps": 0 if not ok or sample.neg_grasps is None else int(len(sample.neg_grasps)),
    }


def _read_sample(reader: Any, ref: SampleRef) -> tuple[Any, dict[str, Any]]:
    """(sample, its result), or (None, a skipped result) when it cannot be read: a SampleError's
    problem, or an unexpected error recorded as an ``internal_error`` problem (a reader bug must
    not sink a run of thousands)."""
    try:
        sample = reader.read(ref)
        sample.object_id = ref.extra.get("object_id", sample.object_id)
        sample.background = ref.extra.get("background", sample.background)
    except SampleError as exc:
        return None, _result(ref.key, "skipped", [exc.problem.to_dict()])
    except Exception as exc:
        first = next(iter(ref.files.values()))
        problem = Problem(
            "internal_error",
            first,
            f"unexpected {type(exc).__name__} while reading: {exc} (please report this)",
            "error",
            key=ref.key,
        )
        return None, _result(ref.key, "skipped", [problem.to_dict()])
    return sample, _result(sample.key, "ok", [p.to_dict() for p in sample.problems], sample)


# -- the store assembled ahead, in a second process -------------------------------------------

#: jobs of at least this many shards assemble the store in a second process while shards are
#: still being written (fewer: the shards are merged at the end, in this process). 2, measured:
#: 60 Jacquard images (2 shards) fed to the assembler against merged at the end, paired rounds,
#: median ratio to decode-only 0.88 / 0.85 against 0.80 / 0.76 (16 of 16 rounds better); one
#: shard (20 images): 0.73 against 0.75, the same within noise, so one-shard jobs stay in-process
ASSEMBLE_AHEAD_SHARDS = 2


#: shared-memory slots for the samples sent to the assembler process (one being compressed there,
#: one being filled here, one spare)
FEED_SLOTS = 3


class _AheadAssembler:
    """Driver side of the assembler process (``python -m gkdata.store.assembler``, an interpreter of
    its own: no main-module re-import, so scripts need no ``__main__`` guard for it). It builds
    ``<out>.tmp-<pid>`` in shard order while the shards are still being read; at :meth:`finish`
    it gets the report, writes the index, fsyncs and exits; the driver renames.

    With ``feed`` (one reading process) the samples are sent to it (:meth:`send_sample`,
    :meth:`close_shard`) and it writes the shards too: the reading process neither compresses
    nor calls h5py. The image arrays travel through shared memory (``os.memfd_create``; where
    that is missing, inside the pickled message). Without ``feed`` it stores each shard once a
    worker process has committed it."""

    def __init__(self, out: Path, work: Path, n_shards: int, source: str, codec: str, *, feed: bool = False):
        import subprocess
        import sys

        self.tmp = out.with_name(f"{out.name}.tmp-{os.getpid()}")
        self._log = work / f"assembler-{os.getpid()}.log"  # a file, not a pipe nobody reads until the end
        self._fds: list[int] = []
        self._maps: list[Any] = []
        self._free: list[int] = []
        self.feed = feed
        argv = [
            sys.executable,
            "-m",
            "gkdata.store.assembler",
            str(self.tmp),
            str(work),
            str(n_shards),
            source,
            codec,
            str(os.getpid()),
        ]
        if feed:
            if hasattr(os, "memfd_create"):
                self._fds = [
                    os.memfd_create(f"gkdata-slot-{k}") for k in range(FEED_SLOTS)
                ]  # close-on-exec; pass_fds hands them on
                self._maps = [None] * FEED_SLOTS
                self._free = list(range(FEED_SLOTS))
                argv.append("memfd:" + ",".join(map(str, self._fds)))
            else:
                argv.append("inline")
        with self._log.open("wb") as err:
            self._proc = subprocess.Popen(
                argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, pass_fds=self._fds
            )
        self._done = False

    def _failed(self) -> IngestError:
        code = self._proc.wait()
        try:
            err = self._log.read_text(errors="replace").strip()
        except OSError:
            err = ""
        return IngestError(
            f"{self.tmp}: assembling the store failed (exit code {code}): "
            f"{err.splitlines()[-1] if err else 'no message'}"
        )

    def _send(self, msg: tuple) -> None:
        import pickle

        assert self._proc.stdin is not None
        try:
            pickle.dump(msg, self._proc.stdin, protocol=5)
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError):
            raise self._failed() from None

    def _slot(self) -> int:
        """A free slot: one not handed over, or the next one the assembler gives back."""
        if self._free:
            return self._free.pop()
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            word, _, value = line.decode().strip().partition(" ")
            if word == "free":
                return int(value)
        raise self._failed()

    def send_sample(self, index: int, sample: Any) -> None:
        """Hand ``sample`` of shard ``index`` over (waits for a free slot)."""
        import mmap

        import numpy as np

        from gkdata.store.format import GRASP_ARRAYS
        from gkdata.store.shard import record_attrs, sample_arrays

        arrays = sample_arrays(sample)
        specs: list[tuple] = []
        slot = -1
        images = {n: np.ascontiguousarray(a) for n, a in arrays.items() if n not in GRASP_ARRAYS}
        if self._fds and images:
            slot = self._slot()
            offsets, end = [], 0
            for a in images.values():
                offsets.append(end)
                end += -(-a.nbytes // 64) * 64
            m = self._maps[slot]
            if m is None or len(m) < end:  # first use, or a bigger sample than this slot held so far
                size = max(end, 2 * len(m) if m is not None else 0, 4096)
                if m is not None:
                    m.close()
                os.ftruncate(self._fds[slot], size)
                m = self._maps[slot] = mmap.mmap(self._fds[slot], size)
            for (name, a), off in zip(images.items(), offsets):
                np.frombuffer(m, np.uint8, a.nbytes, off)[:] = a.reshape(-1).view(np.uint8)
                specs.append((name, a.dtype.str, a.shape, off, a.nbytes))
        else:
            specs.extend((name, a.dtype.str, a.shape, None, a.tobytes()) for name, a in images.items())
        for name in GRASP_ARRAYS:
            if name in arrays:
                g = np.ascontiguousarray(np.asarray(arrays[name], np.float32).reshape(-1, 5))
                specs.append((name, g.dtype.str, g.shape, None, g.tobytes()))
        self._send(("sample", index, slot, record_attrs(sample), specs))

    def close_shard(self, index: int, results: list[dict[str, Any]]) -> None:
        """Shard ``index`` is read whole: the assembler records ``results`` and commits it."""
        self._send(("close", index, results))

    def finish(
        self,
        report: dict[str, Any],
        problems: list[Problem],
        backgrounds: list[Any],
        on_progress: Callable[[int], None],
    ) -> None:
        import pickle

        assert self._proc.stdin is not None and self._proc.stdout is not None
        try:
            pickle.dump(
                ("finish", report, [p.to_dict() for p in problems], backgrounds), self._proc.stdin, protocol=5
            )
            self._proc.stdin.close()
        except (BrokenPipeError, OSError):
            pass  # it died: reported below
        for line in self._proc.stdout:
            word, _, value = line.decode().strip().partition(" ")
            if word == "assembled":
                on_progress(int(value))
            elif word == "done":
                self._done = True
        code = self._proc.wait()
        if not self._done or code != 0:
            raise self._failed()

    def close(self) -> None:
        """Stop the process if it still runs and remove an unfinished file. A feeding driver
        that stops early (an exception, Ctrl-C) closes the pipe instead of killing: the process
        then commits the shards it was handed whole, drops the one in progress, and exits."""
        import subprocess

        if self._proc.poll() is None and self.feed and not self._done and self._proc.stdin is not None:
            try:
                self._proc.stdin.close()
                self._proc.wait(timeout=120)
            except (OSError, subprocess.TimeoutExpired):
                pass
        if self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()
        for f in (self._proc.stdin, self._proc.stdout):
            if f is not None and not f.closed:
                try:
                    f.close()
                except OSError:
                    pass
        for m in self._maps:
            if m is not None:
                m.close()
        for fd in self._fds:
            os.close(fd)
        self._maps, self._fds = [], []
        self._log.unlink(missing_ok=True)
        if not self._done:
            self.tmp.unlink(missing_ok=True)


# -- driver ----------------------------------------------------------------------------------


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


def _prepare_output(opts: IngestOptions, job: dict[str, Any]) -> tuple[Path, bool, Any]:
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
        shutil.rmtree(work)  # killed before the job was recorded: nothing to keep
    if work.exists():
        lock = _lock(work)
        if not opts.resume:
            raise IngestError(
                f"{work}: an interrupted ingest is here; use --resume to continue it, or remove the folder"
            )
        try:
            old = json.loads(job_file.read_text())
        except (OSError, ValueError):
            old = None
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


def _check_options(opts: IngestOptions) -> None:
    """IngestError for a worker count, shard size or codec that cannot run."""
    from gkdata.store import CODECS, StoreError, check_codec

    if opts.workers < 1:
        raise IngestError(f"--workers must be at least 1, got {opts.workers}")
    if opts.shard_size < 1:
        raise IngestError(f"shard size must be at least 1, got {opts.shard_size}")
    if opts.codec not in CODECS:
        raise IngestError(f"unknown codec {opts.codec!r}; expected one of {', '.join(CODECS)}")
    try:
        check_codec(opts.codec)
    except StoreError as exc:
        raise IngestError(str(exc)) from None


def _clean_job(work: Path, out: Path, shard_paths: list[Path]) -> list[str]:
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


def ingest(opts: IngestOptions, *, progress: Callable[[str, int, int], None] | None = None) -> dict[str, Any]:
    """Run an ingest; returns the report (schemas/ingest-report.schema.json).

    ``progress(stage, done, total)`` is called as samples are read (stage ``read``) and copied
    into the store (stage ``assemble``). Raises IngestError / StrictError.
    """
    from gkdata.store import open_store

    t0 = time.perf_counter()
    _check_options(opts)
    try:
        reader = make_reader(opts.fmt, opts.src, object_map=opts.object_map)
        refs, discovery_problems = reader.discover()
    except (FileNotFoundError, ValueError, OSError) as exc:
        raise IngestError(str(exc)) from None
    if not refs:
        raise IngestError(f"{opts.src}: no {opts.fmt} samples found")
    if opts.strict and discovery_problems:
        raise StrictError(discovery_problems[0])
    keys = [r.key for r in refs]
    job = opts.job(keys)
    check_output(opts)
    work, resumed, lock = _prepare_output(opts, job)
    out = Path(opts.out)
    if opts.resume and out.exists() and not work.exists():
        done_store = open_store(out)
        report = dict(
            done_store.ingest_report,
            note="already complete; nothing to do",
            problem_list=problem_records(done_store.problems, set(done_store.keys)),
        )
        done_store.close()
        return report

    shards = [refs[i : i + opts.shard_size] for i in range(0, len(refs), opts.shard_size)]
    shard_paths = [work / f"shard-{i:06d}{SUFFIX}" for i in range(len(shards))]
    damaged = _clean_job(work, out, shard_paths)
    done = {i for i, p in enumerate(shard_paths) if p.exists()}
    pending = [i for i in range(len(shards)) if i not in done]
    total = len(refs)
    count = sum(len(shards[i]) for i in done)
    if progress:
        progress("read", count, total)

    def tick() -> None:
        nonlocal count
        count += 1
        if progress:
            progress("read", count, total)

    ahead = None
    if len(shard_paths) >= ASSEMBLE_AHEAD_SHARDS and os.name == "posix":
        ahead = _AheadAssembler(
            out, work, len(shard_paths), opts.fmt, opts.codec, feed=opts.workers == 1 or len(pending) <= 1
        )
    try:
        report = _finish_job(
            opts,
            reader,
            shards,
            shard_paths,
            pending,
            done,
            work,
            out,
            lock,
            resumed,
            discovery_problems,
            total,
            tick,
            progress,
            ahead,
            t0,
        )
        if damaged:
            report["damaged_shards"] = damaged
        return report
    finally:
        if ahead is not None:
            ahead.close()


def _finish_job(
    opts: IngestOptions,
    reader: Any,
    shards: list[list[SampleRef]],
    shard_paths: list[Path],
    pending: list[int],
    done: set[int],
    work: Path,
    out: Path,
    lock: Any,
    resumed: bool,
    discovery_problems: list[Problem],
    total: int,
    tick: Callable[[], None],
    progress: Callable[[str, int, int], None] | None,
    ahead: _AheadAssembler | None,
    t0: float,
) -> dict[str, Any]:
    """Read the pending shards, then assemble (or let ``ahead`` finish) and rename the store."""
    from gkdata.store.shard import read_shard_results

    try:
        ran = _read_pending(opts, shards, pending, work, tick, ahead)
    except StrictError:
        if ahead is not None:
            ahead.close()
        shutil.rmtree(work, ignore_errors=True)
        raise
    results: list[dict[str, Any]] = []
    for i, p in enumerate(shard_paths):
        results.extend(ran[i] if i in ran else read_shard_results(p))
    problems = list(discovery_problems) + [Problem.from_dict(d) for r in results for d in r["problems"]]
    ok = [r for r in results if r["status"] == "ok"]
    backgrounds = _read_backgrounds(opts, reader, problems)
    report = _report(opts, reader, out, total, ok, problems, len(backgrounds), len(done) if resumed else 0)
    _assemble(opts, out, shard_paths, report, problems, backgrounds, len(ok), progress, ahead)
    trash = work.with_name(f"{work.name}.done-{os.getpid()}")
    os.replace(work, trash)  # one atomic step: a later --resume never sees a half-deleted job
    shutil.rmtree(trash, ignore_errors=True)
    if lock is not None:
        lock.close()
    report["bytes_out"] = out.stat().st_size
    report["seconds"] = round(time.perf_counter() - t0, 3)
    report["problem_list"] = problem_records(
        problems, {r["key"] for r in ok}
    )  # not in the store's copy of the report
    return report


def _read_pending(
    opts: IngestOptions,
    shards: list[list[SampleRef]],
    pending: list[int],
    work: Path,
    tick: Callable[[], None],
    ahead: _AheadAssembler | None,
) -> dict[int, list[dict[str, Any]]]:
    """Read the pending shards (fed to ``ahead``, in this process, or in worker processes);
    returns each one's per-sample results."""
    ran: dict[int, list[dict[str, Any]]] = {}
    if ahead is not None and ahead.feed:
        for i in pending:
            ran[i] = _run_shard(opts, i, shards[i], str(work), tick, sink=ahead)["results"]
    elif opts.workers == 1 or len(pending) <= 1:
        committer = _Committer()
        try:
            for i in pending:
                ran[i] = _run_shard(opts, i, shards[i], str(work), tick, committer)["results"]
            committer.drain()
        finally:
            committer.close()
    else:
        ran = _run_parallel(opts, shards, pending, work, tick)
    return ran


def _read_backgrounds(opts: IngestOptions, reader: Any, problems: list[Problem]) -> list[tuple[str, Any]]:
    """Cornell's background frames (a frame that cannot be read becomes one of ``problems``)."""
    backgrounds = []
    if opts.fmt == "cornell":
        for name, path in reader.background_refs():
            try:
                backgrounds.append((name, reader.read_background(path)))
            except SampleError as exc:
                problems.append(exc.problem)
    return backgrounds


def _report(
    opts: IngestOptions,
    reader: Any,
    out: Path,
    total: int,
    ok: list[dict[str, Any]],
    problems: list[Problem],
    backgrounds: int,
    resumed_shards: int,
) -> dict[str, Any]:
    """The ingest report as the store records it (bytes_out and seconds are filled in at the end)."""
    kinds = Counter(p.kind for p in problems)
    report: dict[str, Any] = {
        "format": opts.fmt,
        "source_path": str(Path(opts.src).resolve()),
        "output": str(out.resolve()),
        "codec": opts.codec,
        "workers": opts.workers,
        "found": total,
        "samples": len(ok),
        "skipped": total - len(ok),
        "grasps": sum(r["grasps"] for r in ok),
        "neg_grasps": sum(r["neg_grasps"] for r in ok),
        "dropped_grasps": sum(kinds[k] for k in DROP_KINDS),
        "backgrounds": backgrounds,
        "problems": len(problems),
        "errors": sum(1 for p in problems if p.severity == "error"),
        "warnings": sum(1 for p in problems if p.severity == "warning"),
        "problems_by_kind": dict(sorted(kinds.items())),
        "bytes_in": sum(r["bytes_in"] for r in ok),
        "bytes_out": 0,
        "resumed_shards": resumed_shards,
        "seconds": 0.0,
        "finished": _now(),
    }
    if getattr(reader, "object_ids", None) is not None:  # Cornell: z.txt, the --object-map, or none
        report["object_ids"] = reader.object_ids
    return report


def _assemble(
    opts: IngestOptions,
    out: Path,
    shard_paths: list[Path],
    report: dict[str, Any],
    problems: list[Problem],
    backgrounds: list[tuple[str, Any]],
    n_ok: int,
    progress: Callable[[str, int, int], None] | None,
    ahead: _AheadAssembler | None,
) -> None:
    """The store at ``out``: ``ahead`` finishes its file and we rename it, or the shards are
    merged here (:func:`gkdata.store.merge_shards`)."""
    from gkdata.store import merge_shards
    from gkdata.store.shard import fsync_path

    if ahead is not None:
        ahead.finish(
            report, problems, backgrounds, lambda n: progress("assemble", n, n_ok) if progress else None
        )
        os.replace(ahead.tmp, out)  # fsync'd by the assembler
        fsync_path(out.parent)
        return
    assembled = 0

    def on_sample() -> None:
        nonlocal assembled
        assembled += 1
        if progress:
            progress("assemble", assembled, n_ok)

    merge_shards(
        shard_paths,
        out,
        source=opts.fmt,
        codec=opts.codec,
        report=report,
        problems=problems,
        backgrounds=backgrounds,
        on_sample=on_sample,
    )


def _run_parallel(
    opts: IngestOptions,
    shards: list[list[SampleRef]],
    pending: list[int],
    work: Path,
    tick: Callable[[], None],
) -> dict[int, list[dict[str, Any]]]:
    """Read the pending shards in worker processes (each writes and commits its shards); returns
    each shard's per-sample results."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    ran: dict[int, list[dict[str, Any]]] = {}
    with ProcessPoolExecutor(
        max_workers=opts.workers, mp_context=ctx, initializer=_init_worker, initargs=(queue,)
    ) as pool:
        futures = {pool.submit(_run_shard, opts, i, shards[i], str(work)) for i in pending}
        try:
            while futures:
                finished, futures = wait(futures, timeout=0.1, return_when=FIRST_COMPLETED)
                while not queue.empty():
                    queue.get_nowait()
                    tick()
                for f in finished:
                    r = f.result()  # re-raises StrictError or a crash
                    ran[r["index"]] = r["results"]
        except BaseException:
            for f in futures:
                f.cancel()
            raise
        while not queue.empty():
            queue.get_nowait()
            tick()
    return ran


def options_dict(opts: IngestOptions) -> dict[str, Any]:
    return asdict(opts)
