"""Store layout benchmark: per-sample groups (what gkdata writes) against a columnar layout (one
dataset per array with a leading sample axis, one chunk per image), same compressed chunks.

Builds both from the real Jacquard samples (hard-linked to ``--copies`` images), then times
reading every array of a random sample, cold-ish (a fresh file handle per round) and warm.

    .venv/bin/python benchmarks/bench_layout.py [--copies 60] [--reads 200]
"""

from __future__ import annotations

import argparse
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import h5py  # noqa: E402
import numpy as np  # noqa: E402
from bench_ingest import replicate_jacquard, samples_root  # noqa: E402

from gkdata.ingest import IngestOptions, ingest  # noqa: E402
from gkdata.store import deflate, open_store  # noqa: E402
from gkdata.store.direct import read_array  # noqa: E402

ARRAYS = ("rgb", "depth", "stereo_depth", "mask")


def build_columnar(store_path: Path, out: Path) -> None:
    """Same chunks, copied raw (no recompression), into (N, ...) datasets + ragged grasps."""
    with h5py.File(store_path, "r") as src, h5py.File(out, "w") as dst:
        keys = list(src["index/keys"].asstr()[()])
        first = src["samples"][keys[0]]
        for name in ARRAYS:
            ds0 = first[name]
            ds = dst.create_dataset(
                name,
                shape=(len(keys), *ds0.shape),
                dtype=ds0.dtype,
                chunks=(1, *ds0.shape),
                compression="gzip",
                compression_opts=1,
                shuffle=ds0.shuffle,
            )
            for i, k in enumerate(keys):
                mask, chunk = src["samples"][k][name].id.read_direct_chunk((0,) * ds0.ndim)
                ds.id.write_direct_chunk((i,) + (0,) * ds0.ndim, chunk, mask)
        grasps = [src["samples"][k]["grasps"][()] for k in keys]
        dst["grasps/data"] = np.concatenate(grasps)
        dst["grasps/offsets"] = np.cumsum([0] + [len(g) for g in grasps])


def read_columnar(h: h5py.File, i: int) -> dict:
    out = {}
    for name in ARRAYS:
        ds = h[name]
        mask, chunk = ds.id.read_direct_chunk((i,) + (0,) * (ds.ndim - 1))
        raw = deflate.decompress(chunk)
        shape = ds.shape[1:]
        out[name] = (
            deflate.unshuffle(raw, ds.dtype, shape)
            if ds.shuffle
            else np.frombuffer(raw, ds.dtype).reshape(shape)
        )
    o = h["grasps/offsets"]
    a, b = int(o[i]), int(o[i + 1])
    out["grasps"] = h["grasps/data"][a:b]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--copies", type=int, default=60)
    ap.add_argument("--reads", type=int, default=200)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="gklayout-"))
    try:
        replicate_jacquard(samples_root() / "jacquard", work / "jac", args.copies)
        groups = work / "groups.h5"
        ingest(IngestOptions("jacquard", str(work / "jac"), str(groups)))
        columnar = work / "columnar.h5"
        build_columnar(groups, columnar)
        n = args.copies
        idx = random.Random(0).choices(range(n), k=args.reads)
        rows = []
        for label in ("groups", "columnar"):
            for mode in ("fresh handle", "open handle"):
                store = open_store(groups)
                h = h5py.File(columnar, "r")
                t = time.perf_counter()
                for i in idx:
                    if mode == "fresh handle":
                        store.close()
                        store = open_store(groups)
                        h.close()
                        h = h5py.File(columnar, "r")
                    if label == "groups":
                        g = store.h5["samples"][store.keys[i]]
                        [read_array(g[a]) for a in ARRAYS]
                        g["grasps"][()]
                    else:
                        read_columnar(h, i)
                rows.append((label, mode, (time.perf_counter() - t) / len(idx) * 1e3))
                h.close()
        sizes = {p.name: p.stat().st_size / 2**20 for p in (groups, columnar)}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print("| layout | handle | read one sample (all arrays) ms |")
    print("|---|---|---|")
    for label, mode, ms in rows:
        print(f"| {label} | {mode} | {ms:.2f} |")
    print(f"\nfile sizes MB: {', '.join(f'{k} {v:.1f}' for k, v in sizes.items())}")


if __name__ == "__main__":
    main()
