"""The store assembler process of ``gkdata ingest`` (started by gkdata.ingest, not by users).

    python -m gkdata._assembler TMP WORK N_SHARDS SOURCE CODEC PARENT_PID

Copies ``WORK/shard-<i>.h5`` into the store file TMP as soon as it exists (a shard appears only
when committed), in shard order i = 0 .. N_SHARDS - 1, while the driver is still reading the next
ones: the store's second write then runs beside the reading instead of after it. When the driver
has read everything it pickles ``("finish", report, problem dicts, backgrounds)`` to our stdin;
we copy what is left, write the index and report, fsync TMP, print ``done`` and exit 0. We never
rename TMP: the driver does. If the driver dies (our parent changes, or stdin closes before the
finish message) we remove TMP and exit 3; on an error we remove TMP, print it on stderr, exit 1.
"""

from __future__ import annotations

import os
import pickle
import select
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    tmp, work, n, source, codec, parent = argv[0], Path(argv[1]), int(argv[2]), argv[3], argv[4], int(argv[5])
    from gkdata.sample import Problem
    from gkdata.store import ShardAssembler

    shards = [work / f"shard-{i:06d}.h5" for i in range(n)]
    asm = ShardAssembler(tmp, source=source, codec=codec)
    ok = False
    try:
        i, fin = 0, None
        stdin = sys.stdin.buffer
        while fin is None:
            while i < n and shards[i].exists():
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
        print(f"assembled {len(asm.keys)}", flush=True)
        while i < n:
            if not shards[i].exists():
                raise FileNotFoundError(f"{shards[i]}: shard missing at assembly")
            asm.add_shard(shards[i])
            i += 1
            print(f"assembled {len(asm.keys)}", flush=True)
        asm.finish(report=fin[1], problems=[Problem.from_dict(d) for d in fin[2]], backgrounds=fin[3])
        ok = True
        print("done", flush=True)
        return 0
    except Exception as exc:
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 1
    finally:
        if not ok:
            asm.abort()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
