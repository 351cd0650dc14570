"""Support-plane fit (``gknet pick --approach table``): every pixel against the default grid.

    .venv/bin/python benchmarks/bench_support.py [--size 1024] [--rounds 7] [--warmup 1] [--json]

The scene: a ``size`` x ``size`` z-depth image of a table tilted 15 degrees about the image's
x axis, 0.8 m from a pinhole camera (f = ``size`` px, principal point at the centre) whose exact
depth is computed here per pixel (``z = d0 / (n . ray)``), with three boxes standing on it (20 %
of the image), 0.3 mm Gaussian noise, 5 % wild outliers (0.3-2 m) and 5 % holes (NaN), from a
seeded generator.

Two routes of :func:`gknet.pick.support.fit_support_plane` (``model="inverse_depth"``, its
defaults otherwise): ``every pixel`` (``fit_points = size * size``: what the fit did before it took
a grid) and ``grid`` (the default ``fit_points`` = :data:`gknet.pick.support.FIT_POINTS`: every
``s``-th row and column). The routes are interleaved round by round (as ``benchtime.interleaved``
does) after ``--warmup`` untimed rounds; min / median / max over ``--rounds`` rounds of the wall
time and of the process's CPU time (``time.process_time``, all threads: on a shared, loaded machine
the wall time measures the load as much as the code). Accuracy: the largest |fitted plane depth -
true table depth| over the table's pixels (not under a box, not an outlier), mm.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchtime import load_average, round_ratios, spread, spread_text  # noqa: E402

from gknet.pick.support import FIT_POINTS, fit_support_plane  # noqa: E402


def tilted_table(size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth float32 with objects, noise, outliers and holes; the exact table depth float64; the
    table mask (pixels not under a box)), all (size, size)."""
    rng = np.random.default_rng(seed)
    f = float(size)
    c = (size - 1) / 2
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    tilt = math.radians(15)
    normal = np.array([0.0, math.sin(tilt), math.cos(tilt)])  # the table's normal, camera frame
    d0 = 0.8 * normal[2]  # the plane n . X = d0 passes through (0, 0, 0.8)
    table = d0 / (normal[0] * (u - c) / f + normal[1] * (v - c) / f + normal[2])
    depth = table.copy()
    on_table = np.ones((size, size), bool)
    for y0, x0, side, height in ((0.15, 0.2, 0.25, 0.06), (0.55, 0.5, 0.3, 0.1), (0.2, 0.65, 0.2, 0.04)):
        ys = slice(int(y0 * size), int((y0 + side) * size))
        xs = slice(int(x0 * size), int((x0 + side) * size))
        depth[ys, xs] -= height
        on_table[ys, xs] = False
    depth += rng.normal(0, 0.0003, depth.shape)
    out = rng.random(depth.shape) < 0.05
    depth[out] = rng.uniform(0.3, 2.0, int(out.sum()))
    depth[rng.random(depth.shape) < 0.05] = np.nan
    return depth.astype(np.float32), table, on_table & ~out


def interleaved_wall_and_cpu(
    routes: dict[str, Callable[[], object]], *, rounds: int, warmup: int
) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """({name: wall ms per round}, {name: CPU ms per round}), routes interleaved round by round."""
    wall: dict[str, list[float]] = {name: [] for name in routes}
    cpu: dict[str, list[float]] = {name: [] for name in routes}
    for r in range(warmup + rounds):
        for name, fn in routes.items():
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            if r >= warmup:
                wall[name].append((time.perf_counter() - t0) * 1e3)
                cpu[name].append((time.process_time() - c0) * 1e3)
    return wall, cpu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=1024, help="image side in pixels (default 1024: 1 MP)")
    ap.add_argument("--rounds", type=int, default=7, help="interleaved timed rounds (default 7)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed rounds before them (default 1)")
    ap.add_argument("--json", action="store_true", help="print one JSON document instead of Markdown")
    args = ap.parse_args(argv)
    depth, table, on_table = tilted_table(args.size)
    pixels = args.size * args.size
    routes = {
        "every pixel": lambda: fit_support_plane(depth, fit_points=pixels),
        "grid": lambda: fit_support_plane(depth),
    }
    step = max(1, math.ceil(math.sqrt(pixels / FIT_POINTS)))
    fitted = {name: fn() for name, fn in routes.items()}
    error_mm = {
        name: float(np.nanmax(np.abs(p.depth_map(depth.shape) - table)[on_table]) * 1e3)
        for name, p in fitted.items()
    }
    times, cpu = interleaved_wall_and_cpu(routes, rounds=args.rounds, warmup=args.warmup)
    doc = {
        "image": f"{args.size}x{args.size}",
        "grid": {"step": step, "pixels": len(range(0, args.size, step)) ** 2, "fit_points": FIT_POINTS},
        "wall_ms": {name: spread(t) for name, t in times.items()},
        "cpu_ms": {name: spread(t) for name, t in cpu.items()},
        "speedup_wall": round_ratios(times["every pixel"], times["grid"]),
        "speedup_cpu": round_ratios(cpu["every pixel"], cpu["grid"]),
        "max_table_error_mm": error_mm,
        "inlier_share": {name: p.inlier_share for name, p in fitted.items()},
        "load_average": load_average(),
    }
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    print(
        f"fit_support_plane, {doc['image']} tilted table (grid: every {step}th row and column, "
        f"{doc['grid']['pixels']} pixels); {args.rounds} interleaved rounds, load {doc['load_average']:.1f}\n"
    )
    print(
        "| route | wall ms min / median / max | CPU ms min / median / max | max table error mm | inlier share |"
    )
    print("|---|---|---|---|---|")
    for name, t in times.items():
        print(
            f"| {name} | {spread_text(t)} | {spread_text(cpu[name])} | {error_mm[name]:.3f} "
            f"| {fitted[name].inlier_share:.3f} |"
        )
    for what in ("wall", "cpu"):
        r = doc[f"speedup_{what}"]
        print(
            f"\ngrid against every pixel ({what}): {r['best']:.1f}x best against best, "
            f"per round {r['min']:.1f}-{r['max']:.1f}x"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
