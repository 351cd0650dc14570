"""Ground-truth rendering benchmark: vectorised `render_targets` against the straightforward
per-grasp loop (`render_targets_loop`, CenterNet-style drawing), on AJD-sized inputs: 512 px input,
stride 4 (128 x 128 maps), 36 classes, ~100 grasps per image. Both produce identical targets
(checked here and in tests/test_render.py).

    .venv/bin/python benchmarks/bench_render.py [--images 200] [--grasps 100]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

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
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    scenes = [scene(rng, args.grasps) for _ in range(args.images)]
    print("| radius | vectorised ms / image | loop ms / image | speed-up | kept grasps / image |")
    print("|---|---|---|---|---|")
    for radius in ("corrected", "legacy", "fixed:4"):
        s = RenderSettings((512, 512), 36, 4, radius)
        a = render_targets(scenes[0], s)
        b = render_targets_loop(scenes[0], s)
        assert np.array_equal(a.lm, b.lm) and np.array_equal(a.kept, b.kept)
        times = {}
        for name, fn in (("vec", render_targets), ("loop", render_targets_loop)):
            t = time.perf_counter()
            kept = [fn(g, s).num_kept for g in scenes]
            times[name] = (time.perf_counter() - t) / len(scenes) * 1e3
        print(
            f"| {radius} | {times['vec']:.2f} | {times['loop']:.2f} | {times['loop'] / times['vec']:.1f}x | {np.mean(kept):.1f} |"
        )


if __name__ == "__main__":
    main()
