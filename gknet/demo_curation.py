"""``gkdata demo --curation``: the per-grasp curation loop end to end (issue 26, Jacquard V2's
human-in-the-loop), measured against the generator's truth.

1. ``gkdata synth --grasp-defects RATE``: synthetic Jacquard whose grasp lines carry per-grasp
   defects (wrong grasps: moved off the object, turned 90 degrees, openings shrunk, degenerate;
   exact and near repeats; grasps removed), the truth in the manifest. No image-level defects
   (``defect_fraction`` 0): the loop measures what per-grasp curation does alone.
2. ingest, 3. build-ajd (the image review answered keep: nothing image-level is planted),
4. gknet train with the demo's recipe (:func:`gknet.demo.train_config`): the *before* model,
5. ``gkdata check-grasps`` and ``gknet suggest`` (the before model's grasps) on the ingested store,
6. the per-grasp queue answered from the manifest (:mod:`gknet.demo_reviewer`), recorded through
   ``gkdata review --grasps --apply`` (:func:`gkdata.curation.grasp_review.apply_grasp_csv`,
   reviewer ``manifest``, source ``csv``),
7. build-ajd again (the settled drops and additions applied) into ``ajd-curated.h5``,
8. gknet train from the same start (same seed: the same initial weights, the same schedule; the
   same images, so the same batch order) on the curated AJD: the *after* model,
9. both evaluated on the clean test labels of unseen objects: the AJD's test split (objects never
   in training), its annotations without the planted defects (the planted lines left out, the
   removed ones put back: the generator's truth, ingested into ``clean-test.h5``), and on the
   noisy test labels for comparison.

Everything goes into ``OUT/summary.json`` (``schemas/demo-curation-summary.schema.json``).
"""

from __future__ import annotations

import math
import shutil
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from gkdata.outputs import atomic_write, dumps

__all__ = ["CurationDemoOptions", "run_curation_demo", "clean_lines", "WRONG_KINDS"]

#: the planted kinds that make an annotation wrong (a gripper would fail there); the repeats
#: (duplicate, near_duplicate) are counted apart, the removed grasps as missing
WRONG_KINDS = ("off_object", "turned", "shrunk", "degenerate")

STEPS = 9


@dataclass(frozen=True)
class CurationDemoOptions:
    """What the curation demo generates and how it trains (the demo's recipe, shorter: two
    trainings must fit). The defaults: 191-227 CPU seconds for the whole loop (three seeds, measured
    at loads of 4-14 on 2 cores: 391-1015 s of wall time there), ~290 AJD images,
    ~235 to train on, 6 epochs each (4 at 3e-3, 2 at 3e-4), ~30 test images of ~16 unseen objects.

    Args:
        out: working folder (created). n: images (128 px, ``views`` per object). seed: data and
        training seed. grasp_defect_rate: share of grasp lines planted with a per-grasp defect (7
        kinds drawn uniformly, ``gkdata synth --grasp-defects``). train_epochs, train_lr_drop,
        train_input, train_arch, train_lr, train_batch: as :class:`gknet.demo.DemoOptions`.
        top: suggestions per image (``gknet suggest --top``). reviewer: the name the answers are
        recorded under.
    """

    out: str = "gkdata-demo-curation"
    n: int = 300
    seed: int = 0
    size: int = 128
    views: int = 2
    grasp_defect_rate: float = 0.5
    train_epochs: int = 6
    train_lr_drop: int = 2
    train_input: int = 128
    train_arch: str = "dla34-tiny"
    train_lr: float = 3e-3
    train_batch: int = 8
    top: int = 10
    reviewer: str = "manifest"


def _demo_opts(opts: CurationDemoOptions, out: Path) -> Any:
    from gknet.demo import DemoOptions

    return DemoOptions(
        out=str(out),
        n=opts.n,
        seed=opts.seed,
        size=opts.size,
        views=opts.views,
        train_epochs=opts.train_epochs,
        train_input=opts.train_input,
        train_arch=opts.train_arch,
        train_lr=opts.train_lr,
        train_lr_drop=opts.train_lr_drop,
        train_batch=opts.train_batch,
    )


def planted_rates(manifest: dict[str, Any]) -> dict[str, Any]:
    """The defects the manifest records: counts by kind, and the rates: ``wrong`` (share of the
    noisy annotations planted wrong, :data:`WRONG_KINDS`), ``repeated`` (share that are planted
    repeats), ``missing`` (share of the clean grasps removed)."""
    kinds: Counter[str] = Counter()
    lines = missing = 0
    for img in manifest["images"]:
        lines += int(img.get("lines", 0))
        for d in img.get("grasp_defects") or []:
            kinds[d["kind"]] += 1
        missing += len(img.get("missing_grasps") or [])
    wrong = sum(kinds[k] for k in WRONG_KINDS)
    rep = kinds["duplicate"] + kinds["near_duplicate"]
    clean = (
        lines - wrong - rep + missing
    )  # the generator's grasps: the noisy lines less the planted, plus the removed
    return {
        "annotations": lines,
        "clean_grasps": clean,
        "by_kind": dict(sorted(dict(kinds, missing=missing).items())),
        "wrong_rate": wrong / lines if lines else 0.0,
        "repeated_rate": rep / lines if lines else 0.0,
        "missing_rate": missing / clean if clean else 0.0,
    }


def _line(g: list[float]) -> str:
    """A Jacquard grasp line ``x;y;theta_deg;w;jaw`` of grasp values ``(cx, cy, w, h, theta)``."""
    x, y, w, h, t = g
    return f"{x:.5f};{y:.5f};{math.degrees(t):.4f};{w:.4f};{h:.4f}"


def clean_lines(noisy: list[str], img: dict[str, Any]) -> list[str]:
    """The generator's truth for one image: its grasp file's lines (``noisy``, the file as synth
    wrote it) without the lines the manifest ``img`` planted, with the removed grasps put back."""
    bad = {int(d["line"]) for d in img.get("grasp_defects") or []}
    out = [ln for i, ln in enumerate(noisy) if i not in bad]
    return out + [_line(m["grasp"]) for m in img.get("missing_grasps") or []]


def _clean_store(synth: Path, out: Path, manifest: dict[str, Any], keys: list[str]) -> tuple[Path, int]:
    """``out/clean-test.h5``: the images ``keys`` with their clean grasps (:func:`clean_lines`),
    from a copy of their synthetic files; (its path, its grasp lines)."""
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.inputs import read_text

    tree = out / "clean-test"
    by_key = {i["key"]: i for i in manifest["images"]}
    n = 0
    for key in keys:
        img = by_key[key]
        src = synth / img["object_id"]
        dst = tree / img["object_id"]
        dst.mkdir(parents=True, exist_ok=True)
        for f in sorted(src.glob(f"{key}_*")):
            if f.name.endswith("_grasps.txt"):
                text = read_text(f, 1 << 22, what="grasp file")
                lines = clean_lines([ln for ln in text.splitlines() if ln.strip()], img)
                n += len(lines)
                atomic_write(dst / f.name, ("\n".join(lines) + "\n").encode())
            else:
                shutil.copyfile(f, dst / f.name)
    path = out / "clean-test.h5"
    ingest(IngestOptions("jacquard", str(tree), str(path)))
    return path, n


def _train(
    opts: CurationDemoOptions, store: Path, run: Path, say: Callable[[str], None], progress: bool
) -> dict[str, Any]:
    from gknet.demo import train_config
    from gknet.training.run import train

    t = time.perf_counter()

    def epoch_line(m: str) -> None:
        if m.startswith("epoch "):
            say(f"      {m}")

    s = train(train_config(_demo_opts(opts, run.parent), store, run), say=epoch_line, progress=progress)
    return {
        "store": str(store),
        "checkpoint": str(run / "best.pt"),
        "epochs": s["epochs"],
        "steps": s["steps"],
        "train_samples": s["train_samples"],
        "seed": opts.seed,
        "seconds": round(time.perf_counter() - t, 2),
    }


def evaluate_checkpoint(checkpoint: Path, store_path: Path, keys: list[str]) -> dict[str, Any]:
    """Top-1 / top-5 of the checkpoint on the images ``keys`` of ``store_path`` against that
    store's grasps (:func:`gknet.evaluate.evaluate_model`, the evaluation letterbox at the
    checkpoint's input size, its decoder preset, the orientation filter on): ``{"samples",
    "top1_accuracy", "top5_accuracy", "top1_accuracy_no_filter"}``."""
    from gknet.data import GraspDataset, Normalization
    from gknet.decode import PRESETS
    from gknet.evaluate import evaluate_model
    from gknet.predict import load_model

    model, ck = load_model(checkpoint)
    ds = GraspDataset(
        store_path,
        keys=keys,
        input_size=int(ck["input_size"]),
        num_classes=int(ck["num_classes"]),
        norm=Normalization.from_dict(ck["normalization"]),
    )
    ev = evaluate_model(
        model,
        ds,
        params=replace(PRESETS[str(ck.get("preset") or "ajd")], num_classes=int(ck["num_classes"])),
        height=float(ck["height"]),
    )
    return {k: ev[k] for k in ("samples", "top1_accuracy", "top5_accuracy", "top1_accuracy_no_filter")}


def _evaluate(ckpt: Path, clean: Path, noisy: Path, keys: list[str]) -> dict[str, Any]:
    c = evaluate_checkpoint(ckpt, clean, keys)
    nz = evaluate_checkpoint(ckpt, noisy, keys)
    return {
        "samples": c["samples"],
        "top1_clean": c["top1_accuracy"],
        "top5_clean": c["top5_accuracy"],
        "top1_noisy": nz["top1_accuracy"],
    }


def run_curation_demo(
    opts: CurationDemoOptions, *, say: Callable[[str], None] = print, progress: bool = False
) -> dict[str, Any]:
    """Run the loop (module docstring); returns the summary (also ``<out>/summary.json``)."""
    from gkdata.curation import CurationParams, build_ajd
    from gkdata.curation.grasp_checks_store import check_store, write_grasp_checks
    from gkdata.curation.grasp_review import apply_grasp_csv, grasp_queue, load_grasp_review
    from gkdata.grasp_checks import CheckSettings
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.store import open_store
    from gkdata.synth import SynthOptions, synth_dataset
    from gknet.data import split_keys
    from gknet.demo import Clock, build_ajd_answered, timing_line
    from gknet.demo_reviewer import answer_counts, answers_csv, manifest_answers
    from gknet.suggest import run_suggest

    out = Path(opts.out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: exists and is not empty (choose another --out or remove it)")
    out.mkdir(parents=True, exist_ok=True)
    clock = Clock()
    steps: dict[str, Any] = {}

    def step(i: int, text: str) -> None:
        say(f"[{i}/{STEPS}] {text}")

    t = time.perf_counter()
    manifest = synth_dataset(
        SynthOptions(
            "jacquard",
            opts.n,
            str(out / "synth"),
            seed=opts.seed,
            size=opts.size,
            views=opts.views,
            defect_fraction=0.0,
            grasp_defect_rate=opts.grasp_defect_rate,
        )
    )
    rates = planted_rates(manifest)
    steps["synth"] = dict(images=len(manifest["images"]), **rates, seconds=round(time.perf_counter() - t, 2))
    step(
        1,
        f"synth: {opts.n} Jacquard images, {rates['annotations']} annotations: "
        f"{100 * rates['wrong_rate']:.1f} % planted wrong, {100 * rates['repeated_rate']:.1f} % repeated, "
        f"{100 * rates['missing_rate']:.1f} % of the grasps removed (--grasp-defects {opts.grasp_defect_rate})",
    )

    t = time.perf_counter()
    store = out / "jacquard.h5"
    rep = ingest(IngestOptions("jacquard", str(out / "synth"), str(store)))
    steps["ingest"] = {
        "samples": rep["samples"],
        "grasps": rep["grasps"],
        "seconds": round(time.perf_counter() - t, 2),
    }
    step(2, f"ingest: {rep['samples']} samples, {rep['grasps']} grasps into {store}")

    t = time.perf_counter()
    ajd, b = build_ajd_answered(store, out, manifest, opts.size)
    steps["build_ajd"] = {
        "kept": b["kept"],
        "dropped": b["dropped"],
        "seconds": round(time.perf_counter() - t, 2),
    }
    step(
        3,
        f"build-ajd: kept {b['kept']} images, dropped {b['dropped']} (image review answered from the manifest)",
    )

    with open_store(ajd) as s:
        test_keys = split_keys(s, "test")
        test_objects = {s.object_id(k) for k in test_keys}
        train_objects = {s.object_id(k) for k in split_keys(s, "train")}
    step(
        4,
        f"gknet train (before): {opts.train_arch} at {opts.train_input} px, {opts.train_epochs} epochs, seed {opts.seed}, on {ajd.name}:",
    )
    before = _train(opts, ajd, out / "run-before", say, progress)

    t = time.perf_counter()
    with open_store(store) as s:
        checks = check_store(s, CheckSettings())
    write_grasp_checks(store, checks)
    flagged = int(sum(int(f.sum()) for f in checks.flags.values()))
    sugg = run_suggest(before["checkpoint"], store, top=opts.top)
    summ = sugg.summary()
    steps["check_suggest"] = {
        "grasps_flagged": flagged,
        "suggestion_summary": summ,
        "seconds": round(time.perf_counter() - t, 2),
    }
    step(
        5,
        f"check-grasps: {flagged} findings over {len(checks.ids)} grasps; gknet suggest --top {opts.top}: {_sugg_text(summ)}",
    )

    t = time.perf_counter()
    review = load_grasp_review(store, suggestions=True)
    queue = grasp_queue(review, opts.reviewer)
    rows = manifest_answers(manifest, queue, opts.reviewer, iou=float(sugg.settings["iou"]))
    csv_path = out / "grasp-answers.csv"
    atomic_write(csv_path, answers_csv(rows).encode())
    res = apply_grasp_csv(str(store), csv_path, opts.reviewer, suggestions=True)
    work = answer_counts(rows)
    work.update(
        queued_images=len(queue),
        recorded=res.recorded,
        bad_rows=len(res.bad),
        planted_wrong_not_shown=_not_shown(manifest, rows),
        csv=str(csv_path),
        seconds=round(time.perf_counter() - t, 2),
    )
    steps["review"] = work
    d = work["decisions"]
    step(
        6,
        f"review --grasps --apply {csv_path.name} (reviewer {opts.reviewer}, answered from the manifest): "
        f"{work['images_shown']} images shown, {work['grasps_answered']} grasps: keep {d['keep']}, drop {d['drop']}, "
        f"add {d['add']}, suggestions rejected {d['reject_suggestion']}",
    )
    if res.bad or res.held:
        raise RuntimeError(f"the reviewer's CSV was not recorded whole: {(res.bad + res.held)[0]}")

    t = time.perf_counter()
    curated = out / "ajd-curated.h5"
    report, _ = build_ajd(store, curated, CurationParams(size=opts.size))
    steps["rebuild_ajd"] = {
        "kept": report["kept"],
        "grasp_edits": report["grasp_edits"],
        "seconds": round(time.perf_counter() - t, 2),
    }
    step(
        7,
        f"build-ajd again into {curated.name}: kept {report['kept']} images; grasp edits {_edits_text(report['grasp_edits'])}",
    )

    step(8, f"gknet train (after): the same start (seed {opts.seed}, schedule) on {curated.name}:")
    after = _train(opts, curated, out / "run-after", say, progress)

    t = time.perf_counter()
    clean, clean_n = _clean_store(out / "synth", out, manifest, test_keys)
    ev_b = _evaluate(Path(before["checkpoint"]), clean, ajd, test_keys)
    ev_a = _evaluate(Path(after["checkpoint"]), clean, ajd, test_keys)
    gain = ev_a["top1_clean"] - ev_b["top1_clean"]
    steps["eval"] = {
        "clean_store": str(clean),
        "test_images": len(test_keys),
        "test_objects": len(test_objects),
        "unseen_objects": len(test_objects - train_objects),
        "clean_grasps": clean_n,
        "seconds": round(time.perf_counter() - t, 2),
    }
    step(
        9,
        f"gknet eval on the clean test labels of {len(test_keys)} images of {len(test_objects)} unseen objects: "
        f"top-1 before {100 * ev_b['top1_clean']:.1f} %, after {100 * ev_a['top1_clean']:.1f} % "
        f"({100 * gain:+.1f} points; on the noisy labels {100 * ev_b['top1_noisy']:.1f} -> {100 * ev_a['top1_noisy']:.1f} %)",
    )
    summary = {
        "out": str(out),
        "mode": "curation",
        "options": {k: getattr(opts, k) for k in CurationDemoOptions.__dataclass_fields__ if k != "out"},
        "steps": steps,
        "runs": {"before": dict(before, **ev_b), "after": dict(after, **ev_a)},
        "gain_top1": gain,
        "timing": clock.read(),
    }
    say(timing_line(summary["timing"]))
    atomic_write(out / "summary.json", dumps(summary, indent=1))
    return summary


def _not_shown(manifest: dict[str, Any], rows: list[tuple[str, str, str, str, str]]) -> int:
    """Planted wrong or repeated annotations the queue never showed (no rule flagged them, the
    model supported them): they stay in the curated store."""
    shown = {(r[0], r[1]) for r in rows}
    return sum(
        (img["key"], d["id"]) not in shown
        for img in manifest["images"]
        for d in img.get("grasp_defects") or []
    )


def _sugg_text(s: dict[str, Any]) -> str:
    return (
        f"{s['images_unmatched']} images no prediction matches, {s['annotations_unsupported']} annotations "
        f"unsupported, {s['missing_label_candidates']} missing-label candidates"
    )


def _edits_text(e: dict[str, Any]) -> str:
    return f"{e['dropped']} grasps dropped, {e['added']} added in {e['images']} images"
