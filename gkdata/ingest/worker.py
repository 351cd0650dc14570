"""The reading side of an ingest: one shard's samples read (and, without the assembler process,
written to its shard file and committed), in this process or in a worker process."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

from gkdata.ingest.options import IngestOptions, StrictError
from gkdata.readers import SampleError, SampleRef, make_reader
from gkdata.sample import Problem
from gkdata.store.shard import SUFFIX

__all__ = ["ShardCommitter", "init_worker", "run_shard"]

_progress_queue: Any = None


def init_worker(queue: Any) -> None:
    """A worker process's start: remember the queue its progress ticks go to."""
    global _progress_queue
    _progress_queue = queue


class ShardCommitter:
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


def run_shard(
    opts: IngestOptions,
    index: int,
    refs: list[SampleRef],
    workdir: str,
    tick: Callable[[], None] | None = None,
    committer: ShardCommitter | None = None,
    sink: Any = None,
) -> dict[str, Any]:
    """Read ``refs`` as shard ``index``; returns the shard's summary. The samples go to ``sink``
    (the assembler process, the driver's ``_AheadAssembler``, which writes and commits the
    shard) when given; else this process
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
