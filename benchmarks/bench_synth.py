"""Synthetic dataset generation speed (``gkdata synth``), side by side in one run.

Rows (all on the same machine, one after the other):
- Jacquard at 512 px, ``--compression format`` (deflated PNG, LZW TIFF, as the real files) and
  ``--compression none`` (stored PNG, raw TIFF), with 1 and 2 workers: wall time per image of
  the whole ``synth_dataset`` call (process start-up included), and MB written per image.
- The encoder floor: only writing the same images' files again (the same arrays, the same
  OpenCV encoders and parameters, the grasp text): what any generator of these formats pays.
  "Generation" = total - floor is our own per-image work (scene, shading, grasps, noise).
- Cornell (640 x 480, PCD v0.7 ASCII point cloud of ~300k rows per frame), 1 and 2 workers; and
  the point-cloud text on its own: ``gkdata.synth.format_rows`` (array arithmetic) against
  Python's %-formatting of the same rows (the naive route, what this module used before).

Each row is the best of ``--repeat`` runs. Files go under ``--dir`` (default: a temporary
folder; pass a tmpfs such as /dev/shm to take the disk out of the numbers).

    .venv/bin/python benchmarks/bench_synth.py [--n 240] [--cornell 24] [--dir DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gkdata.synth import SynthOptions, format_rows, synth_dataset  # noqa: E402
from gkdata.sysinfo import cpu_name  # noqa: E402


def tree_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def run(opts: SynthOptions, workers: int, repeat: int) -> tuple[float, int]:
    """Best wall time of ``repeat`` runs (this VM's timings wander by 20-50 % between runs)."""
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        synth_dataset(opts, workers=workers)
        best = min(best, time.perf_counter() - t)
        size = tree_bytes(Path(opts.out))
        shutil.rmtree(opts.out)
    return best, size


def encoder_floor(base: Path, n: int, size: int, compression: str) -> float:
    """Seconds per image to write the files of ``n`` generated images again, nothing else."""
    from gkdata.synth import files as synth

    src = base / f"floor-src-{compression}"
    m = synth_dataset(
        SynthOptions("jacquard", n, str(src), seed=1, size=size, compression=compression), keep=True
    )
    texts = {p.name[: -len("_grasps.txt")]: p.read_bytes() for p in src.rglob("*_grasps.txt")}
    imgs = [(t, np.where(np.isnan(t.stereo_depth), np.float32(-1.0), t.stereo_depth)) for t in m["truth"]]
    out = base / f"floor-out-{compression}"
    out.mkdir()
    t0 = time.perf_counter()
    for t, stereo in imgs:
        p = out / t.key
        synth.write_png(Path(f"{p}_RGB.png"), t.rgb, compression)
        synth.write_png(Path(f"{p}_mask.png"), t.mask * 255, compression)
        synth.write_tiff(Path(f"{p}_perfect_depth.tiff"), t.depth, compression)
        synth.write_tiff(Path(f"{p}_stereo_depth.tiff"), stereo, compression)
        Path(f"{p}_grasps.txt").write_bytes(texts[t.key])
    dt = (time.perf_counter() - t0) / len(imgs)
    shutil.rmtree(src)
    shutil.rmtree(out)
    return dt


def pcd_formatting(frames: int) -> tuple[float, float, int]:
    """(format_rows s/frame, %-formatting s/frame, rows/frame) on Cornell-sized point clouds."""
    from gkdata.synth.cameras import cornell_points
    from gkdata.synth.cornell import _pcd_points

    rng = np.random.default_rng(0)
    z, depth = cornell_points(rng.uniform(0.0, 0.05, (480, 640)).astype(np.float32))
    depth[rng.random(depth.shape) < 0.02] = np.nan
    pts, rgbf, idx = _pcd_points(z, depth, rng)
    t0 = time.perf_counter()
    for _ in range(frames):
        ours = format_rows(
            [("f", pts[:, 0], 6), ("f", pts[:, 1], 6), ("f", pts[:, 2], 6), ("e", rgbf, 4), ("d", idx, 0)]
        )
    t_ours = (time.perf_counter() - t0) / frames
    t0 = time.perf_counter()
    for _ in range(frames):
        rows = np.column_stack([pts, rgbf]).tolist()
        naive = (
            "\n".join(
                ["%.6f %.6f %.6f %.4e %d" % (x, y, z, c, i) for (x, y, z, c), i in zip(rows, idx.tolist())]
            )
            + "\n"
        ).encode()
    t_naive = (time.perf_counter() - t0) / frames
    same = sum(a == b for a, b in zip(ours.split(b"\n"), naive.split(b"\n")))
    assert same >= len(idx) - len(idx) // 1000, "format_rows disagrees with %-formatting"
    return t_ours, t_naive, len(idx)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=240, help="Jacquard images per row (default 240)")
    ap.add_argument("--size", type=int, default=512, help="Jacquard image size (default 512)")
    ap.add_argument("--cornell", type=int, default=24, help="Cornell frames per row (default 24)")
    ap.add_argument("--floor", type=int, default=40, help="images for the encoder floor (default 40)")
    ap.add_argument("--repeat", type=int, default=2, help="runs per row; the best is reported (default 2)")
    ap.add_argument("--dir", default=None, help="where to write (default: a temporary folder)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    args = ap.parse_args()

    base = Path(tempfile.mkdtemp(prefix="bench-synth-", dir=args.dir))
    rows = []
    try:
        for comp in ("format", "none"):
            floor = encoder_floor(base, args.floor, args.size, comp)
            for workers in (1, 2):
                dt, size = run(
                    SynthOptions(
                        "jacquard",
                        args.n,
                        str(base / f"j-{comp}-{workers}"),
                        seed=1,
                        size=args.size,
                        compression=comp,
                    ),
                    workers,
                    args.repeat,
                )
                rows.append(
                    {
                        "format": f"jacquard {args.size} px",
                        "compression": comp,
                        "workers": workers,
                        "images": args.n,
                        "ms_per_image": 1e3 * dt / args.n,
                        "encoder_floor_ms": 1e3 * floor,
                        "mb_per_image": size / args.n / 1e6,
                    }
                )
        for workers in (1, 2):
            dt, size = run(
                SynthOptions("cornell", args.cornell, str(base / f"c-{workers}"), seed=1),
                workers,
                args.repeat,
            )
            rows.append(
                {
                    "format": "cornell 640x480 + PCD",
                    "compression": "format",
                    "workers": workers,
                    "images": args.cornell,
                    "ms_per_image": 1e3 * dt / args.cornell,
                    "encoder_floor_ms": None,
                    "mb_per_image": size / args.cornell / 1e6,
                }
            )
        t_ours, t_naive, n_rows = pcd_formatting(3)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    fs = args.dir or tempfile.gettempdir()
    machine = f"{cpu_name()}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}, files in {fs}"
    pcd = {
        "rows": n_rows,
        "format_rows_ms": 1e3 * t_ours,
        "percent_formatting_ms": 1e3 * t_naive,
        "speedup": t_naive / t_ours,
    }
    if args.json:
        print(json.dumps({"machine": machine, "rows": rows, "pcd_text": pcd}, indent=1))
        return
    print(f"machine: {machine}\n")
    print(
        "| dataset | compression | workers | images | ms / image | encoder floor ms / image (1 worker) | MB / image |"
    )
    print("|---|---|---:|---:|---:|---:|---:|")
    for r in rows:
        floor = f"{r['encoder_floor_ms']:.1f}" if r["encoder_floor_ms"] is not None else "-"
        print(
            f"| {r['format']} | {r['compression']} | {r['workers']} | {r['images']} | {r['ms_per_image']:.1f} | {floor} | "
            f"{r['mb_per_image']:.2f} |"
        )
    print(
        f"\nPCD text of one Cornell frame ({n_rows} rows): format_rows {pcd['format_rows_ms']:.0f} ms, "
        f"%-formatting {pcd['percent_formatting_ms']:.0f} ms ({pcd['speedup']:.1f}x)"
    )


if __name__ == "__main__":
    main()
