"""Ingest a dataset tree into a store: discover -> read -> shards -> store.

The pipeline step between :mod:`gkdata.readers` and :mod:`gkdata.store`: it sits beside the
readers, not inside the store package, so that the store never imports a reader.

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

The steps the driver calls are looked up in this module by name, so that a test can swap one
(``run_shard``, ``_AheadAssembler``, ``FEED_SLOTS``: patch ``gkdata.ingest.driver``)."""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import stat
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from gkdata.ingest.job import check_output, clean_job, prepare_output
from gkdata.ingest.options import (
    DROP_KINDS,
    IngestError,
    IngestOptions,
    StrictError,
    now_utc,
    problem_records,
)
from gkdata.ingest.worker import ShardCommitter, init_worker, run_shard
from gkdata.readers import SampleError, SampleRef, make_reader
from gkdata.sample import Problem
from gkdata.store.shard import SUFFIX

__all__ = ["ingest", "ASSEMBLE_AHEAD_SHARDS", "FEED_SLOTS"]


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


def _claim_tmp(path: Path) -> Path:
    """``path`` created empty and exclusively (``O_EXCL | O_NOFOLLOW``) for the assembler to write:
    a link planted at this guessable name is refused (IngestError), never written through; a
    regular file of ours left by a killed run with the same pid is replaced."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    for _ in range(2):
        try:
            os.close(os.open(path, flags, 0o644))
            return path
        except FileExistsError:
            st = os.lstat(path)
            if not stat.S_ISREG(st.st_mode) or st.st_nlink > 1:
                raise IngestError(
                    f"{path}: is not a file an ingest writes (a link or a device); remove it"
                ) from None
            path.unlink()
    raise IngestError(f"{path}: could not be created")  # pragma: no cover - a race lost twice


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

        self.tmp = _claim_tmp(out.with_name(f"{out.name}.tmp-{os.getpid()}"))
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


def _discover(opts: IngestOptions) -> tuple[Any, list[SampleRef], list[Problem]]:
    """The reader, its sample references and the problems found while listing the source;
    IngestError for a source that cannot be listed or holds no sample (StrictError: a problem
    under ``strict``)."""
    try:
        reader = make_reader(opts.fmt, opts.src, object_map=opts.object_map)
        refs, discovery_problems = reader.discover()
    except (FileNotFoundError, ValueError, OSError) as exc:
        raise IngestError(str(exc)) from None
    if not refs:
        raise IngestError(f"{opts.src}: no {opts.fmt} samples found")
    if opts.strict and discovery_problems:
        raise StrictError(discovery_problems[0])
    return reader, refs, discovery_problems


def ingest(opts: IngestOptions, *, progress: Callable[[str, int, int], None] | None = None) -> dict[str, Any]:
    """Run an ingest; returns the report (schemas/ingest-report.schema.json).

    ``progress(stage, done, total)`` is called as samples are read (stage ``read``) and copied
    into the store (stage ``assemble``). Raises IngestError / StrictError.
    """
    from gkdata.store import open_store

    t0 = time.perf_counter()
    _check_options(opts)
    reader, refs, discovery_problems = _discover(opts)
    keys = [r.key for r in refs]
    job = opts.job(keys)
    check_output(opts)
    stale: list[str] = []  # what an interrupted ingest left and this run removed
    work, resumed, lock = prepare_output(opts, job, notes=stale)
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
    damaged = clean_job(work, out, shard_paths)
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
        if stale:
            report["note"] = "; ".join(stale)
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
            ran[i] = run_shard(opts, i, shards[i], str(work), tick, sink=ahead)["results"]
    elif opts.workers == 1 or len(pending) <= 1:
        committer = ShardCommitter()
        try:
            for i in pending:
                ran[i] = run_shard(opts, i, shards[i], str(work), tick, committer)["results"]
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
        "finished": now_utc(),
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
        max_workers=opts.workers, mp_context=ctx, initializer=init_worker, initargs=(queue,)
    ) as pool:
        futures = {pool.submit(run_shard, opts, i, shards[i], str(work)) for i in pending}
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
