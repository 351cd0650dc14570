"""Training-feed benchmark: samples per second per core of ``gknet.data`` against a GG-CNN-style
loader that re-reads and re-decodes the source files for every sample.

Data: a synthetic Jacquard tree (``gkdata.synth``, 1024 x 1024 px like the real dataset, ``--images``
images) ingested into a Jacquard store, and an AJD-like store made from it by
``gkdata.curation.build_ajd`` (every image kept, letterboxed to 512 px as the paper's AJD); with
``--data real``, the 10 real Jacquard samples of ``../shared/data`` (or $GKDATA_SAMPLES)
hard-linked under new object ids instead.

Every feed does the same work after reading: RG-D (depth in blue), the letterbox to 512 px composed
with a random affine (scale 0.6-1.3, shift 0.25, rotation +-30 degrees) in one matrix, the
keypoint targets (36 classes, stride 4, at most 128 grasps), whitening, and ``collate`` into
batches of ``--batch``. They differ only in where the arrays come from:

* ``gknet.data``, AJD store: :class:`gknet.data.GraspDataset` on the 512 px AJD-like store (what
  training reads), steady state: :meth:`gkdata.store.Store.read` knows each array's place in the
  file after its first read and reads it with one ``pread``, without HDF5's object lookups;
* the same, first reads: the store is reopened at every epoch, so every read goes through HDF5 (what
  the first epoch of a training run costs);
* ``gknet.data``, Jacquard store: the same on the 1024 px Jacquard store (letterboxed on the fly);
* GG-CNN-style: every sample re-reads ``_RGB.png`` and ``_perfect_depth.tiff`` with OpenCV and
  re-parses ``_grasps.txt`` line by line. This is generous to the baseline: GG-CNN itself reads
  with imageio / skimage and resamples with skimage, which is slower than OpenCV;
* (reference, not the baseline) the GG-CNN-style reads with gknet.data's batch path: what the
  baseline would cost if it also wrote its examples into batch tensors, which separates what the
  store saves from what the batch path saves.

Batches are fetched as a DataLoader fetches them: through the dataset's ``__getitems__`` where it
has one (:class:`GraspDataset`: each example's input and heatmaps are written into slots of the
batch tensors, which ``collate`` then returns without stacking), else one ``__getitem__`` per item
(the GG-CNN-style dataset, a plain map-style dataset like GG-CNN's: its examples are stacked by
``collate``). The transform itself (``GraspTransform``) is the same code for every row.

Single process, one OpenCV and one torch thread: samples per second = per core. Files and stores
are in the page cache (just written, plus a warm-up pass), so disk speed is not measured. An
extra row runs the AJD feed through ``make_loader`` with ``--loader-workers`` worker processes
(all the machine's cores; not per core).

    .venv/bin/python benchmarks/bench_feed.py [--images 48] [--samples 240] [--batch 8] [--data synth|real] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from benchtime import round_ratios, spread  # noqa: E402

from gkdata.geometry import normalize_angle  # noqa: E402
from gkdata.ingest import IngestOptions, ingest  # noqa: E402
from gkdata.store import open_store  # noqa: E402
from gknet.data import (  # noqa: E402
    AugmentOptions,
    EpochSampler,
    GraspDataset,
    GraspTransform,
    collate,
    make_loader,
    sample_rng,
    set_epoch,
)
from gknet.data.dataset import _read_arrays  # noqa: E402

INPUT = 512
CLASSES = 36
AUG = AugmentOptions(scale=(0.6, 1.3), rotation=(-30.0, 30.0), shift=0.25)
FEED_AJD = "gknet.data, AJD-like store (512 px)"
FEED_JACQUARD = "gknet.data, Jacquard store (1024 px, letterboxed online)"
FEED_GGCNN = "GG-CNN-style: source PNG + TIFF + grasps.txt per sample"


# --------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------


def make_synth(root: Path, images: int, size: int) -> Path:
    from gkdata.synth import SynthOptions, synth_dataset

    src = root / "src"
    synth_dataset(SynthOptions("jacquard", images, str(src), seed=0, size=size))
    return src


def make_real(root: Path, images: int) -> Path:
    env = os.environ.get("GKDATA_SAMPLES")
    base = Path(env) if env else REPO.parent / "shared" / "data"
    rgbs = sorted((base / "jacquard").rglob("*_RGB.png"))
    if not rgbs:
        sys.exit(f"real Jacquard samples not found under {base}: set GKDATA_SAMPLES")
    from bench_ingest import replicate_jacquard  # the same hard-linked copies under new object ids

    src = root / "src"
    src.mkdir(parents=True, exist_ok=True)
    replicate_jacquard(base / "jacquard", src, images)
    return src


def make_ajd(jacquard: Path, out: Path) -> str:
    """The AJD-like store: build_ajd keeping every image (thresholds 0), 512 px."""
    try:
        from gkdata.curation import CurationParams, build_ajd
    except ImportError:  # pragma: no cover - curate not there: resize here, same rule
        return make_ajd_fallback(jacquard, out)
    build_ajd(jacquard, out, CurationParams(keep_above=0.0, drop_below=0.0, size=INPUT, pending="include"))
    return "gkdata.curation.build_ajd (all images kept, 512 px)"


def make_ajd_fallback(jacquard: Path, out: Path) -> str:
    from gkdata.geometry import affine_grasps, letterbox_matrix
    from gkdata.sample import Sample
    from gkdata.store import StoreBuilder

    src = open_store(jacquard)
    with StoreBuilder(out, source="ajd") as b:
        for key in src.keys:
            s = src[key]
            h, w = s.rgb.shape[:2]
            m = letterbox_matrix((w, h), (INPUT, INPUT))
            rgb = cv2.warpAffine(
                cv2.GaussianBlur(s.rgb, (0, 0), 0.5), m, (INPUT, INPUT), flags=cv2.INTER_LINEAR
            )
            depth = cv2.warpAffine(
                s.depth, m, (INPUT, INPUT), flags=cv2.INTER_NEAREST, borderValue=float("nan")
            )
            b.add_sample(
                Sample(
                    key=key,
                    source="ajd",
                    rgb=rgb,
                    depth=depth,
                    grasps=affine_grasps(s.grasps, m),
                    object_id=s.object_id,
                )
            )
    return "fallback resize (gkdata.curate not importable)"


# --------------------------------------------------------------------------------------------
# the GG-CNN-style loader: source files decoded for every sample
# --------------------------------------------------------------------------------------------


class SourceFileDataset(torch.utils.data.Dataset):
    """Jacquard source files, re-read and re-decoded per sample, then the same transform."""

    def __init__(self, root: Path, transform: GraspTransform, seed: int = 0):
        self.items = sorted(str(p)[: -len("_RGB.png")] for p in root.rglob("*_RGB.png"))
        self.transform = transform
        self.seed = seed

    def __len__(self) -> int:
        return len(self.items)

    @staticmethod
    def read(base: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rgb = cv2.cvtColor(cv2.imread(base + "_RGB.png", cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        depth = cv2.imread(base + "_perfect_depth.tiff", cv2.IMREAD_UNCHANGED)
        rows = []
        with open(base + "_grasps.txt") as f:
            for line in f:
                line = line.strip()
                if not line:
                    continue
                x, y, theta, opening, jaw = (float(v) for v in line.split(";"))
                rows.append((x, y, opening, jaw, math.radians(theta)))
        g = np.asarray(rows, np.float32).reshape(-1, 5)
        g[:, 4] = normalize_angle(g[:, 4])
        return rgb, depth, g

    def __getitem__(self, item: tuple[int, int]) -> dict[str, Any]:
        epoch, i = item
        rgb, depth, g = self.read(self.items[i])
        out = self.transform(rgb, depth, g, rng=sample_rng(self.seed, epoch, i))
        out["key"] = Path(self.items[i]).name
        out["index"] = i
        return out


class SourceFileBatchDataset(SourceFileDataset):
    """The GG-CNN-style reads with gknet.data's batch path (examples written into batch tensors,
    no stacking): not the baseline, a reference row that separates what the store saves from
    what the batch path saves."""

    def __getitems__(self, items: list[tuple[int, int]]) -> list[dict[str, Any]]:
        from gknet.data.batch import BatchExample, new_batch_buffers

        bufs = new_batch_buffers(len(items), self.transform)
        out = []
        for j, (epoch, i) in enumerate(items):
            rgb, depth, g = self.read(self.items[i])
            ex = self.transform(
                rgb,
                depth,
                g,
                rng=sample_rng(self.seed, epoch, i),
                out={k: v[j] for k, v in bufs.items()},
                clear=False,
            )
            ex["key"] = Path(self.items[i]).name
            ex["index"] = i
            out.append(BatchExample(ex, bufs, j))
        return out


# --------------------------------------------------------------------------------------------
# measuring
# --------------------------------------------------------------------------------------------


def run_feed(ds: Any, samples: int, batch: int, *, reopen: bool = False) -> float:
    """Seconds for ``samples`` samples: (epoch, index) items in shuffled order, collated in batches.
    ``reopen``: close the dataset's store at the start of every epoch (so that every read is a
    first read: the chunk locations :meth:`Store.read` learns are forgotten)."""
    sampler = EpochSampler(ds, shuffle=True, seed=0)
    done, epoch = 0, 0
    t0 = time.perf_counter()
    while done < samples:
        if reopen:
            ds.close()
        sampler.set_epoch(epoch)
        items = list(sampler)
        for start in range(0, len(items), batch):
            chunk = items[start : start + batch][: samples - done]
            if not chunk:
                break
            # what a DataLoader's fetcher does: the dataset's __getitems__ when it has one
            # (GraspDataset: writes into batch tensors), else one __getitem__ per item
            getitems = getattr(ds, "__getitems__", None)
            collate(getitems(chunk) if getitems else [ds[it] for it in chunk])
            done += len(chunk)
            if done >= samples:
                break
        epoch += 1
    return time.perf_counter() - t0


def time_reads(fn: Any, n: int, count: int) -> float:
    t0 = time.perf_counter()
    for i in range(count):
        fn(i % n)
    return (time.perf_counter() - t0) / count


def stage_breakdown(ds: GraspDataset, count: int, batch: int) -> dict[str, float]:
    """Milliseconds per sample of each stage of the gknet.data feed, timed one by one, as
    ``GraspDataset.__getitems__`` + ``collate`` run them (batch tensors allocated once per batch,
    the input and heatmaps written into their slots)."""
    from gkdata.geometry import affine_grasps
    from gkdata.render import pad_targets, render_targets
    from gknet.data.batch import BatchExample, new_batch_buffers
    from gknet.data.rgd import rgd_into_scratch
    from gknet.data.warp import warp_image

    tf = ds.transform
    sc = tf._scratch
    store = ds.open()
    n = len(ds)
    t = {
        k: 0.0
        for k in (
            "read (store)",
            "RG-D (depth scaling)",
            "affine warp",
            "targets (render + pad)",
            "whitening",
            "batch tensors (allocate, zero heatmaps)",
            "collate",
        )
    }
    examples: list[Any] = []
    bufs: dict[str, torch.Tensor] = {}
    for c in range(count):
        i = c % n
        j = c % batch
        if j == 0:
            t0 = time.perf_counter()
            bufs = new_batch_buffers(min(batch, count - c), tf)
            t["batch tensors (allocate, zero heatmaps)"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        rgb, depth, g = _read_arrays(store, ds.keys[i], "depth", writeable=False)
        t1 = time.perf_counter()
        rgd = rgd_into_scratch(rgb, depth, tf.depth, sc)
        t2 = time.perf_counter()
        m = tf.matrix((rgb.shape[1], rgb.shape[0]), sample_rng(0, 0, i))
        img = warp_image(rgd, m, (tf.input_size, tf.input_size), (0, 0, tf.depth.fill), tf.antialias, sc)
        t3 = time.perf_counter()
        heat = tuple(bufs[k][j].numpy() for k in ("lm", "rm", "ct"))
        targets = pad_targets(
            render_targets(affine_grasps(g, m), tf.settings, out=heat, clear=False), tf.max_grasps
        )
        t4 = time.perf_counter()
        tf.whiten(img, out=bufs["input"][j].numpy())
        t5 = time.perf_counter()
        for k, a in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
            t[k] += a
        ex = {
            "input": bufs["input"][j],
            **{k: (bufs[k][j] if k in bufs else torch.from_numpy(v)) for k, v in targets.items()},
        }
        examples.append(BatchExample(ex, bufs, j))
        if len(examples) == len(bufs["input"]):
            t6 = time.perf_counter()
            collate(examples)
            t["collate"] += time.perf_counter() - t6
            examples = []
    return {k: v / count * 1e3 for k, v in t.items()}


def run_loader(ds: GraspDataset, samples: int, batch: int, workers: int) -> float:
    loader = make_loader(ds, batch, shuffle=True, workers=workers, seed=0)
    it_epoch = 0
    set_epoch(loader, it_epoch)
    for _ in loader:  # warm-up: worker start-up is not throughput
        break
    done = 0
    t0 = time.perf_counter()
    while done < samples:
        set_epoch(loader, it_epoch)
        for b in loader:
            done += len(b["key"])
            if done >= samples:
                break
        it_epoch += 1
    dt = time.perf_counter() - t0
    del loader
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=48, help="images in the generated tree")
    ap.add_argument("--samples", type=int, default=240, help="samples timed per feed")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument(
        "--rounds", type=int, default=3, help="interleaved timing rounds; the best of each is reported"
    )
    ap.add_argument("--size", type=int, default=1024, help="source image size (synthetic data)")
    ap.add_argument("--data", choices=("synth", "real"), default="synth")
    ap.add_argument(
        "--loader-workers", type=int, default=2, help="workers of the extra make_loader row (0: skip)"
    )
    ap.add_argument(
        "--workdir", default=None, help="keep the generated data here (default: a temporary folder)"
    )
    ap.add_argument("--json", default=None, help="also write the results as JSON to this file")
    args = ap.parse_args()

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    tmp = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="bench_feed_"))
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        t = time.perf_counter()
        src = tmp / "src"
        if not src.exists():
            src = (
                make_synth(tmp, args.images, args.size)
                if args.data == "synth"
                else make_real(tmp, args.images)
            )
        jac = tmp / "jacquard.h5"
        if not jac.exists():
            ingest(IngestOptions("jacquard", str(src), str(jac)))
        ajd = tmp / "ajd.h5"
        how = make_ajd(jac, ajd) if not ajd.exists() else "existing"
        setup_s = time.perf_counter() - t

        common = dict(
            input_size=INPUT, num_classes=CLASSES, augment=True, aug=AUG, norm="paper-ajd", max_grasps=128
        )
        feeds: list[tuple[str, Any, Any, bool]] = []
        ds_ajd = GraspDataset(ajd, **common)
        ds_cold = GraspDataset(ajd, **common)
        ds_jac = GraspDataset(jac, **common)
        ds_src = SourceFileDataset(src, GraspTransform(**common))
        ds_src_b = SourceFileBatchDataset(src, GraspTransform(**common))
        store_a, store_j = ds_ajd.open(), ds_jac.open()

        def read_cold(i: int) -> Any:
            if i == 0:  # a new pass over the keys: forget the chunk locations, as a new epoch-1 would
                ds_cold.close()
            return _read_arrays(ds_cold.open(), ds_cold.keys[i], "depth", writeable=False)

        feeds.append(
            (
                FEED_AJD,
                ds_ajd,
                lambda i: _read_arrays(store_a, ds_ajd.keys[i], "depth", writeable=False),
                False,
            )
        )
        feeds.append(
            ("gknet.data, AJD-like store, first reads (store reopened every epoch)", ds_cold, read_cold, True)
        )
        feeds.append(
            (
                FEED_JACQUARD,
                ds_jac,
                lambda i: _read_arrays(store_j, ds_jac.keys[i], "depth", writeable=False),
                False,
            )
        )
        feeds.append(
            (
                "(reference) GG-CNN-style reads + gknet.data's batch path",
                ds_src_b,
                lambda i: SourceFileDataset.read(ds_src_b.items[i]),
                False,
            )
        )
        feeds.append(
            (
                FEED_GGCNN,
                ds_src,
                lambda i: SourceFileDataset.read(ds_src.items[i]),
                False,
            )
        )

        grasps = [len(store_j.h5["samples"][k]["grasps"]) for k in store_j.keys]
        load_before = os.getloadavg()
        for _, ds, _, _ in feeds:
            run_feed(ds, min(len(ds), 2 * args.batch), args.batch)  # warm-up (page cache, lazy imports)
        best: dict[str, dict[str, float]] = {}
        per_round: dict[str, list[float]] = {}
        for _ in range(args.rounds):  # interleaved rounds, best of each: robust to other load on the machine
            for name, ds, reader, reopen in feeds:
                dt = run_feed(ds, args.samples, args.batch, reopen=reopen)
                read_s = time_reads(reader, len(ds), min(args.samples, 4 * len(ds)))
                b = best.setdefault(name, {"seconds": math.inf, "read_s": math.inf})
                b["seconds"] = min(b["seconds"], dt)
                b["read_s"] = min(b["read_s"], read_s)
                per_round.setdefault(name, []).append(dt / args.samples * 1e3)
        rows = []
        for name, _, _, _ in feeds:
            dt, read_s = best[name]["seconds"], best[name]["read_s"]
            rows.append(
                {
                    "feed": name,
                    "samples": args.samples,
                    "seconds": dt,
                    "samples_per_s": args.samples / dt,
                    "ms_per_sample": dt / args.samples * 1e3,
                    "ms_per_sample_rounds": spread(per_round[name]),
                    "read_ms": read_s * 1e3,
                    "rest_ms": dt / args.samples * 1e3 - read_s * 1e3,
                }
            )
        # the headline comparisons, named for what they compare: (name, faster feed, slower feed)
        comparisons = []
        for label, fast, slow in (
            (
                "like for like: the same 1024 px images, Jacquard store against the source files (both letterboxed "
                "to 512 per sample)",
                FEED_JACQUARD,
                FEED_GGCNN,
            ),
            (
                "design choice: the AJD-like store, letterboxed to 512 px once at build time, against the 1024 px "
                "source files letterboxed per sample (store + smaller stored images)",
                FEED_AJD,
                FEED_GGCNN,
            ),
            (
                "what the smaller stored images alone save: AJD-like store (512 px) against the Jacquard store (1024 px)",
                FEED_AJD,
                FEED_JACQUARD,
            ),
        ):
            ratios = round_ratios(per_round[slow], per_round[fast])
            comparisons.append({"comparison": label, "faster": fast, "slower": slow, **ratios})
        stages = min(
            (stage_breakdown(ds_ajd, args.samples, args.batch) for _ in range(args.rounds)),
            key=lambda d: sum(d.values()),
        )
        base, base_b = rows[-1]["samples_per_s"], rows[-2]["samples_per_s"]
        for r in rows:
            r["vs_ggcnn"] = r["samples_per_s"] / base
            r["vs_ggcnn_batch_path"] = r["samples_per_s"] / base_b
            r["read_vs_ggcnn"] = rows[-1]["read_ms"] / r["read_ms"]
        loader_row = None
        if args.loader_workers > 0:
            dt = run_loader(ds_ajd, args.samples, args.batch, args.loader_workers)
            loader_row = {
                "feed": f"gknet.data, AJD-like store, make_loader({args.loader_workers} workers)",
                "samples": args.samples,
                "seconds": dt,
                "samples_per_s": args.samples / dt,
                "ms_per_sample": dt / args.samples * 1e3,
            }
        ds_ajd.close()
        ds_cold.close()
        ds_jac.close()
    finally:
        if not args.workdir:
            shutil.rmtree(tmp, ignore_errors=True)

    env = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "opencv": cv2.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
    }
    print(
        f"Data: {args.data}, {args.images} images at {args.size} px, {np.mean(grasps):.1f} grasp lines per image; "
        f"AJD-like store: {how}; setup {setup_s:.1f} s."
    )
    print(
        f"Per sample: RG-D, letterbox to {INPUT} + random affine (one matrix), targets ({CLASSES} classes, stride 4, "
        f"max 128), whitening, collate (batch {args.batch}). One process, 1 OpenCV / 1 torch thread.\n"
    )
    print(
        f"Best of {args.rounds} interleaved rounds of {args.samples} samples; load average before timing "
        f"{load_before[0]:.2f}, after {os.getloadavg()[0]:.2f} (other processes on the machine slow every row alike).\n"
    )
    print(
        "| feed | samples/s per core | ms / sample, best (median, max of rounds) | of which reading ms | rest ms "
        "| vs GG-CNN-style (1024 px files) | vs GG-CNN-style + batch path | reading vs GG-CNN-style |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        sp = r["ms_per_sample_rounds"]
        print(
            f"| {r['feed']} | {r['samples_per_s']:.1f} | {r['ms_per_sample']:.2f} ({sp['median']:.2f}, {sp['max']:.2f}) | "
            f"{r['read_ms']:.2f} | {r['rest_ms']:.2f} | "
            f"{r['vs_ggcnn']:.2f}x | {r['vs_ggcnn_batch_path']:.2f}x | {r['read_vs_ggcnn']:.2f}x |"
        )
    if loader_row:
        print(
            f"| {loader_row['feed']} (whole machine, not per core) | {loader_row['samples_per_s']:.1f} | "
            f"{loader_row['ms_per_sample']:.2f} | | | | | |"
        )
    print(
        f"\nHeadline comparisons (samples/s ratios of the same run: best round against best round; the median and "
        f"spread of the {args.rounds} per-round ratios):\n"
    )
    print("| comparison | best / best | per-round median (min-max) |")
    print("|---|---|---|")
    for c in comparisons:
        print(
            f"| {c['comparison']} | {c['best']:.2f}x | {c['median']:.2f}x ({c['min']:.2f}-{c['max']:.2f}) |"
        )
    print(
        f"\nWhere the time goes (gknet.data, AJD-like store; each stage timed on its own, best of {args.rounds}):\n"
    )
    print("| stage | ms / sample |")
    print("|---|---|")
    for k, v in stages.items():
        print(f"| {k} | {v:.2f} |")
    print(f"| **sum** | **{sum(stages.values()):.2f}** |")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "env": env,
                    "args": vars(args),
                    "ajd_store": how,
                    "rows": rows,
                    "comparisons": comparisons,
                    "load_before": load_before,
                    "load_after": os.getloadavg(),
                    "loader": loader_row,
                    "stages_ms": stages,
                    "grasps_per_image": float(np.mean(grasps)),
                },
                indent=1,
            )
        )


if __name__ == "__main__":
    main()
