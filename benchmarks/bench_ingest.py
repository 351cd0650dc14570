"""Ingest and store benchmark: (a) ingest throughput against the decode-only limit, 1 and 2
workers; (b) per codec: store size against source size, ingest time, and the time to read one
random sample from the store against decoding it from its source files.

Same files, one run. Data: the real Jacquard samples (10 images, 1024 px) hard-linked under new
object ids to ``--copies`` images; the real Cornell frames (15, depth from TIFF where present)
hard-linked to 5x that many frames; and the six Cornell frames that have a depth TIFF with a PCD
point cloud written from it (the original format), so that the PCD parser is measured too. Read
from $GKDATA_SAMPLES or ../shared/data. Default settings (shard size 32) throughout.

    .venv/bin/python benchmarks/bench_ingest.py [--copies 60] [--reads 40] [--rounds 3] [--skip-codecs]
        [--memory-images 5000] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from gkdata.ingest import IngestOptions, ingest  # noqa: E402
from gkdata.readers import make_reader  # noqa: E402
from gkdata.store import open_store  # noqa: E402


def samples_root() -> Path:
    env = os.environ.get("GKDATA_SAMPLES")
    p = Path(env) if env else REPO.parent / "shared" / "data"
    if not (p / "jacquard").is_dir():
        sys.exit(f"real samples not found at {p}: set GKDATA_SAMPLES")
    return p


def replicate_jacquard(src: Path, dst: Path, copies: int) -> None:
    images = sorted(src.rglob("*_RGB.png"))
    for n in range(copies):
        rgb = images[n % len(images)]
        key = rgb.name[: -len("_RGB.png")]
        _, obj = key.split("_", 1)
        new_obj = f"{n:08x}{obj[8:]}"
        (dst / new_obj).mkdir(parents=True, exist_ok=True)
        for f in rgb.parent.glob(f"{key}_*"):
            os.link(f, dst / new_obj / f.name.replace(obj, new_obj))


def replicate_cornell(src: Path, dst: Path, copies: int, *, pcd: bool) -> None:
    """Real Cornell frames hard-linked under new ids (``copies`` frames). With ``pcd``, only the
    frames that have a depth TIFF are used and each gets a PCD v0.7 ASCII point cloud written from
    it (the format of the original pcdNNNN.txt), so that depth comes from the point-cloud parser."""
    import cv2
    import numpy as np

    frames = sorted(p.name[3:7] for p in src.rglob("pcd????r.png"))
    if pcd:
        frames = [f for f in frames if (src / "01" / f"pcd{f}d.tiff").exists()]
    clouds: dict[str, Path] = {}
    out = dst / "01"
    out.mkdir(parents=True, exist_ok=True)
    for n in range(copies):
        f = frames[n % len(frames)]
        new = f"{1000 + n:04d}"
        for suffix in ("r.png", "cpos.txt", "cneg.txt"):
            os.link(src / "01" / f"pcd{f}{suffix}", out / f"pcd{new}{suffix}")
        if pcd:
            if f not in clouds:
                depth = cv2.imread(str(src / "01" / f"pcd{f}d.tiff"), cv2.IMREAD_UNCHANGED)
                idx = np.flatnonzero(np.isfinite(depth.reshape(-1)))
                r = depth.reshape(-1)[idx].astype(np.float64) * 1000
                rows = "\n".join(
                    f"{0.6 * v:.4f} {0.0:.4f} {0.8 * v:.4f} 4.808e+06 {i}" for v, i in zip(r, idx)
                )
                head = (
                    f"# .PCD v.7 - Point Cloud Data file format\nVERSION .7\nFIELDS x y z rgb index\nSIZE 4 4 4 4 4\n"
                    f"TYPE F F F F U\nCOUNT 1 1 1 1 1\nWIDTH {len(idx)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
                    f"POINTS {len(idx)}\nDATA ascii\n"
                )
                clouds[f] = work_cloud = dst / f"cloud-{f}.pcd"
                work_cloud.write_text(head + rows + "\n")
            os.link(clouds[f], out / f"pcd{new}.txt")
        elif (src / "01" / f"pcd{f}d.tiff").exists():
            os.link(src / "01" / f"pcd{f}d.tiff", out / f"pcd{new}d.tiff")


def decode_only(fmt: str, src: Path) -> tuple[float, int]:
    """Seconds to read every sample with the same readers and decoders, discarding the result."""
    reader = make_reader(fmt, str(src))
    t = time.perf_counter()
    refs, _ = reader.discover()
    for ref in refs:
        reader.read(ref)
    return time.perf_counter() - t, len(refs)


def source_bytes(src: Path) -> int:
    return sum(p.stat().st_size for p in src.rglob("*") if p.is_file())


def timed_ingest(fmt: str, src: Path, out: Path, **kw) -> dict:
    if out.exists():
        out.unlink()
    t = time.perf_counter()
    rep = ingest(IngestOptions(fmt, str(src), str(out), **kw))
    rep["wall"] = time.perf_counter() - t
    return rep


def random_reads(fmt: str, src: Path, store_path: Path, n: int, seed: int = 0) -> tuple[float, float]:
    """Mean ms to read one random sample from the store, and to decode the same from source.
    Interleaved, key by key (store, then source), so that this VM's bursts of slowness hit both."""
    store = open_store(store_path)
    keys = random.Random(seed).choices(store.keys, k=n)
    reader = make_reader(fmt, str(src))
    refs = {r.key: r for r in reader.discover()[0]}
    t_store = t_src = 0.0
    for k in keys:
        t0 = time.perf_counter()
        store[k]
        t1 = time.perf_counter()
        reader.read(refs[k])
        t_src += time.perf_counter() - t1
        t_store += t1 - t0
    return t_store / n * 1e3, t_src / n * 1e3


def memory_run(work: Path, images: int) -> dict:
    """Peak RSS of ``gkdata ingest`` (default settings) over ``images`` generated 512 px Jacquard
    images, measured in a fresh wrapper process; and for a tenth as many, to show it is flat."""
    sys.path.insert(0, str(REPO / "tests"))
    from factories import write_jacquard
    from test_slow_ingest import _ingest_peak_rss, _replicate

    seed = work / "mem-seed"
    write_jacquard(seed, 10, 5, size=512, seed=32, smooth=True)
    out = {}
    for n in (images // 10, images):
        src = work / f"mem-{n}"
        _replicate(seed, src, n)
        rep, kb = _ingest_peak_rss(src, work / f"mem-{n}.h5")
        out[n] = {
            "peak_rss_mb": kb / 1024,
            "seconds": rep["seconds"],
            "store_mb": (work / f"mem-{n}.h5").stat().st_size / 2**20,
        }
        shutil.rmtree(src)
        (work / f"mem-{n}.h5").unlink()
    return out


def machine() -> str:
    from gkdata.sysinfo import cpu_name

    cpu = cpu_name()
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, {platform.system()}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--copies", type=int, default=60, help="Jacquard images to ingest (default 60)")
    ap.add_argument("--reads", type=int, default=40, help="random sample reads per codec (default 40)")
    ap.add_argument(
        "--memory-images",
        type=int,
        default=5000,
        help="images for the peak-RSS run (default 5000; 0 skips it)",
    )
    ap.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="interleaved rounds of the throughput table; best of each (default 3)",
    )
    ap.add_argument(
        "--skip-codecs",
        action="store_true",
        help="only the throughput table (and memory, unless --memory-images 0)",
    )
    ap.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    args = ap.parse_args()
    try:
        import hdf5plugin  # noqa: F401

        codecs = ["gzip", "gzip-4", "gzip-9", "png", "lz4", "zstd"]
    except ImportError:
        codecs = ["gzip", "gzip-4", "gzip-9", "png"]
    root = samples_root()
    work = Path(tempfile.mkdtemp(prefix="gkbench-"))
    from gkdata.store import deflate

    results: dict = {"machine": machine(), "deflate_backend": deflate.BACKEND, "throughput": [], "codecs": []}
    try:
        jac = work / "jacquard"
        replicate_jacquard(root / "jacquard", jac, args.copies)
        cor, corpcd = work / "cornell", work / "cornell-pcd"
        replicate_cornell(root / "cornell", cor, 5 * args.copies, pcd=False)
        replicate_cornell(root / "cornell", corpcd, args.copies, pcd=True)
        datasets = [
            ("jacquard", jac, "jacquard"),
            ("cornell", cor, "cornell (png + tiff depth)"),
            ("cornell", corpcd, "cornell (png + PCD depth)"),
        ]
        for fmt, src, label in datasets:
            decode_only(fmt, src)  # warm the page cache
            # interleaved rounds; the table gives the best of each and the median of the per-round
            # ratios (paired: decode-only and ingest minutes apart at most): this VM's timings wander by 20-50 % between runs
            # (page-cache writeback of the previous run, neighbours); os.sync() before each timing so
            # that no run pays for the dirty pages of the one before
            best = {"dec": float("inf"), 1: float("inf"), 2: float("inf")}
            rounds = []
            for _ in range(args.rounds):
                os.sync()
                t_dec, n = decode_only(fmt, src)
                best["dec"] = min(best["dec"], t_dec)
                r = {"decode_only_s": t_dec}
                for w in (1, 2):
                    os.sync()
                    rep = timed_ingest(fmt, src, work / f"{fmt}-w{w}.h5", workers=w)
                    best[w] = min(best[w], rep["wall"])
                    r[f"ingest_w{w}_s"] = rep["wall"]
                rounds.append(r)
            row = {
                "format": label,
                "samples": n,
                "rounds": rounds,
                "decode_only_per_s": n / best["dec"],
                "ingest_w1_per_s": n / best[1],
                "ingest_w2_per_s": n / best[2],
            }
            row["ratio_w1"] = row["ingest_w1_per_s"] / row["decode_only_per_s"]
            row["ratio_w2"] = row["ingest_w2_per_s"] / row["decode_only_per_s"]
            row["ratio_w1_per_round"] = [r["decode_only_s"] / r["ingest_w1_s"] for r in rounds]
            row["ratio_w2_per_round"] = [r["decode_only_s"] / r["ingest_w2_s"] for r in rounds]
            row["ratio_w1_median"] = statistics.median(row["ratio_w1_per_round"])
            row["ratio_w2_median"] = statistics.median(row["ratio_w2_per_round"])
            results["throughput"].append(row)
            print(json.dumps(row), flush=True)
            src_bytes = source_bytes(src) - sum(p.stat().st_size for p in src.glob("cloud-*.pcd"))
            if "PCD" in label or args.skip_codecs:
                continue  # the codec comparison uses the Jacquard and Cornell (tiff) stores
            for codec in codecs:
                out = work / f"{fmt}-{codec}.h5"
                rep = timed_ingest(fmt, src, out, codec=codec)
                ms_store, ms_src = random_reads(fmt, src, out, args.reads)
                crow = {
                    "format": label,
                    "codec": codec,
                    "source_mb": src_bytes / 2**20,
                    "store_mb": out.stat().st_size / 2**20,
                    "size_ratio": out.stat().st_size / src_bytes,
                    "ingest_per_s": n / rep["wall"],
                    "read_ms": ms_store,
                    "source_decode_ms": ms_src,
                    "read_speedup": ms_src / ms_store,
                }
                results["codecs"].append(crow)
                print(json.dumps(crow), flush=True)
        results["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        if args.memory_images:
            results["memory"] = memory_run(work, args.memory_images)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print()
    print(f"Machine: {results['machine']}; deflate backend: {results['deflate_backend']}")
    print()
    print(
        "| format | samples | decode-only /s | ingest 1 worker /s | ratio | median of rounds | "
        "ingest 2 workers /s | ratio | median of rounds |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results["throughput"]:
        print(
            f"| {r['format']} | {r['samples']} | {r['decode_only_per_s']:.1f} | {r['ingest_w1_per_s']:.1f} | {r['ratio_w1']:.2f} | "
            f"{r['ratio_w1_median']:.2f} | {r['ingest_w2_per_s']:.1f} | {r['ratio_w2']:.2f} | {r['ratio_w2_median']:.2f} |"
        )
    print()
    for r in results["throughput"]:
        for w in (1, 2):
            print(
                f"{r['format']}: {w}-worker ratio per round (decode-only / ingest of the same round): "
                + ", ".join(f"{x:.2f}" for x in r[f"ratio_w{w}_per_round"])
            )
    print()
    print(
        "| format | codec | source MB | store MB | store/source | ingest /s (1 worker) | read one sample ms | decode from source ms | speed-up |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results["codecs"]:
        print(
            f"| {r['format']} | {r['codec']} | {r['source_mb']:.1f} | {r['store_mb']:.1f} | {r['size_ratio']:.2f} | {r['ingest_per_s']:.1f} | "
            f"{r['read_ms']:.1f} | {r['source_decode_ms']:.1f} | {r['read_speedup']:.2f}x |"
        )
    print(f"\npeak RSS of the benchmark process: {results['peak_rss_mb']:.0f} MiB")
    for n, m in results.get("memory", {}).items():
        print(
            f"ingest of {n} generated 512 px Jacquard images: peak RSS {m['peak_rss_mb']:.0f} MiB, {m['seconds']:.0f} s, "
            f"store {m['store_mb']:.0f} MB"
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
