"""Learning curve on a synthetic Jacquard-format store, on the CPU: does a small GKNet reach 90 %
top-1 on held-out objects within 15 minutes?

synth (Jacquard format, ``--images`` images at ``--size`` px) -> ingest -> build-ajd (rules only;
pending images excluded) -> ``gknet.training`` with a small configuration, validating every epoch on
the val objects -> the best-on-val checkpoint evaluated once on the test objects (never used for
selection). Prints the learning curve (elapsed time, loss, val top-1) and the final test numbers
as Markdown; ``--json`` for the raw numbers.

    .venv/bin/python benchmarks/bench_train_synth.py [--minutes 15] [--images 900] [--input 128]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=15.0, help="training time budget (default 15)")
    ap.add_argument("--images", type=int, default=900, help="synthetic images (default 900)")
    ap.add_argument("--size", type=int, default=256, help="synthetic image size, px (default 256)")
    ap.add_argument("--input", type=int, default=128, help="network input size (default 128)")
    ap.add_argument("--arch", default="dla34-tiny", help="architecture (default dla34-tiny)")
    ap.add_argument("--batch", type=int, default=8, help="batch size (default 8)")
    ap.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    ap.add_argument(
        "--epochs", type=int, default=40, help="epochs (default 40; lr drops 10x after 80 %% of them)"
    )
    ap.add_argument("--workers", type=int, default=1, help="loader workers (default 1)")
    ap.add_argument("--out", default=None, help="keep the run folder here (default: a temporary folder)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    from gkdata.curation import CurationParams, build_ajd
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.synth import SynthOptions, synth_dataset
    from gknet.data import GraspDataset, Normalization
    from gknet.evaluate import evaluate_model
    from gknet.predict import decode_params, load_model
    from gknet.training import TrainConfig, train

    tmp = tempfile.TemporaryDirectory()
    root = Path(args.out or tmp.name)
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    synth_dataset(SynthOptions("jacquard", args.images, str(root / "src"), seed=11, size=args.size))
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "j.h5")))
    rep, _ = build_ajd(root / "j.h5", root / "ajd.h5", CurationParams(size=args.size))
    prep = time.perf_counter() - t0

    budget = args.minutes * 60
    lr_steps = [int(args.epochs * 0.8)]
    cfg = TrainConfig(
        store=str(root / "ajd.h5"),
        out=str(root / "run"),
        arch=args.arch,
        input_size=args.input,
        batch_size=args.batch,
        lr=args.lr,
        lr_steps=lr_steps,
        epochs=args.epochs,
        workers=args.workers,
        seed=0,
        aug_scale=[0.8, 1.2],
        aug_shift=0.1,
    )

    t_train = time.perf_counter()
    summary = train(cfg, say=lambda m: print(m, file=sys.stderr), progress=False, max_seconds=budget)
    train_s = time.perf_counter() - t_train

    curve = []
    with open(root / "run" / "epochs.csv") as f:
        elapsed = 0.0
        for r in csv.DictReader(f):
            elapsed += float(r["seconds"])
            curve.append(
                {
                    "epoch": int(r["epoch"]),
                    "elapsed_s": round(elapsed, 1),
                    "train_loss": float(r["train_loss"]),
                    "val_top1": float(r["val_top1"]),
                    "val_top5": float(r["val_top5"]),
                    "val_top1_no_filter": float(r["val_top1_no_filter"]),
                }
            )
    model, ck = load_model(root / "run" / "best.pt")
    test = GraspDataset(
        root / "ajd.h5",
        split="test",
        input_size=args.input,
        num_classes=36,
        norm=Normalization.from_dict(ck["normalization"]),
    )
    ev = evaluate_model(model, test, params=decode_params(ck, True), height=float(ck["height"]))
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {__import__('torch').__version__}"
    res = {
        "machine": machine,
        "prep_seconds": round(prep, 1),
        "train_seconds": round(train_s, 1),
        "ajd_kept": rep["kept"],
        "train_samples": summary["train_samples"],
        "val_samples": summary["val_samples"],
        "test_samples": ev["samples"],
        "parameters": summary["parameters"],
        "best_epoch": ck["best"]["epoch"],
        "config": vars(args),
        "test_top1": ev["top1_accuracy"],
        "test_top5": ev["top5_accuracy"],
        "test_top1_no_filter": ev["top1_accuracy_no_filter"],
        "curve": curve,
    }
    if args.json:
        print(json.dumps(res, indent=1))
        return
    print(
        f"machine: {machine}; {args.arch} ({summary['parameters'] / 1e6:.2f}M parameters), input {args.input}, batch "
        f"{args.batch}, lr {args.lr}; AJD of {args.images} synthetic images: {summary['train_samples']} train / "
        f"{summary['val_samples']} val / {ev['samples']} test images (object-wise)\n"
    )
    print("| epoch | elapsed s | train loss | val top-1 | val top-1 no filter | val top-5 |")
    print("|---:|---:|---:|---:|---:|---:|")
    for c in curve:
        print(
            f"| {c['epoch']} | {c['elapsed_s']} | {c['train_loss']:.3f} | {100 * c['val_top1']:.1f} % | "
            f"{100 * c['val_top1_no_filter']:.1f} % | {100 * c['val_top5']:.1f} % |"
        )
    print(
        f"\nbest on val: epoch {res['best_epoch']}; on the held-out test objects: top-1 {100 * res['test_top1']:.1f} %, "
        f"top-1 without the orientation filter {100 * res['test_top1_no_filter']:.1f} %, top-5 {100 * res['test_top5']:.1f} % "
        f"(training {train_s / 60:.1f} min, data preparation {prep:.0f} s)"
    )


if __name__ == "__main__":
    main()
