"""``gkdata demo`` end to end: every step's summary number checked against an independent count."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import rerun as rr
from click.testing import CliRunner

from gkcli.gkdata_cli import cli
from gkdata.curation import CurationParams, decide, journal_path, ratios_for_store, read_journal
from gkdata.schemas import load_schema, validate
from gkdata.store import open_store, read_derived, validate_store
from gknet.demo import LEARNED_TOP1, DemoOptions, headline
from gknet.demo_view import PNG_WIDTH

_TEXT: dict[str, str] = {}  # the demo fixture's terminal output


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """The demo as a user runs it (text output, an 80-column terminal); its summary.json."""
    out = tmp_path_factory.mktemp("demo") / "run"
    res = CliRunner().invoke(
        cli, ["demo", "--out", str(out), "-n", "30", "--train-epochs", "3"], env={"COLUMNS": "80"}
    )
    assert res.exit_code == 0, res.output
    _TEXT["out"] = res.output
    return out, json.loads((out / "summary.json").read_text())


def test_summary_is_written_and_matches(demo: tuple[Path, dict]) -> None:
    out, summary = demo
    assert validate(summary, load_schema("demo-summary")) == []
    assert summary["format"] == "jacquard" and set(summary["steps"]) >= {
        "synth",
        "ingest",
        "build_ajd",
        "render_gt",
        "eval_oracle",
    }
    d = DemoOptions()
    assert summary["options"] == {
        "images": 30,
        "seed": 0,
        "size": d.size,
        "views": d.views,
        "train_epochs": 3,
        "train_input": d.train_input,
        "train_arch": d.train_arch,
        "train_lr": d.train_lr,
        "train_lr_drop": d.train_lr_drop,
        "train_batch": d.train_batch,
    }


def test_synth_and_ingest_numbers(demo: tuple[Path, dict]) -> None:
    out, summary = demo
    manifest = json.loads((out / "synth" / "manifest.json").read_text())
    st = summary["steps"]
    assert st["synth"]["images"] == len(manifest["images"]) == 30
    assert st["synth"]["defects"] == sum(1 for i in manifest["images"] if i["defect"]) > 0
    s = open_store(out / "jacquard.h5")
    assert st["ingest"]["samples"] == len(s) == 30
    assert (
        st["ingest"]["grasps"]
        == sum(len(x.grasps) for x in s)
        == sum(i["grasps"] for i in manifest["images"])
    )
    assert sorted(s.keys) == sorted(i["key"] for i in manifest["images"])
    s.close()
    assert validate_store(out / "jacquard.h5") == []


def test_build_ajd_numbers_and_review_answers(demo: tuple[Path, dict]) -> None:
    out, summary = demo
    b = summary["steps"]["build_ajd"]
    manifest = json.loads((out / "synth" / "manifest.json").read_text())
    defect = {i["key"]: i["defect"] for i in manifest["images"]}
    table, cached = ratios_for_store(out / "jacquard.h5")
    assert cached  # build-ajd cached the ratios in the source store
    rules = {d.key: d for d in decide(table, CurationParams())}
    assert b["rule_keep"] == sum(d.decision == "keep" for d in rules.values())
    assert b["rule_drop"] == sum(d.decision == "drop" for d in rules.values())
    assert b["rule_pending"] == sum(d.decision == "pending" for d in rules.values())
    # the queue was answered from the manifest: a defect rejected with its kind, a clean image kept
    eff = read_journal(journal_path(out / "jacquard.h5")).effective
    assert set(eff) == {k for k, d in rules.items() if d.decision == "pending"}
    for k, e in eff.items():
        assert e.reviewer == "manifest"
        assert (e.decision, e.reason) == (("reject", defect[k]) if defect[k] else ("keep", None))
    # the AJD store holds the rule keeps and the reviewer keeps, nothing pending
    ajd = open_store(out / "ajd.h5")
    want = {k for k, d in rules.items() if d.decision == "keep"} | {
        k for k, e in eff.items() if e.decision == "keep"
    }
    assert (
        set(ajd.keys) == want
        and b["kept"] == len(want)
        and b["kept"] + b["dropped"] == 30
        and b["pending"] == 0
    )
    size = summary["options"]["size"]
    assert all(ajd[k].rgb.shape == (size, size, 3) for k in ajd.keys)
    ajd.close()
    # precision / recall of the rules (not kept by a rule) against the planted defects
    flagged = {k for k, d in rules.items() if d.decision != "keep"}
    bad = {k for k, v in defect.items() if v}
    assert b["precision"] == pytest.approx(len(flagged & bad) / len(flagged))
    assert b["recall"] == pytest.approx(len(flagged & bad) / len(bad))
    # a defect that got into the AJD store was kept by the rule (ratio > 0.8), never by the review
    assert b["defects_kept"] == len(bad & want) == sum(v["kept"] for v in b["defects_by_kind"].values())
    assert all(rules[k].decision == "keep" for k in bad & want)
    assert validate_store(out / "ajd.h5") == []


def test_render_and_oracle_numbers(demo: tuple[Path, dict]) -> None:
    out, summary = demo
    r, e = summary["steps"]["render_gt"], summary["steps"]["eval_oracle"]
    arrays, attrs = read_derived(out / "ajd.h5", "targets")
    assert r["samples"] == len(arrays["keys"]) == summary["steps"]["build_ajd"]["kept"]
    assert r["grasps"] == int(arrays["num_grasps"].sum()) and r["kept"] == int(arrays["offsets"][-1])
    assert r["kept"] + r["dropped_collision"] + r["duplicate_keypoints"] + r["dropped_outside"] == r["grasps"]
    assert r["duplicate_keypoints"] == int(arrays["duplicate_keypoints"].sum()) and r[
        "dropped_collision"
    ] == int(arrays["dropped_collision"].sum())
    assert r["distinct_grasps"] == r["kept"] + r["dropped_collision"]
    assert r["collision_drop_rate"] == pytest.approx(r["dropped_collision"] / max(1, r["distinct_grasps"]))
    assert e["samples"] == r["samples"] and e["top1_accuracy"] >= 0.99 and e["top5_accuracy"] >= 0.99
    # ground truth and oracle at the size the network is trained at
    size = summary["options"]["train_input"]
    assert attrs["settings"]["input_size"] == [size, size] and e["input_size"] == size


def test_recording_holds_a_sample_with_ground_truth(demo: tuple[Path, dict]) -> None:
    out, summary = demo
    paths = {c.entity_path for c in rr.chunk.RrdReader(summary["recording"]).stream()}
    first = open_store(out / "ajd.h5").keys[0]
    for part in ("rgb", "grasps", "gt/heatmaps", "gt/kept_grasps", "keypoints/lm"):
        assert f"/ajd/{first}/{part}" in paths


def test_train_and_eval_numbers(demo: tuple[Path, dict]) -> None:
    from gknet.checkpoint import load_checkpoint
    from gknet.data import GraspDataset, Normalization
    from gknet.evaluate import evaluate_model
    from gknet.predict import decode_params, load_model

    out, summary = demo
    o = summary["options"]
    tr, ev = summary["steps"]["train"], summary["steps"]["eval"]
    ck = load_checkpoint(tr["checkpoint"])
    assert (
        tr["epochs"] == 3
        and ck["epoch"] == tr["best_epoch"]
        and ck["arch"]["arch"] == tr["arch"] == o["train_arch"]
    )
    cfg = ck["config"]
    assert (cfg["lr"], cfg["batch_size"], cfg["input_size"], cfg["lr_steps"]) == (
        o["train_lr"],
        o["train_batch"],
        o["train_input"],
        [max(1, 3 - o["train_lr_drop"])],
    )
    ajd = out / "ajd.h5"
    size = o["train_input"]
    train_keys = GraspDataset(ajd, split="train", input_size=size).keys
    assert tr["train_samples"] == len(train_keys) and tr["steps"] == 3 * -(
        -len(train_keys) // o["train_batch"]
    )
    model, ck = load_model(tr["checkpoint"])
    ds = GraspDataset(
        ajd, split=ev["split"], input_size=size, norm=Normalization.from_dict(ck["normalization"])
    )
    assert not set(ds.keys) & set(train_keys)  # evaluated on objects never trained on
    s = open_store(ajd)
    train_objects, objects = {s.object_id(k) for k in train_keys}, {s.object_id(k) for k in ds.keys}
    # the jaw size predictions get: the train split's mean h, times its letterbox scale (input / image side)
    hs = np.concatenate([s[k].grasps[:, 3] * (size / max(s[k].rgb.shape[:2])) for k in train_keys])
    assert ck["input_height"] == pytest.approx(float(hs.mean()), rel=1e-5)
    s.close()
    assert tr["train_objects"] == len(train_objects) and ev["objects"] == len(objects) > 0
    assert (
        ev["unseen_objects"] == len(objects - train_objects) == len(objects)
    )  # object-wise: none of them seen
    again = evaluate_model(model, ds, params=decode_params(ck, True), height=float(ck["height"]))
    assert ev["samples"] == again["samples"] == len(ds)
    assert ev["top1_accuracy"] == again["top1_accuracy"] and ev["top5_accuracy"] == again["top5_accuracy"]


def test_headline_states_the_result(demo: tuple[Path, dict]) -> None:
    _, summary = demo
    ev = summary["steps"]["eval"]
    top1 = ev["top1_accuracy"]
    want = "learned" if top1 >= LEARNED_TOP1 else "learning" if top1 >= 0.5 else "not_learned"
    assert summary["verdict"] == want
    assert (
        f"top-1 {100 * top1:.0f} % on {ev['samples']} images of {ev['objects']} objects it never saw in training"
        in summary["headline"]
    )
    assert headline(summary["steps"], DemoOptions()) == (summary["verdict"], summary["headline"])


def _steps(top1: float | None, *, samples: int = 24, objects: int = 6, unseen: int = 6) -> dict:
    ev = {
        "split": "test",
        "samples": samples,
        "objects": objects,
        "unseen_objects": unseen,
        "top1_accuracy": top1,
    }
    if top1 is None:
        ev = {"split": None, "samples": 0, "objects": 0, "unseen_objects": 0, "top1_accuracy": None}
    return {"eval_oracle": {"top1_accuracy": 1.0}, "train": {"epochs": 10}, "eval": ev}


def test_headline_words_for_each_outcome() -> None:
    o = DemoOptions()
    assert headline(_steps(22 / 24), o) == (
        "learned",
        "GKNet learned to grasp unseen objects: top-1 92 % on 24 images of 6 objects it never saw in training.",
    )
    assert headline(_steps(0.85), o)[0] == "learned" and headline(_steps(0.8499), o)[0] == "learning"
    v, text = headline(_steps(0.6), o)
    assert (
        v == "learning"
        and text
        == "GKNet is learning, not there yet after 10 epochs: top-1 60 % on 24 images of 6 objects it never saw in training."
    )
    v, text = headline(_steps(0.1), o)
    assert v == "not_learned" and text.startswith(
        "GKNet has not learned the task yet after 10 epochs: top-1 10 %"
    )
    assert f"the defaults train {o.train_epochs} epochs on {o.n} images" in text
    v, text = headline(_steps(0.9, unseen=2), o)  # image-wise splits: say how many objects were really unseen
    assert v == "learned" and "on 24 images of 6 objects (2 of them never seen in training)" in text
    assert (
        headline(_steps(None), o)[0] == "no_test"
        and "no objects were left to test it on" in headline(_steps(None), o)[1]
    )
    steps = _steps(0.9)
    del steps["train"], steps["eval"]
    assert headline(steps, o) == (
        "not_trained",
        "No training (--train-epochs 0): the ground truth itself scores top-1 100 % "
        "through GKNet's decoder and metric (the ceiling).",
    )


def test_text_output_ends_with_the_headline_and_json_is_the_summary(
    demo: tuple[Path, dict], tmp_path: Path
) -> None:
    _, summary = demo
    assert " ".join(_TEXT["out"].split()).endswith(summary["headline"])  # rich wraps it at 80 columns
    res = CliRunner().invoke(
        cli, ["demo", "--out", str(tmp_path / "d"), "-n", "8", "--train-epochs", "0", "--json"]
    )
    assert res.exit_code == 0, res.output
    untrained = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert json.loads(res.stdout) == untrained
    assert untrained["verdict"] == "not_trained" and "train" not in untrained["steps"]
    assert validate(untrained, load_schema("demo-summary")) == []
    # no training: the picture says so, and the recording has no curves
    paths = {c.entity_path for c in rr.chunk.RrdReader(untrained["recording"]).stream()}
    assert not any(p.startswith("/demo/") for p in paths)
    assert cv2.imread(untrained["picture"]).shape[1] == PNG_WIDTH


def _epochs_csv(out: Path) -> list[dict[str, str]]:
    import csv

    with open(out / "run" / "epochs.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_training_prints_a_line_per_epoch_with_loss_and_val_top1(demo: tuple[Path, dict]) -> None:
    """No silent gap through training: one line per epoch, the numbers of the run's epochs.csv."""
    import re

    out, _ = demo
    lines = [ln for ln in _TEXT["out"].splitlines() if re.match(r"^\s+epoch \d+/3: ", ln)]
    rows = _epochs_csv(out)
    assert len(lines) == len(rows) == 3
    for ln, row in zip(lines, rows):
        m = re.search(r"epoch (\d+)/3: loss ([0-9.]+), val top-1 ([0-9.]+) %", ln)
        assert m is not None, ln
        assert int(m[1]) == int(row["epoch"])
        assert float(m[2]) == pytest.approx(float(row["train_loss"]), abs=1e-4)
        assert float(m[3]) == pytest.approx(100 * float(row["val_top1"]), abs=0.05)
    start = _TEXT["out"].index("[6/7] gknet train")
    assert start < _TEXT["out"].index(lines[0]) < _TEXT["out"].index("[7/7] gknet eval")


def test_recording_has_the_test_predictions_and_the_training_curves(demo: tuple[Path, dict]) -> None:
    out, summary = demo
    ev = summary["steps"]["eval"]
    rows: dict[str, int] = {}
    curves: dict[str, list[float]] = {}
    for ch in rr.chunk.RrdReader(summary["recording"]).stream():
        rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
        if ch.entity_path.startswith("/demo/train/"):
            rb = ch.to_record_batch()
            col = next(n for n in rb.schema.names if n.startswith("Scalars"))
            curves.setdefault(ch.entity_path, []).extend(v[0] for v in rb.column(col).to_pylist())
    for part in ("rgb", "annotations", "prediction", "key"):  # one row per test image
        assert rows[f"/demo/test/{part}"] == ev["samples"] > 0
    csv_rows = _epochs_csv(out)
    assert curves["/demo/train/loss"] == pytest.approx([float(r["train_loss"]) for r in csv_rows], rel=1e-5)
    assert curves["/demo/train/val_top1"] == pytest.approx(
        [100 * float(r["val_top1"]) for r in csv_rows], abs=1e-4
    )


def test_picture_shows_the_curves_and_the_test_images(demo: tuple[Path, dict]) -> None:

    out, summary = demo
    assert summary["picture"] == str(out / "demo.png")
    img = cv2.cvtColor(cv2.imread(summary["picture"]), cv2.COLOR_BGR2RGB)
    ev = summary["steps"]["eval"]
    shown = min(12, ev["samples"])
    # width fixed; room for the curves (240 px) and a row of 160 px thumbnails per 6 images
    assert img.shape[1] == PNG_WIDTH and img.shape[0] >= 240 + 160 * -(-shown // 6)
    hits = round(ev["top1_accuracy"] * ev["samples"])

    def has(rgb: tuple[int, int, int]) -> bool:
        return bool((np.abs(img.astype(int) - rgb).sum(axis=2) < 30).any())

    assert has((225, 30, 30)) == (hits < ev["samples"])  # a red miss drawn iff there is a miss
    assert has((30, 170, 30)) == (hits > 0)  # a green hit iff there is a hit
    assert has((230, 120, 0))  # the loss curve
    assert img.std() > 20  # not a blank page


def test_timing_is_reported_with_cpu_seconds_and_load(demo: tuple[Path, dict]) -> None:
    import os

    _, summary = demo
    t = summary["timing"]
    assert 0 < t["cpu_seconds"] and 0 < t["wall_seconds"] <= summary["seconds"] + 1.0
    assert t["cores_busy"] == pytest.approx(t["cpu_seconds"] / t["wall_seconds"], abs=0.01)
    assert t["cpu_seconds"] <= t["wall_seconds"] * t["cpus"] * 1.05 + 1 and t["cpus"] == os.cpu_count()
    assert len(t["load_start"]) == len(t["load_end"]) == 3
    flat = " ".join(_TEXT["out"].split())
    assert f"time: {t['wall_seconds']:.0f} s wall, {t['cpu_seconds']:.0f} s CPU" in flat
    assert f"load average {t['load_start'][0]:.1f} at the start" in flat


def test_hints_run_and_the_default_folder_is_ignored(demo: tuple[Path, dict]) -> None:
    import os
    import shlex

    _, summary = demo
    line = next(ln for ln in _TEXT["out"].splitlines() if ln.startswith("or open the recording with: "))
    cmd = shlex.split(line.removeprefix("or open the recording with: "))
    assert cmd[-1] == summary["recording"]
    exe = Path(cmd[0])
    assert exe.is_absolute() and exe.is_file() and os.access(exe, os.X_OK)
    assert cmd[1:3] == ["-m", "rerun"] if exe.name.startswith("python") else exe.name == "rerun"
    assert f"see the run: {summary['picture']}" in _TEXT["out"]
    ignore = (Path(__file__).resolve().parent.parent / ".gitignore").read_text().split()
    assert DemoOptions().out in {p.strip("/") for p in ignore}


def test_printed_numbers_say_what_they_mean(demo: tuple[Path, dict]) -> None:
    flat = " ".join(_TEXT["out"].split())
    assert (
        "lost to collisions: on the 32 x 32 output map a grasp whose lm or rm pixel a kept grasp already uses"
        in flat
    )
    assert "(share of the images they did not keep outright that carry a defect)" in flat
    assert "(share of the defects they caught" in flat


@pytest.mark.slow
def test_the_default_demo_learns(tmp_path: Path) -> None:
    """The README's main job with its defaults: GKNet must work on objects it never saw."""
    import time

    t = time.perf_counter()
    res = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path / "d"), "--json"])
    seconds = time.perf_counter() - t
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    ev = summary["steps"]["eval"]
    assert ev["split"] == "test" and ev["samples"] >= 20 and ev["unseen_objects"] == ev["objects"] >= 5
    assert ev["top1_accuracy"] >= LEARNED_TOP1 and summary["verdict"] == "learned", (
        summary["headline"],
        seconds,
    )
    assert summary["headline"].startswith("GKNet learned to grasp unseen objects: top-1 ")


def test_refuses_a_non_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "x").write_text("keep me")
    res = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path)])
    assert res.exit_code == 3 and "exists and is not empty" in res.output
    assert (tmp_path / "x").read_text() == "keep me"


def test_cli_defaults_are_the_measured_recipe() -> None:
    """`gkdata demo`'s defaults are DemoOptions' (the recipe BENCHMARKS.md measured)."""
    params = {p.name: p.default for p in cli.commands["demo"].params}
    d = DemoOptions()
    assert (params["n"], params["seed"], params["train_epochs"], params["out"], params["fmt"]) == (
        d.n,
        d.seed,
        d.train_epochs,
        d.out,
        d.fmt,
    )


def test_report_reads_the_demos_run_as_it_is(demo: tuple[Path, dict]) -> None:
    """The demo writes its held-out evaluation as `gknet eval --checkpoint` does, so `gknet report`
    shows the user's own number without a second evaluation (issue 29 point 11)."""
    from gkcli.gknet_cli import cli as gknet

    out, summary = demo
    ev = summary["steps"]["eval"]
    written = json.loads((out / "run" / f"eval-{ev['split']}.json").read_text())
    assert validate(written, load_schema("eval-summary")) == []
    assert written["top1_accuracy"] == ev["top1_accuracy"] and written["samples"] == ev["samples"]
    rows = (out / "run" / f"eval-{ev['split']}.jsonl").read_text().splitlines()
    assert len(rows) == ev["samples"] and sum(json.loads(r)["top1"] for r in rows) == round(
        ev["top1_accuracy"] * ev["samples"]
    )
    res = CliRunner().invoke(gknet, ["report", str(out / "run"), "--json"])
    assert res.exit_code == 0, res.output
    assert f"{ev['top1_accuracy']}" in res.output or f"{100 * ev['top1_accuracy']:.1f}" in res.output
