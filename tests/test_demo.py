"""``gkdata demo`` end to end: every step's summary number checked against an independent count."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import rerun as rr
from click.testing import CliRunner

from cli.gkdata_cli import cli
from gkdata.curate import CurationParams, decide, ratios_for_store
from gkdata.journal import journal_path, read_journal
from gkdata.store import open_store, read_derived, validate_store


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("demo") / "run"
    res = CliRunner().invoke(cli, ["demo", "--out", str(out), "-n", "30", "--train-epochs", "3", "--json"])
    assert res.exit_code == 0, res.output
    return out, json.loads(res.stdout)


def test_summary_is_written_and_matches(demo: tuple[Path, dict]) -> None:
    out, summary = demo
    assert json.loads((out / "summary.json").read_text()) == summary
    assert summary["format"] == "jacquard" and set(summary["steps"]) >= {"synth", "ingest", "build_ajd", "render_gt", "eval_oracle"}


def test_synth_and_ingest_numbers(demo: tuple[Path, dict]) -> None:
    out, summary = demo
    manifest = json.loads((out / "synth" / "manifest.json").read_text())
    st = summary["steps"]
    assert st["synth"]["images"] == len(manifest["images"]) == 30
    assert st["synth"]["defects"] == sum(1 for i in manifest["images"] if i["defect"]) > 0
    s = open_store(out / "jacquard.h5")
    assert st["ingest"]["samples"] == len(s) == 30
    assert st["ingest"]["grasps"] == sum(len(x.grasps) for x in s) == sum(i["grasps"] for i in manifest["images"])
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
    want = {k for k, d in rules.items() if d.decision == "keep"} | {k for k, e in eff.items() if e.decision == "keep"}
    assert set(ajd.keys) == want and b["kept"] == len(want) and b["kept"] + b["dropped"] == 30 and b["pending"] == 0
    assert all(ajd[k].rgb.shape == (512, 512, 3) for k in ajd.keys)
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
    assert r["duplicate_keypoints"] == int(arrays["duplicate_keypoints"].sum()) and r["dropped_collision"] == int(arrays["dropped_collision"].sum())
    assert r["distinct_grasps"] == r["kept"] + r["dropped_collision"]
    assert r["collision_drop_rate"] == pytest.approx(r["dropped_collision"] / max(1, r["distinct_grasps"]))
    assert e["samples"] == r["samples"] and e["top1_accuracy"] >= 0.99 and e["top5_accuracy"] >= 0.99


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
    tr, ev = summary["steps"]["train"], summary["steps"]["eval"]
    ck = load_checkpoint(tr["checkpoint"])
    assert tr["epochs"] == 3 and ck["epoch"] == tr["best_epoch"] and ck["arch"]["arch"] == "dla34-tiny"
    ajd = out / "ajd.h5"
    train_keys = GraspDataset(ajd, split="train", input_size=128).keys
    assert tr["train_samples"] == len(train_keys) and tr["steps"] == 3 * -(-len(train_keys) // 8)
    model, ck = load_model(tr["checkpoint"])
    ds = GraspDataset(ajd, split=ev["split"], input_size=128, norm=Normalization.from_dict(ck["normalization"]))
    assert not set(ds.keys) & set(train_keys)  # evaluated on objects never trained on
    again = evaluate_model(model, ds, params=_params(ck, True), height=float(ck["height"]))
    assert ev["samples"] == again["samples"] == len(ds)
    assert ev["top1_accuracy"] == again["top1_accuracy"] and ev["top5_accuracy"] == again["top5_accuracy"]


def test_refuses_a_non_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "x").write_text("keep me")
    res = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path)])
    assert res.exit_code == 3 and "exists and is not empty" in res.output
    assert (tmp_path / "x").read_text() == "keep me"
