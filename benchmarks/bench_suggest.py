"""`gknet suggest` benchmark (issue 26.5, 26.8): the share of removed grasps a model's suggestions
recover, and suggest's speed against the network's own forward time.

1. A synthetic Jacquard set (``--images`` at 128 px, 2 views per object, ``gkdata synth
   --grasp-defects RATE``: one line in RATE carries a per-grasp defect, a seventh of them
   ``missing``, the line removed with its values in the manifest; no image-level defects) is
   written and ingested.
2. A GKNet is trained on that store as ``gkdata demo`` trains (gknet.demo.DemoOptions' recipe:
   dla34-tiny at 128 px, Adam 3e-3 for 5 epochs then 3e-4 for 2, batch 8, scale 0.8-1.2 and shift
   0.1 augmentation, the object-wise train split), so the removed grasps are absent from its
   training labels, as in Jacquard V2's loop.
3. ``gknet suggest`` (:func:`gknet.suggest.suggest_store`, ``--top`` the largest K measured) runs
   over every image; the stored suggestions are read back by gkdata
   (:func:`gkdata.curation.suggestions.read_suggestions`) and every removed grasp is looked for
   among its image's first K suggestions (:func:`gkdata.curation.suggestions.measure_recovery`:
   angle within 30 degrees and IoU above 0.2, and the metric's 0.25), on the train split and on the
   test split's unseen objects, over all removed grasps and over those no kept annotation covers.
4. Speed: suggest's images/s (reading, preprocessing, network, decoding, matching) against the
   network's forward + decode alone (:func:`gknet.predict.time_inference`, batch 1, on the same
   images' inputs), same process, same threads.

    .venv/bin/python benchmarks/bench_suggest.py [--images 600] [--rate 0.15] [--seed 0]
        [--epochs 7] [--tops 1,5,10,20] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gkdata.curation.suggestions import measure_recovery, read_suggestions, write_suggestions  # noqa: E402
from gkdata.ingest import IngestOptions, ingest  # noqa: E402
from gkdata.store import open_store  # noqa: E402
from gkdata.synth import SynthOptions, synth_dataset  # noqa: E402


def train_like_demo(store: Path, out: Path, *, seed: int, epochs: int) -> Path:
    """A checkpoint trained on ``store`` with the demo's recipe (gknet.demo.DemoOptions)."""
    from gknet.demo import DemoOptions
    from gknet.training import TrainConfig, train

    d = DemoOptions()
    cfg = TrainConfig(
        store=str(store),
        out=str(out),
        arch=d.train_arch,
        input_size=d.train_input,
        epochs=epochs,
        lr=d.train_lr,
        lr_steps=[max(1, epochs - d.train_lr_drop)],
        batch_size=d.train_batch,
        seed=seed,
        aug_scale=[0.8, 1.2],
        aug_shift=0.1,
    )
    train(cfg, say=lambda m: print(f"  {m}", file=sys.stderr) if m.startswith("epoch ") else None)
    return out / "best.pt"


def forward_time(checkpoint: Path, store_path: Path, keys: list[str]) -> dict[str, Any]:
    """The network's forward + decode per image (batch 1) on these images' inputs."""
    import torch

    from gknet.data import GraspTransform, Normalization, transform_options
    from gknet.predict import load_model, time_inference

    model, ck = load_model(checkpoint)
    tf = GraspTransform(
        input_size=int(ck["input_size"]),
        num_classes=int(ck["num_classes"]),
        norm=Normalization.from_dict(ck["normalization"]),
        max_grasps=1,
        **transform_options(ck.get("preprocess")),
    )
    s = open_store(store_path)
    inputs = []
    for k in keys:
        a = s.read(k, ("rgb", "depth"))
        h, w = a["rgb"].shape[:2]
        m = tf.matrix((w, h), None)
        inputs.append(torch.from_numpy(tf.whiten(tf.rgd_input(a["rgb"], a["depth"], m))))
    s.close()
    return time_inference(model, ck, inputs, device=torch.device("cpu"), warmup=5)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=600)
    ap.add_argument("--rate", type=float, default=0.15, help="share of grasp lines with a per-grasp defect")
    ap.add_argument("--seed", type=int, default=0, help="seed of the data and of the training")
    ap.add_argument("--epochs", type=int, default=7)
    ap.add_argument("--tops", default="1,5,10,20")
    ap.add_argument("--work", default=None, help="folder to keep the data and the checkpoint in")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    tops = tuple(int(t) for t in a.tops.split(","))
    import torch

    from gknet.data import split_keys
    from gknet.predict import load_model
    from gknet.suggest import checkpoint_identity, suggest_store

    work = Path(a.work or tempfile.mkdtemp(prefix="bench-suggest-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    manifest = synth_dataset(
        SynthOptions(
            "jacquard",
            a.images,
            str(work / "synth"),
            seed=a.seed,
            size=128,
            views=2,
            defect_fraction=0.0,
            grasp_defect_rate=a.rate,
        )
    )
    store = work / "j.h5"
    ingest(IngestOptions("jacquard", str(work / "synth"), str(store)))
    t_data = time.perf_counter() - t0
    t0 = time.perf_counter()
    ckpt = train_like_demo(store, work / "run", seed=a.seed, epochs=a.epochs)
    t_train = time.perf_counter() - t0

    model, ck = load_model(ckpt)
    s = open_store(store)
    keys = list(s.keys)
    sug = suggest_store(model, ck, s, identity=checkpoint_identity(ckpt, ck), top=max(tops), device="cpu")
    annotations = {k: s.read(k, "grasps")["grasps"] for k in keys}
    splits = {name: split_keys(s, name) for name in ("train", "val", "test")}
    s.close()
    write_suggestions(store, sug)
    s = open_store(store)
    back = read_suggestions(s)  # what gkdata reads, no torch in that path
    s.close()
    assert back is not None
    rec = {}
    for t in (0.2, 0.25):
        rec[str(t)] = {
            name: measure_recovery(manifest, back, annotations=annotations, iou=t, tops=tops, keys=ks)
            for name, ks in (("all", None), ("train", splits["train"]), ("test", splits["test"]))
        }
    fwd = forward_time(ckpt, store, keys[: min(100, len(keys))])
    n_ok = sum(1 for im in sug.images if not im.status)
    per_image_ms = 1e3 * sug.seconds / max(1, len(sug.images))
    res = {
        "setup": {
            "images": a.images,
            "size": 128,
            "views": 2,
            "grasp_defect_rate": a.rate,
            "seed": a.seed,
            "epochs": a.epochs,
            "arch": ck["arch"]["arch"],
            "input_size": int(ck["input_size"]),
            "splits": {k: len(v) for k, v in splits.items()},
            "grasps": int(sum(len(g) for g in annotations.values() if g is not None)),
            "torch_threads": torch.get_num_threads(),
            "cpus": os.cpu_count(),
            "load_average": list(os.getloadavg()),
        },
        "seconds": {"data": round(t_data, 1), "train": round(t_train, 1), "suggest": round(sug.seconds, 2)},
        "recovery": rec,
        "summary": sug.summary(),
        "speed": {
            "suggest_images_per_second": round(len(sug.images) / sug.seconds, 2),
            "suggest_ms_per_image": round(per_image_ms, 2),
            "prediction_path_ms_per_image": round(1e3 * sug.network_seconds / max(1, n_ok), 2),
            "forward_decode_ms_per_image": fwd["total_ms"],
            "forward_ms": fwd["forward_ms"],
            "suggest_over_forward_decode": round(per_image_ms / fwd["total_ms"], 2),
        },
        "work": str(work),
    }
    if a.json:
        print(json.dumps(res, indent=1))
        return
    print(json.dumps(res["setup"]))
    for t, by in rec.items():
        for name, r in by.items():
            print(
                f"iou>{t} {name:5s}: {r['removed']} removed ({r['uncovered']} uncovered) over {r['images']} images; "
                f"recovered {r['recovered']}; uncovered recovered {r['recovered_uncovered']}"
            )
    print(json.dumps(res["speed"]))
    print(json.dumps(res["seconds"]))


if __name__ == "__main__":
    main()
