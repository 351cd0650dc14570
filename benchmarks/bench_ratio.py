"""Union-to-mask ratio benchmark: our per-rectangle rasterised coverage ratio
(``gkdata.curation.coverage_ratio``: each rectangle filled on its own with ``cv2.fillConvexPoly`` at
1/16 px, OR-ed, counted against the mask in the object's bounding box) against the shapely route
(``unary_union`` of the rectangles intersected with the mask's pixel boxes:
``gkdata.curation.coverage_ratio_exact``), on the same images.

Images: the real Jacquard samples of ``../shared/data`` (or ``$GKDATA_SAMPLES``) when present, and
synthetic Jacquard images made by ``gkdata.synth`` at 1024 px (Jacquard's size; about 70 grasps
each, mostly repeated jaw sizes as in the real files). Reports the time per image of each route,
the speed-up, and the largest disagreement between the two.

    .venv/bin/python benchmarks/bench_ratio.py [--synth 40] [--repeat 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gkdata.curation import coverage_ratio, coverage_ratio_exact  # noqa: E402


def real_images() -> list[tuple[np.ndarray, np.ndarray]]:
    root = (
        Path(os.environ.get("GKDATA_SAMPLES", Path(__file__).resolve().parents[2] / "shared" / "data"))
        / "jacquard"
    )
    if not root.is_dir():
        return []
    from gkdata.readers import make_reader

    reader = make_reader("jacquard", str(root))
    refs, _ = reader.discover()
    return [(s.grasps, s.mask) for s in (reader.read(r) for r in refs)]


def synth_images(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.store import open_store
    from gkdata.synth import SynthOptions, synth_dataset

    with tempfile.TemporaryDirectory() as d:
        synth_dataset(SynthOptions("jacquard", n, f"{d}/src", seed=3, size=1024))
        ingest(IngestOptions("jacquard", f"{d}/src", f"{d}/j.h5"))
        s = open_store(f"{d}/j.h5")
        out = [(x.grasps, x.mask) for x in s if x.grasps is not None and len(x.grasps) and x.mask.any()]
        s.close()
    return out


def time_route(fn, images, repeat: int) -> tuple[float, list[float]]:
    best = float("inf")
    values: list[float] = []
    for _ in range(repeat):
        t = time.perf_counter()
        values = [fn(g, m) for g, m in images]
        best = min(best, time.perf_counter() - t)
    return best / len(images), values


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--synth", type=int, default=40, help="synthetic 1024 px images (default 40)")
    ap.add_argument("--repeat", type=int, default=3, help="repeats; the best is reported (default 3)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    args = ap.parse_args()

    sets = {
        "real Jacquard (shared/data)": real_images(),
        "synthetic Jacquard 1024 px": synth_images(args.synth),
    }
    rows = []
    for name, images in sets.items():
        if not images:
            continue
        t_ours, ours = time_route(coverage_ratio, images, args.repeat)
        t_shp, exact = time_route(coverage_ratio_exact, images, args.repeat)
        rows.append(
            {
                "images": name,
                "n": len(images),
                "grasps_mean": float(np.mean([len(g) for g, _ in images])),
                "ours_ms": 1e3 * t_ours,
                "shapely_ms": 1e3 * t_shp,
                "speedup": t_shp / t_ours,
                "max_abs_diff": float(np.max(np.abs(np.subtract(ours, exact)))),
            }
        )
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    if args.json:
        print(json.dumps({"machine": machine, "rows": rows}, indent=1))
        return
    print(f"machine: {machine}\n")
    print(
        "| images | n | grasps/image | ours ms/image | shapely unary_union ms/image | speed-up | max abs ratio diff |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['images']} | {r['n']} | {r['grasps_mean']:.0f} | {r['ours_ms']:.2f} | {r['shapely_ms']:.2f} | "
            f"{r['speedup']:.1f}x | {r['max_abs_diff']:.4f} |"
        )


if __name__ == "__main__":
    main()
