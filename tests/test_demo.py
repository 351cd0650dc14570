"""``gkdata demo`` end to end: every step's summary number checked against an independent count."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import rerun as rr
from click.testing import CliRunner

from gkcli.gkdata_cli import cli
from gkdata.curation import CurationParams, decide, journal_path, ratios_for_store, read_journal
from gkdata.store import open_store, read_derived, validate_store
from gknet.demo import LEARNED_TOP1, DemoOptions, headline


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("demo") / "run"
    res = CliRunner().invoke(cli, ["demo", "--out", str(out), "-n", "30", "--train-epochs", "3", "--json"])
    assert res.exit_code == 0, res.output
    return out, json.loads(res.stdout)


def test_summary_is_written_and_matches(demo: tuple[Path, dict]) -> None:
    out, summary = demo
    assert json.loads((out / "summary.json").read_text()) == summary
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
    from gknet.predict import _params, load_model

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
    s.close()
    assert tr["train_objects"] == len(train_objects) and ev["objects"] == len(objects) > 0
    assert (
        ev["unseen_objects"] == len(objects - train_objects) == len(objects)
    )  # object-wise: none of them seen
    again = evaluate_model(model, ds, params=_params(ck, True), height=float(ck["height"]))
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


def test_text_output_ends_with_the_headline(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        cli, ["demo", "--out", str(tmp_path / "d"), "-n", "8", "--train-epochs", "0"], env={"COLUMNS": "300"}
    )
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert summary["verdict"] == "not_trained" and "train" not in summary["steps"]
    assert res.output.rstrip().splitlines()[-1] == summary["headline"]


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
