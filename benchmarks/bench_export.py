"""Export benchmark: ``gkdata export`` throughput against ``gkdata ingest`` throughput of the same
data (images per second), per format, in one run.

Data: the real Jacquard samples (10 images, 1024 px) hard-linked under new object ids to
``--copies`` images, and the real Cornell frames (15, depth TIFF where present) hard-linked to
``--copies`` frames; read from $GKDATA_SAMPLES or ../shared/data. Each round, in the same order:
ingest the folder (one reading process, the default), then export the store it wrote with one
writing thread (the plain loop: read a sample, encode and write its files, next) and with the
default two (this thread reads and decodes the next sample while two encode and write). The
median over rounds is reported, with the machine's load average at the start.

    .venv/bin/python benchmarks/bench_export.py [--copies 40] [--rounds 3] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_ingest import replicate_cornell, replicate_jacquard, samples_root  # noqa: E402

from gkdata.export import ExportOptions, export  # noqa: E402
from gkdata.ingest import IngestOptions, ingest  # noqa: E402
from gkdata.sysinfo import cpu_name  # noqa: E402

CASES = (("jacquard", "jacquard"), ("jacquard", "gknet-coco"), ("cornell", "cornell"))


def _timed(fn) -> float:  # noqa: ANN001
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def run(copies: int, rounds: int, load: float) -> dict:
    root = samples_root()
    with tempfile.TemporaryDirectory(prefix="bench-export-") as tmp:
        tmp = Path(tmp)
        replicate_jacquard(root / "jacquard", tmp / "jacquard", copies)
        replicate_cornell(root / "cornell", tmp / "cornell", copies, pcd=False)
        times: dict[str, list[float]] = {}
        for _ in range(rounds):
            for fmt in ("jacquard", "cornell"):
                store = tmp / f"{fmt}.h5"
                store.unlink(missing_ok=True)
                times.setdefault(f"ingest {fmt}", []).append(
                    _timed(lambda: ingest(IngestOptions(fmt, str(tmp / fmt), str(store))))  # noqa: B023
                )
            for src, fmt in CASES:
                for workers in (1, 2):
                    out = tmp / f"out-{fmt}-{workers}"
                    shutil.rmtree(out, ignore_errors=True)
                    opts = ExportOptions(str(tmp / f"{src}.h5"), str(out), fmt, workers=workers)
                    times.setdefault(f"export {fmt} w{workers}", []).append(_timed(lambda: export(opts)))  # noqa: B023
        return {
            "copies": copies,
            "rounds": rounds,
            "machine": f"{cpu_name()}, {os.cpu_count()} cores",
            "load_at_start": round(load, 2),
            "images_per_second": {k: round(copies / statistics.median(v), 2) for k, v in times.items()},
            "seconds": {k: [round(x, 3) for x in v] for k, v in times.items()},
        }


def table(res: dict) -> str:
    ips = res["images_per_second"]
    rows = [
        "| data | ingest (images/s) | export, 1 thread | export, 2 threads (default) | export / ingest |",
        "|---|---|---|---|---|",
    ]
    for src, fmt in CASES:
        ing = ips[f"ingest {src}"]
        w1, w2 = ips[f"export {fmt} w1"], ips[f"export {fmt} w2"]
        rows.append(f"| {src} store -> {fmt} | {ing:.1f} | {w1:.1f} | {w2:.1f} | {w2 / ing:.2f}x |")
    return "\n".join(rows)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--copies", type=int, default=40, help="images per dataset (default 40)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds; the median is reported (default 3)")
    ap.add_argument("--json", default=None, help="also write the results to this file")
    args = ap.parse_args()
    load = os.getloadavg()[0]
    res = run(args.copies, args.rounds, load)
    print(
        f"{res['machine']}; load average {load:.2f} at the start; {args.copies} images, {args.rounds} rounds"
    )
    print(table(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
