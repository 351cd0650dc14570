"""Ground-truth rendering benchmark: vectorised `render_targets` against the straightforward
per-grasp loop (`render_targets_loop`, CenterNet-style drawing), on AJD-sized inputs: 512 px input,
stride 4 (128 x 128 maps), 36 classes, ~100 grasps per image. Both produce identical targets
(checked here and in tests/test_render.py).

Timing: the two routes are interleaved round by round (``benchtime.interleaved``), each round all
``--images`` scenes, after one warm-up round; min / median / max ms per image over ``--rounds``
rounds, and the speed-up as the ratio of the medians plus the spread of the per-round ratios.

    .venv/bin/python benchmarks/bench_render.py [--images 200] [--grasps 100] [--rounds 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchtime import interleaved, load_average, round_ratios, spread  # noqa: E402

from gkdata.render import RenderSettings, render_targets, render_targets_loop  # noqa: E402


def scene(rng: np.random.Generator, n: int) -> np.ndarray:
    g = np.empty((n, 5), np.float32)
    g[:, 0] = rng.uniform(96, 416, n)
    g[:, 1] = rng.uniform(96, 416, n)
    g[:, 2] = rng.uniform(20, 90, n)
    g[:, 3] = rng.uniform(8, 40, n)
    g[:, 4] = rng.uniform(-np.pi / 2, np.pi / 2, n)
    return g


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=200)
    ap.add_argument("--grasps", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=5, help="interleaved timed rounds (default 5)")
    ap.add_argument("--json", action="store_true", help="print one JSON document instead of Markdown")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    scenes = [scene(rng, args.grasps) for _ in range(args.images)]
    load_before = load_average()
    rows = []
    for radius in ("corrected", "legacy", "fixed:4"):
        s = RenderSettings((512, 512), 36, 4, radius)
        for g in scenes[:20]:
            a, b = render_targets(g, s), render_targets_loop(g, s)
            assert all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("lm", "rm", "ct", "kept"))
        kept = [render_targets(g, s).num_kept for g in scenes]
        times = interleaved(
            {
                "vectorised": lambda s=s: [render_targets(g, s) for g in scenes],
                "loop": lambda s=s: [render_targets_loop(g, s) for g in scenes],
            },
            rounds=args.rounds,
            warmup=1,
        )
        per_image = {k: [t / len(scenes) for t in v] for k, v in times.items()}
        rows.append(
            {
                "radius": radius,
                "ms_per_image": {k: spread(v) for k, v in per_image.items()},
                "speedup_of_medians": spread(per_image["loop"])["median"]
                / spread(per_image["vectorised"])["median"],
                "speedup_per_round": round_ratios(per_image["loop"], per_image["vectorised"]),
                "kept_per_image": float(np.mean(kept)),
            }
        )
    load = [round(load_before, 2), round(load_average(), 2)]
    if args.json:
        print(
            json.dumps(
                {"cores": os.cpu_count(), "load_average": load, "rounds": args.rounds, "rows": rows}, indent=1
            )
        )
        return
    print(
        f"{args.images} scenes of {args.grasps} grasps, {args.rounds} interleaved rounds; 1-minute load average "
        f"{load[0]} before, {load[1]} after; ms per image median (min-max)\n"
    )
    print(
        "| radius | vectorised ms / image | loop ms / image | speed-up (medians) | per-round speed-up min-max | kept grasps / image |"
    )
    print("|---|---|---|---|---|---|")
    for r in rows:
        v, lp, pr = r["ms_per_image"]["vectorised"], r["ms_per_image"]["loop"], r["speedup_per_round"]
        print(
            f"| {r['radius']} | {v['median']:.2f} ({v['min']:.2f}-{v['max']:.2f}) | {lp['median']:.2f} "
            f"({lp['min']:.2f}-{lp['max']:.2f}) | {r['speedup_of_medians']:.1f}x | {pr['min']:.1f}-{pr['max']:.1f}x | "
            f"{r['kept_per_image']:.1f} |"
        )


if __name__ == "__main__":
    main()
