"""`gkdata demo`: the whole pipeline on a generated dataset, and a GKNet that works, for 155-190
CPU seconds (85-92 s of wall time on 2 cores at a load of 1.4-1.7; README.md has the figures under
load).

synth -> ingest -> build-ajd (the review queue answered from the manifest, as a reviewer would)
-> render-gt -> gknet eval --oracle -> gknet train (one line per epoch) -> gknet eval on the test
split's objects, never seen in training -> a summary, its one-sentence verdict (:func:`headline`),
``demo.rrd`` (the test images with the model's grasps beside the annotations, the training curves:
:mod:`gknet.demo_view`) and ``demo.png`` (the same, to look at without a viewer). Every step reports
what it did, the run its wall and CPU time and the machine's load (``timing``); the summary's
numbers are checked by the test suite.
"""

from __future__ import annotations

import os
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gkdata.outputs import atomic_path, atomic_write, dumps

__all__ = ["Clock", "DemoOptions", "build_ajd_answered", "run_demo", "train_config"]


@dataclass(frozen=True)
class DemoOptions:
    """What the demo generates and how it trains.

    The defaults are the measured recipe that gets a working model for 155-190 CPU seconds, 85-92 s
    of wall time on 2 lightly loaded CPU cores (BENCHMARKS.md, "gkdata demo"): 600 Jacquard images of 128 px, 2 views per object (300
    objects; the AJD keeps ~465 images, ~370 to train on), dla34-tiny at 128 px, Adam at 3e-3 for
    5 epochs then 3e-4 for 2, batch 8: top-1 ~90 % on the test split's unseen objects.

    Args:
        out: working folder (created). fmt: jacquard or cornell. n: images. seed: seed of the
        generated data and of the training. size: Jacquard image size, px (the AJD store's too).
        views: views per generated object. train_epochs: epochs of training (0: none).
        train_input: network input size, px (the ground truth and the oracle use it too).
        train_arch: architecture (``gknet archs``). train_lr: Adam learning rate. train_lr_drop:
        the rate drops 10x for this many last epochs. train_batch: batch size.
    """

    out: str = "gkdata-demo"
    fmt: str = "jacquard"
    n: int = 600
    seed: int = 0
    size: int = 128
    views: int = 2
    train_epochs: int = 7
    train_input: int = 128
    train_arch: str = "dla34-tiny"
    train_lr: float = 3e-3
    train_lr_drop: int = 2
    train_batch: int = 8


def _synth(
    opts: DemoOptions, out: Path, say: Callable[[str], None], n: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Step 1: synthetic images in ``out/synth``; (the manifest, the step's record)."""
    from gkdata.synth import SynthOptions, synth_dataset

    t = time.perf_counter()
    manifest = synth_dataset(
        SynthOptions(opts.fmt, opts.n, str(out / "synth"), seed=opts.seed, size=opts.size, views=opts.views)
    )
    defects = sum(1 for i in manifest["images"] if i["defect"])
    say(
        f"[1/{n}] synth: {len(manifest['images'])} {opts.fmt} images written to {out / 'synth'} ({defects} with planted defects)"
    )
    return manifest, {
        "images": len(manifest["images"]),
        "defects": defects,
        "seconds": round(time.perf_counter() - t, 2),
    }


def _ingest(opts: DemoOptions, out: Path, say: Callable[[str], None], n: int) -> tuple[Path, dict[str, Any]]:
    """Step 2: the synthetic tree ingested into ``out/<format>.h5``; (its path, the step's record)."""
    from gkdata.ingest import IngestOptions, ingest

    t = time.perf_counter()
    store_path = out / f"{opts.fmt}.h5"
    omap = out / "synth" / "object_map.txt"
    rep = ingest(
        IngestOptions(
            opts.fmt,
            str(out / "synth"),
            str(store_path),
            object_map=str(omap) if opts.fmt == "cornell" else None,
        )
    )
    step = {k: rep[k] for k in ("samples", "skipped", "grasps", "dropped_grasps", "problems")}
    step["seconds"] = round(time.perf_counter() - t, 2)
    say(
        f"[2/{n}] ingest: {rep['samples']} samples, {rep['grasps']} grasps, {rep['dropped_grasps']} rectangles dropped "
        f"and reported, into {store_path}"
    )
    return store_path, step


def _filter(
    opts: DemoOptions,
    store_path: Path,
    out: Path,
    manifest: dict[str, Any],
    say: Callable[[str], None],
    n: int,
) -> tuple[Path, dict[str, Any]]:
    """Step 3: the AJD built from a Jacquard store (skipped for Cornell); (the store evaluated
    from here on, the step's record)."""
    t = time.perf_counter()
    eval_path = store_path
    if opts.fmt == "jacquard":
        eval_path, step = build_ajd_answered(store_path, out, manifest, opts.size)
        say(
            f"[3/{n}] build-ajd: kept {step['kept']}, dropped {step['dropped']} (rules: {step['rule_pending']} pending, "
            f"answered from the manifest); the rules vs the planted defects: precision {step['precision']:.2f} "
            f"(share of the images they did not keep outright that carry a defect), recall {step['recall']:.2f} "
            "(share of the defects they caught; the review catches the rest it is shown)"
        )
    else:
        step = {"skipped": "the AJD filter applies to Jacquard"}
        say(f"[3/{n}] build-ajd: skipped (the AJD filter applies to Jacquard)")
    step["seconds"] = round(time.perf_counter() - t, 2)
    return eval_path, step


def _render_gt(
    eval_path: Path, preset: str, gt_size: int, say: Callable[[str], None], n: int
) -> dict[str, Any]:
    """Step 4: the ground-truth targets at the network's input size, stored as a derived array."""
    from gkdata.render import RenderSettings, render_store
    from gkdata.store import open_store, write_derived

    t = time.perf_counter()
    settings = RenderSettings((gt_size, gt_size), 18 if preset == "cornell" else 36, 4)
    store = open_store(eval_path)
    arrays, attrs = render_store(store, settings)
    store.close()
    write_derived(eval_path, "targets", arrays, attrs)
    rs = attrs["summary"]
    side = gt_size // 4
    say(
        f"[4/{n}] render-gt: {rs['kept']} of {rs['distinct_grasps']} distinct grasps kept after the collision-free mapping "
        f"({100 * rs['collision_drop_rate']:.1f} % lost to collisions: on the {side} x {side} output map a grasp whose "
        f"lm or rm pixel a kept grasp already uses is left out; {rs['duplicate_keypoints']} of {rs['grasps']} grasps "
        "repeat another's keypoints)"
    )
    return dict(rs, seconds=round(time.perf_counter() - t, 2))


def _eval_oracle(
    eval_path: Path, preset: str, gt_size: int, say: Callable[[str], None], n: int
) -> dict[str, Any]:
    """Step 5: the oracle's accuracy (the ceiling the ground truth allows)."""
    from gkdata.store import open_store
    from gknet.evaluate import evaluate_oracle

    t = time.perf_counter()
    ev = evaluate_oracle(open_store(eval_path), preset=preset, input_size=gt_size)
    step = {k: ev[k] for k in ("samples", "top1_accuracy", "top5_accuracy", "height")}
    step["input_size"] = gt_size
    step["seconds"] = round(time.perf_counter() - t, 2)
    say(
        f"[5/{n}] gknet eval --oracle: top-1 {100 * ev['top1_accuracy']:.1f} %, any-of-top-5 {100 * ev['top5_accuracy']:.1f} % "
        f"on {ev['samples']} images at the network's input size {gt_size} px (the ceiling the ground truth allows)"
    )
    return step


def run_demo(
    opts: DemoOptions, *, say: Callable[[str], None] = print, progress: bool = False
) -> dict[str, Any]:
    """Run every step; returns the summary (also written to ``<out>/summary.json``).

    ``say`` gets one line per step and one per training epoch; ``progress`` shows training's
    rich progress bar on a terminal (stderr)."""
    out = Path(opts.out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: exists and is not empty (choose another --out or remove it)")
    out.mkdir(parents=True, exist_ok=True)
    clock = Clock()
    steps: dict[str, Any] = {}
    t0 = time.perf_counter()
    N = 7 if opts.train_epochs > 0 else 5
    manifest, steps["synth"] = _synth(opts, out, say, N)
    store_path, steps["ingest"] = _ingest(opts, out, say, N)
    eval_path, steps["build_ajd"] = _filter(opts, store_path, out, manifest, say, N)
    preset = "cornell" if opts.fmt == "cornell" else "ajd"
    gt_size = opts.train_input  # the ground truth and its ceiling at the size the network sees
    steps["render_gt"] = _render_gt(eval_path, preset, gt_size, say, N)
    steps["eval_oracle"] = _eval_oracle(eval_path, preset, gt_size, say, N)
    per_sample: list[dict[str, Any]] = []
    if opts.train_epochs > 0:
        steps["train"], steps["eval"], per_sample = _train_and_eval(
            eval_path, out, opts, preset, say, N, progress=progress
        )
    verdict, sentence = headline(steps, opts)
    rrd, png = out / "demo.rrd", out / "demo.png"
    _save_views(eval_path, out, rrd, png, per_sample, sentence)
    summary = {
        "out": str(out),
        "format": opts.fmt,
        "options": _options(opts),
        "steps": steps,
        "recording": str(rrd),
        "picture": str(png),
        "verdict": verdict,
        "headline": sentence,
        "seconds": round(time.perf_counter() - t0, 2),
        "timing": clock.read(),
    }
    atomic_write(out / "summary.json", dumps(summary, indent=1))
    return summary


class Clock:
    """Wall and CPU time since it was made (this process's threads and its finished child
    processes, e.g. data-loader workers) and the load average at the start and now."""

    def __init__(self) -> None:
        self.wall, self.cpu, self.children = time.perf_counter(), time.process_time(), self._children()
        self.load = _load()

    @staticmethod
    def _children() -> float:
        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        return r.ru_utime + r.ru_stime

    def read(self) -> dict[str, Any]:
        wall = time.perf_counter() - self.wall
        cpu = time.process_time() - self.cpu + self._children() - self.children
        return {
            "wall_seconds": round(wall, 2),
            "cpu_seconds": round(cpu, 2),
            "cores_busy": round(cpu / wall, 2) if wall > 0 else 0.0,
            "cpus": os.cpu_count() or 1,
            "load_start": self.load,
            "load_end": _load(),
        }


def _load() -> list[float]:
    """The 1, 5 and 15 minute load averages (runnable processes; [] where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return []


def timing_line(t: dict[str, Any]) -> str:
    """The demo's last line before its verdict: wall and CPU seconds and the load they ran at."""
    load = (
        f"; load average {t['load_start'][0]:.1f} at the start, {t['load_end'][0]:.1f} at the end"
        if t["load_start"] and t["load_end"]
        else ""
    )
    return (
        f"time: {t['wall_seconds']:.0f} s wall, {t['cpu_seconds']:.0f} s CPU ({t['cores_busy']:.1f} of "
        f"{t['cpus']} cores busy){load} (1-minute averages: a load above {t['cpus']} means other work shared the cores)"
    )


def train_config(opts: DemoOptions, store_path: Path, run_dir: Path, *, image_wise: bool = False) -> Any:
    """The demo's training recipe (a :class:`gknet.training.TrainConfig`) on ``store_path`` into
    ``run_dir``: ``opts``' arch, input, epochs, lr (10x lower for the last ``train_lr_drop``
    epochs), batch and seed (the seed fixes the initial weights and the batch order), scale
    0.8-1.2 and 10 % shift augmentation."""
    from gknet.training.config import TrainConfig

    return TrainConfig(
        store=str(store_path),
        out=str(run_dir),
        arch=opts.train_arch,
        input_size=opts.train_input,
        epochs=opts.train_epochs,
        lr=opts.train_lr,
        lr_steps=[max(1, opts.train_epochs - opts.train_lr_drop)],
        batch_size=opts.train_batch,
        seed=opts.seed,
        aug_scale=[0.8, 1.2],
        aug_shift=0.1,
        image_wise_split=image_wise,
    )


def _demo_train(
    store_path: Path,
    out: Path,
    opts: DemoOptions,
    image_wise: bool,
    say: Callable[[str], None],
    n_steps: int,
    progress: bool = False,
) -> tuple[dict[str, Any], set[Any]]:
    """Step 6: a short GKNet training (``opts.train_arch``, small input); (its record, the
    training split's objects)."""
    from gkdata.store import open_store
    from gknet.data import split_keys
    from gknet.training.run import train

    t = time.perf_counter()
    cfg = train_config(opts, store_path, out / "run", image_wise=image_wise)
    say(
        f"[6/{n_steps}] gknet train: {opts.train_arch} at {opts.train_input} px for {opts.train_epochs} epochs, "
        "one line per epoch (loss; top-1 on the val split, its own objects):"
    )

    def epoch_line(m: str) -> None:  # train's own lines: only the epoch lines, indented
        if m.startswith("epoch "):
            say(f"      {m}")

    s = train(cfg, say=epoch_line, progress=progress)
    store = open_store(store_path)
    try:
        train_objects = {store.object_id(k) for k in split_keys(store, "train", image_wise=image_wise)}
    finally:
        store.close()
    tr = {
        "arch": opts.train_arch,
        "epochs": s["epochs"],
        "steps": s["steps"],
        "train_samples": s["train_samples"],
        "train_objects": len(train_objects),
        "val_samples": s["val_samples"],
        "best_epoch": s["best"]["epoch"],
        "best_val_top1": s["best"]["value"],
        "parameters": s["parameters"],
        "seconds": round(time.perf_counter() - t, 2),
        "checkpoint": str(out / "run" / "best.pt"),
    }
    best = (
        "no val split"
        if s["best"]["value"] is None
        else f"best val top-1 {100 * s['best']['value']:.1f} % at epoch {s['best']['epoch']}"
    )
    say(
        f"      trained {s['epochs']} epochs ({s['steps']} steps) on {s['train_samples']} images of "
        f"{len(train_objects)} objects in {tr['seconds']:.0f} s, {best} -> {out / 'run' / 'best.pt'}"
    )
    return tr, train_objects


def _heldout(
    store_path: Path, opts: DemoOptions, ck: dict[str, Any], image_wise: bool
) -> tuple[Any, str | None]:
    """The held-out dataset (the test split; val when test is empty) and its split's name, or
    (None, None) when both are empty (very few objects)."""
    from gknet.data import GraspDataset, Normalization

    for split in ("test", "val"):
        try:
            ds = GraspDataset(
                store_path,
                split=split,
                input_size=opts.train_input,
                num_classes=int(ck["num_classes"]),
                norm=Normalization.from_dict(ck["normalization"]),
                image_wise_split=image_wise,
            )
        except ValueError:
            continue
        return ds, split
    return None, None


#: the evaluation record of a demo whose held-out splits are empty
_NO_HELDOUT = {
    "split": None,
    "samples": 0,
    "objects": 0,
    "unseen_objects": 0,
    "top1_accuracy": None,
    "top5_accuracy": None,
    "top1_accuracy_no_filter": None,
    "seconds": 0.0,
}


def _train_and_eval(
    store_path: Path,
    out: Path,
    opts: DemoOptions,
    preset: str,
    say: Callable[[str], None],
    n_steps: int,
    *,
    progress: bool = False,
) -> tuple[dict[str, Any], dict[str, Any], list[dict[str, Any]]]:
    """Steps 6 and 7: a short GKNet training and its evaluation on held-out objects (the test
    split; val when test is empty); (train record, eval record, the evaluation's per-image rows
    with each image's best grasp)."""
    from gkdata.store import open_store
    from gknet.evaluate import evaluate_model
    from gknet.predict import decode_params, load_model

    image_wise = preset == "cornell"
    tr, train_objects = _demo_train(store_path, out, opts, image_wise, say, n_steps, progress)
    t = time.perf_counter()
    model, ck = load_model(out / "run" / "best.pt")
    ds, split = _heldout(store_path, opts, ck, image_wise)
    if ds is None:
        say(f"[7/{n_steps}] gknet eval: skipped: no held-out objects (too few images; use a larger -n)")
        return tr, dict(_NO_HELDOUT), []
    store = open_store(store_path)
    try:
        objects = {store.object_id(k) for k in ds.keys}
    finally:
        store.close()
    ev = evaluate_model(
        model, ds, params=decode_params(ck, True), height=float(ck["height"]), keep_predictions=1
    )
    _write_eval(ev, out / "run" / "best.pt", store_path, split, ck)
    e = {
        "split": split,
        "samples": ev["samples"],
        "objects": len(objects),
        "unseen_objects": len(objects - train_objects),
        "top1_accuracy": ev["top1_accuracy"],
        "top5_accuracy": ev["top5_accuracy"],
        "top1_accuracy_no_filter": ev["top1_accuracy_no_filter"],
        "seconds": round(time.perf_counter() - t, 2),
    }
    unseen = (
        "objects never seen in training"
        if e["unseen_objects"] == e["objects"]
        else f"{e['unseen_objects']} of its {e['objects']} objects never seen in training"
    )
    say(
        f"[7/{n_steps}] gknet eval: top-1 {100 * e['top1_accuracy']:.1f} % (without the orientation filter "
        f"{100 * e['top1_accuracy_no_filter']:.1f} %), top-5 {100 * e['top5_accuracy']:.1f} % on the {ev['samples']} "
        f"{split} images ({unseen})"
    )
    return tr, e, ev["per_sample"]


def _write_eval(ev: dict[str, Any], ckpt: Path, store_path: str, split: str, ck: dict[str, Any]) -> None:
    """The held-out evaluation beside the checkpoint as ``gknet eval --checkpoint`` writes it, so
    that ``gknet report`` reads the demo's run as it is."""
    from gknet.checkpoint_eval import write_eval_files

    how = {"mode": "checkpoint", "checkpoint": str(ckpt), "store": str(store_path), "split": split}
    rep = {**ev, **how, "arch": ck["arch"], "epoch": ck.get("epoch"), "height_source": "checkpoint"}
    write_eval_files(rep, ckpt.parent / f"eval-{split}.jsonl", ckpt.parent / f"eval-{split}.json")


#: top-1 on held-out objects from which the demo says GKNet learned the task
LEARNED_TOP1 = 0.85


def headline(steps: dict[str, Any], opts: DemoOptions) -> tuple[str, str]:
    """(verdict, sentence): what the demo showed, in the words it ends with.

    verdict: ``learned`` (top-1 >= :data:`LEARNED_TOP1` on the held-out images), ``learning``
    (>= 0.5), ``not_learned``, ``no_test`` (nothing held out), ``not_trained`` (``train_epochs`` 0).
    """
    if "train" not in steps:
        o = steps["eval_oracle"]
        return "not_trained", (
            f"No training (--train-epochs 0): the ground truth itself scores top-1 "
            f"{100 * o['top1_accuracy']:.0f} % through GKNet's decoder and metric (the ceiling)."
        )
    tr, ev = steps["train"], steps["eval"]
    if ev["split"] is None:
        return "no_test", (
            f"GKNet trained for {tr['epochs']} epochs, but no objects were left to test it on "
            "(too few images: use a larger -n)."
        )
    top1 = ev["top1_accuracy"]
    on = f"{ev['samples']} images of {ev['objects']} objects"
    on += (
        " it never saw in training"
        if ev["unseen_objects"] == ev["objects"]
        else f" ({ev['unseen_objects']} of them never seen in training)"
    )
    pct = f"top-1 {100 * top1:.0f} % on {on}"
    if top1 >= LEARNED_TOP1:
        return "learned", f"GKNet learned to grasp unseen objects: {pct}."
    if top1 >= 0.5:
        return "learning", f"GKNet is learning, not there yet after {tr['epochs']} epochs: {pct}."
    return "not_learned", (
        f"GKNet has not learned the task yet after {tr['epochs']} epochs: {pct} "
        f"(the defaults train {DemoOptions.train_epochs} epochs on {DemoOptions.n} images)."
    )


def _options(opts: DemoOptions) -> dict[str, Any]:
    """What the run was asked for (summary.json ``options``)."""
    return {
        "images": opts.n,
        "seed": opts.seed,
        "size": opts.size,
        "views": opts.views,
        "train_epochs": opts.train_epochs,
        "train_input": opts.train_input,
        "train_arch": opts.train_arch,
        "train_lr": opts.train_lr,
        "train_lr_drop": opts.train_lr_drop,
        "train_batch": opts.train_batch,
    }


def build_ajd_answered(
    store_path: Path, out: Path, manifest: dict[str, Any], size: int
) -> tuple[Path, dict[str, Any]]:
    """Rule decisions, then the pending queue answered from the manifest (a defect -> reject with
    its kind as the reason, a clean image -> keep), then the AJD store."""
    from gkdata.curation import (
        CurationParams,
        JournalWriter,
        build_ajd,
        decide,
        ratios_for_store,
        review_queue,
    )

    ajd = out / "ajd.h5"
    params = CurationParams(size=size)
    defect = {i["key"]: i["defect"] for i in manifest["images"]}
    table, _ = ratios_for_store(store_path)
    rules = decide(table, params)
    queue = review_queue(rules)
    with JournalWriter(store_path, reviewer="manifest") as w:
        for d in queue:
            kind = defect.get(d.key)
            w.record(d.key, "reject" if kind else "keep", reason=kind)
    report, final = build_ajd(store_path, ajd, params)
    flagged = {
        d.key for d in rules if d.decision != "keep"
    }  # rules that did not keep: dropped or sent to review
    bad = {k for k, d in defect.items() if d}
    tp = len(flagged & bad)
    kept_bad = sorted(d.key for d in final if d.decision == "keep" and d.key in bad)
    by_kind: dict[str, dict[str, int]] = {}
    for k in bad:
        e = by_kind.setdefault(str(defect[k]), {"planted": 0, "kept": 0})
        e["planted"] += 1
        e["kept"] += k in kept_bad
    return ajd, {
        "kept": report["kept"],
        "dropped": report["dropped"],
        "pending": report["pending"],
        "rule_keep": sum(d.decision == "keep" for d in rules),
        "rule_drop": sum(d.decision == "drop" for d in rules),
        "rule_pending": len(queue),
        "planted_defects": len(bad),
        "defects_kept": len(kept_bad),
        "defects_by_kind": dict(sorted(by_kind.items())),
        "precision": tp / len(flagged) if flagged else 1.0,
        "recall": tp / len(bad) if bad else 1.0,
        "ratio_histogram": report["ratio_histogram"]["counts"],
    }


def _save_views(
    store_path: Path, out: Path, rrd: Path, png: Path, per_sample: list[dict[str, Any]], title: str
) -> None:
    """demo.rrd (the first sample of the evaluated store with its ground truth, the test images
    with the model's grasps, the training curves: :mod:`gknet.demo_view`) and demo.png."""
    import cv2
    import rerun as rr

    from gkdata import viz
    from gkdata.render import targets_from_compact
    from gkdata.store import open_store, read_derived
    from gknet.demo_view import draw_demo_png, heldout_views, log_demo, read_curves

    curves = read_curves(out / "run") if (out / "run" / "epochs.csv").is_file() else None
    s = open_store(store_path)
    try:
        sample = s[0]
        arrays, attrs = read_derived(s, "targets")
        keys = list(arrays["keys"])
        gt = (targets_from_compact(arrays, attrs, sample.key), arrays["matrix"][keys.index(sample.key)])
        views = heldout_views(s, per_sample)
    finally:
        s.close()
    with atomic_path(rrd) as tmp:  # written whole or not at all
        rec = rr.RecordingStream("gkdata-demo", recording_id=f"demo/{out.name}")
        rec.save(str(tmp))
        try:
            viz.log_sample(rec, sample, store_name=store_path.stem, gt=gt)
            log_demo(rec, views, curves)
            rec.flush()
        finally:
            rec.disconnect()
    ok, buf = cv2.imencode(".png", cv2.cvtColor(draw_demo_png(views, curves, title), cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"{png}: the picture could not be encoded")
    atomic_write(png, buf.tobytes())
