"""CPU benchmark of the deformable DLA-34 against the plain one (issue 15's goal: ``dla34`` at most
1.5x the time of ``dla34-plain``): batch-1 forward at 512 px (AJD, 36 classes) and 256 px
(Cornell, 18), in inference mode, the two networks timed alternately in one process (so that a
shared CPU's load falls on both alike), median and minimum of N after warm-up; and the peak
memory of one forward, each network in a fresh subprocess (the process's peak resident set after
one forward minus the resident set with the model built and the input made, and the peak itself).

    .venv/bin/python benchmarks/bench_archs.py [--repeats 10] [--warmup 2] [--sizes 512 256]
                                               [--archs dla34 dla34-plain] [--threads N] [--json]
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gknet.models import ARCHS, build_model, count_parameters  # noqa: E402

CLASSES = {512: 36, 256: 18}


def _rss_mib() -> float:
    """Current resident set (Linux /proc), MiB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _peak_mib() -> float:
    """Peak resident set of this process image, MiB: VmHWM (ru_maxrss would carry the parent's peak
    across exec)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # pragma: no cover - not Linux


def memory_child(arch: str, size: int) -> dict[str, float]:
    """Run in a fresh process: the resident set with the model built and the input made, and the
    process's peak after one forward (the peak of building is below it for these networks)."""
    torch.manual_seed(0)
    model = build_model(arch, CLASSES.get(size, 36)).eval()
    x = torch.randn(1, 3, size, size)
    before = _rss_mib()
    with torch.inference_mode():
        model(x)
    peak = _peak_mib()
    return {"rss_before_mib": before, "peak_mib": peak, "forward_peak_mib": max(0.0, peak - before)}


def memory(arch: str, size: int, threads: int | None) -> dict[str, float]:
    cmd = [sys.executable, __file__, "--memory-child", arch, str(size)] + (
        ["--threads", str(threads)] if threads else []
    )
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def timings(archs: list[str], size: int, *, repeats: int, warmup: int) -> dict[str, dict[str, float]]:
    """Forward ms per arch, the archs alternating run by run."""
    torch.manual_seed(0)
    models = {a: build_model(a, CLASSES.get(size, 36)).eval() for a in archs}
    x = torch.randn(1, 3, size, size)
    ms: dict[str, list[float]] = {a: [] for a in archs}
    with torch.inference_mode():
        for i in range(warmup + repeats):
            for a in archs:
                t = time.perf_counter()
                models[a](x)
                if i >= warmup:
                    ms[a].append((time.perf_counter() - t) * 1e3)
    return {
        a: {
            "forward_ms": statistics.median(v),
            "forward_min_ms": min(v),
            "parameters": count_parameters(models[a]),
        }
        for a, v in ms.items()
    }


def _cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 256])
    ap.add_argument("--archs", nargs="+", default=["dla34", "dla34-plain"], choices=list(ARCHS))
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    ap.add_argument("--memory-child", nargs=2, metavar=("ARCH", "SIZE"), help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true", help="print one JSON document instead of Markdown")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.memory_child:
        print(json.dumps(memory_child(args.memory_child[0], int(args.memory_child[1]))))
        return
    rows = []
    for size in args.sizes:
        t = timings(args.archs, size, repeats=args.repeats, warmup=args.warmup)
        base = t[args.archs[-1]]["forward_ms"]
        for a in args.archs:
            row = {
                "arch": a,
                "size": size,
                "classes": CLASSES.get(size, 36),
                **t[a],
                "ratio": t[a]["forward_ms"] / base,
            }
            if not args.no_memory:
                row.update(memory(a, size, args.threads))
            rows.append(row)
    env = {
        "cpu": _cpu_model(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "repeats": args.repeats,
        "warmup": args.warmup,
        "ratio_to": args.archs[-1],
    }
    if args.json:
        print(json.dumps({"env": env, "rows": rows}, indent=1))
        return
    print(
        f"{env['cpu']}, {env['threads']} threads, torch {env['torch']}, batch 1, inference mode, "
        f"median (min) of {args.repeats} after {args.warmup} warm-up, archs alternating\n"
    )
    print(
        f"| arch | input | classes | parameters | forward ms (min) | x {env['ratio_to']} | forward peak MiB | peak RSS MiB |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        mem = f"{r['forward_peak_mib']:.0f} | {r['peak_mib']:.0f}" if "peak_mib" in r else "- | -"
        print(
            f"| {r['arch']} | {r['size']} | {r['classes']} | {r['parameters'] / 1e6:.2f}M | {r['forward_ms']:.1f} "
            f"({r['forward_min_ms']:.1f}) | {r['ratio']:.2f} | {mem} |"
        )


if __name__ == "__main__":
    main()
