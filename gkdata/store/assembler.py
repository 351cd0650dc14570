"""The store assembler process of ``gkdata ingest`` (started by gkdata.ingest, not by users).

    python -m gkdata.store.assembler TMP WORK N_SHARDS SOURCE CODEC PARENT_PID [FEED]

Builds the store file TMP from the job's shards ``WORK/shard-<i>.shard`` (gkdata.store.shard), in shard
order i = 0 .. N_SHARDS - 1, while the driver is still reading: the store's writing runs beside
the reading instead of after it. We never rename TMP: the driver does.

Without FEED (``--workers 2`` and more) the worker processes write the shards; we store each one
as soon as it exists (a shard appears only when committed).

With FEED (one reading process) the driver sends us every sample it reads and we do all the
writing: compress it, append it to its shard file, store it in TMP, and publish (fsync + rename)
each shard when the driver closes it. The reading process then never compresses nor calls h5py,
which slowed its reading by a GIL shared with the writing thread (BENCHMARKS.md). FEED is
``memfd:A,B,...``, the descriptors of shared-memory slots that hold a sample's image arrays (the
driver fills a free slot, sends its place, and we answer ``free K`` on stdout once the arrays are
compressed), or ``inline``: arrays travel in the message. Messages on stdin, pickled:

    ("sample", shard, slot, attrs, [(name, dtype, shape, offset, nbytes) | (name, dtype, shape, None, bytes)])
    ("close", shard, results)            the shard's per-sample results; publish it
    ("finish", report, problem dicts, backgrounds)

On finish we store what is left (committed shards of an earlier run past the last one read), write
the index and report, fsync TMP, print ``done`` and exit 0. If the driver dies (our parent changes,
or stdin closes before the finish message) we remove TMP and the shard being written and exit 3;
on an error we remove them, print it on stderr and exit 1.
"""

from __future__ import annotations

import mmap
import os
import pickle
import select
import signal
import sys
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any


def main(argv: list[str]) -> int:
    tmp, work, n, source, codec, parent = argv[0], Path(argv[1]), int(argv[2]), argv[3], argv[4], int(argv[5])
    feed = argv[6] if len(argv) > 6 else None
    # Ctrl-C reaches the whole process group: the driver decides when we stop (it closes our
    # stdin: we commit the shards handed over whole; or it kills us)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from gkdata.store.shard import SUFFIX
    from gkdata.store.writing import ShardAssembler

    shards = [work / f"shard-{i:06d}{SUFFIX}" for i in range(n)]
    asm = ShardAssembler(tmp, source=source, codec=codec)
    ok = False
    try:
        if feed is None:
            code = _polled(asm, shards, parent)
        else:
            code = _fed(asm, shards, codec, feed)
        ok = code == 0
        return code
    except Exception as exc:
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 1
    finally:
        if not ok:
            asm.abort()


def _store_shards(asm: Any, shards: list[Path], i: int, end: int, report: bool = False) -> int:
    """Store committed shards i .. end - 1 from their files, in order (each must exist); returns end."""
    while i < end:
        if not shards[i].exists():
            raise FileNotFoundError(f"{shards[i]}: shard missing at assembly")
        asm.add_shard(shards[i])
        i += 1
        if report:
            print(f"assembled {len(asm.keys)}", flush=True)
    return i


def _finish(asm: Any, shards: list[Path], i: int, fin: tuple) -> int:
    from gkdata.sample import Problem

    print(f"assembled {len(asm.keys)}", flush=True)
    _store_shards(asm, shards, i, len(shards), report=True)
    asm.finish(report=fin[1], problems=[Problem.from_dict(d) for d in fin[2]], backgrounds=fin[3])
    print("done", flush=True)
    return 0


def _polled(asm: Any, shards: list[Path], parent: int) -> int:
    i, fin = 0, None
    stdin = sys.stdin.buffer
    while fin is None:
        while i < len(shards) and shards[i].exists():
            asm.add_shard(shards[i])
            i += 1
        if os.getppid() != parent:
            return 3  # orphaned by a killed driver; its --resume assembles again
        ready, _, _ = select.select([stdin], [], [], 0.05)
        if ready:
            try:
                fin = pickle.load(stdin)
            except EOFError:
                return 3  # the driver is gone
            if fin[0] != "finish":
                return 3
    return _finish(asm, shards, i, fin)


class _Slots:
    """Our side of the driver's shared-memory slots (mapped lazily, remapped when they grow)."""

    def __init__(self, fds: list[int]):
        self.fds = fds
        self.maps: list[mmap.mmap | None] = [None] * len(fds)

    def view(self, k: int, end: int) -> memoryview:
        m = self.maps[k]
        if m is None or len(m) < end:
            if m is not None:
                m.close()
            size = os.fstat(self.fds[k]).st_size
            if size < end:
                raise ValueError(f"slot {k}: {size} bytes, a sample needs {end}")
            m = self.maps[k] = mmap.mmap(self.fds[k], size, access=mmap.ACCESS_READ)
        return memoryview(m)


def _commit(writer: Any, asm: Any) -> None:
    """Publish a closed shard (fsync + rename), then start the store's writeback: without it the
    final fsync wrote the whole store at the end (0.11 s of a 3.2 s Cornell run, measured)."""
    writer.publish()
    asm.start_writeback()


def _fed(asm: Any, shards: list[Path], codec: str, feed: str) -> int:
    import numpy as np

    from gkdata.store.shard import Record, ShardWriter, prepare_arrays

    slots = _Slots([int(x) for x in feed[len("memfd:") :].split(",")]) if feed.startswith("memfd:") else None
    stdin, out = sys.stdin.buffer, sys.stdout
    publisher = ThreadPoolExecutor(max_workers=1, thread_name_prefix="gkdata-commit")
    publishing: list[Future[None]] = []
    writer: ShardWriter | None = None
    keys: list[str] = []
    i = 0  # shards below i are in the store

    def start(index: int) -> ShardWriter:
        nonlocal i, keys
        i = _store_shards(asm, shards, i, index)  # committed by an earlier run
        keys = []
        return ShardWriter(shards[index], codec=codec)

    try:
        while True:
            try:
                msg = pickle.load(stdin)
            except EOFError:
                return 3  # the driver is gone; its --resume starts again from the committed shards
            if msg[0] == "sample":
                _, index, slot, attrs, specs = msg
                if writer is None:
                    writer = start(index)
                arrays, view = {}, None
                if slot >= 0:  # map the slot once per sample, as far as its last array ends
                    assert slots is not None
                    view = slots.view(slot, max(off + n for _, _, _, off, n in specs if off is not None))
                for name, dtype, shape, offset, data in specs:
                    if offset is None:  # inline: data is the bytes
                        arrays[name] = np.frombuffer(data, np.dtype(dtype)).reshape(shape)
                    else:  # in the slot: data is the byte count
                        assert view is not None
                        arrays[name] = np.frombuffer(view[offset : offset + data], np.dtype(dtype)).reshape(
                            shape
                        )
                rec = Record(attrs["key"], attrs, prepare_arrays(arrays, codec))
                arrays.clear()
                view = None  # the slot's memory is no longer used: the driver may fill it again
                if slot >= 0:
                    out.write(f"free {slot}\n")
                    out.flush()
                writer.write_record(rec)
                asm.add_record(rec)
                keys.append(rec.key)
            elif msg[0] == "close":
                _, index, results = msg
                if writer is None:  # no sample of this shard could be read
                    writer = start(index)
                listed = [r["key"] for r in results if r["status"] == "ok"]
                if listed != keys:
                    raise ValueError(
                        f"shard {index}: results list {len(listed)} samples, {len(keys)} were sent"
                    )
                writer.close(results)
                for f in [f for f in publishing if f.done()]:
                    f.result()  # a failed publish (a full disk) stops the ingest here
                    publishing.remove(f)
                publishing.append(publisher.submit(_commit, writer, asm))
                writer, i = None, index + 1
            elif msg[0] == "finish":
                for f in publishing:
                    f.result()
                return _finish(asm, shards, i, msg)
            else:
                raise ValueError(f"unknown message {msg[0]!r}")
    finally:
        publisher.shutdown(wait=True)
        if writer is not None:
            writer.abort()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
