"""gknet report: our results placed in the paper's tables, the paper's numbers beside them.

The placement is checked on run folders written here (a config.json and an eval summary valid
against their schemas); the reading of what the commands really write, on a run trained and
evaluated through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from gkcli.gknet_cli import cli
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.synth import SynthOptions, synth_dataset
from gknet.report import build_report, load_result, paper_tables
from gknet.report_inputs import ReportError
from gknet.training import TrainConfig, train


def _run(
    root: Path, name: str, arch: str, classes: int, *, image_wise: bool, top1: float, nof: float, fps: float
) -> Path:
    run = root / name
    run.mkdir()
    cfg = {
        "arch": arch,
        "num_classes": classes,
        "preset": None,
        "image_wise_split": image_wise,
        "folds": None,
    }
    (run / "config.json").write_text(json.dumps(cfg))
    summary = {
        "format": "gknet-eval-summary",
        "format_version": "1.0",
        "samples": 100,
        "selected": 100,
        "unusable": [],
        "top1_accuracy": top1,
        "top5_accuracy": min(1.0, top1 + 0.01),
        "top1_accuracy_no_filter": nof,
        "top5_accuracy_no_filter": nof,
        "height": 20.0,
        "height_source": "checkpoint (mean h of its training split)",
        "mode": "checkpoint",
        "checkpoint": str(run / "best.pt"),
        "store": "s.h5",
        "split": "test",
        "arch": {"arch": arch, "num_classes": classes},
        "epoch": 20,
        "speed": {
            "device": "test CPU",
            "runs": 5,
            "forward_ms": 1.0,
            "decode_ms": 1.0,
            "total_ms": 2.0,
            "fps": fps,
            "input_size": 256,
        },
        "per_sample_file": str(run / "eval-test.jsonl"),
    }
    assert validate(summary, load_schema("eval-summary")) == []
    (run / "eval-test.json").write_text(json.dumps(summary))
    return run


def test_paper_numbers_are_the_papers_tables() -> None:
    t = paper_tables()["tables"]
    dla = {r["arch"]: r for r in t["backbone-cornell"]["rows"]}["dla34"]
    assert (dla["top1"], dla["top1_no_filter"], dla["fps"]) == (96.9, 96.8, 41.67)
    assert {r["arch"]: r for r in t["backbone-ajd"]["rows"]}["alexnet"]["top1_no_filter"] == 94.53
    assert t["cornell"]["rows"][0]["top1_object"] == 95.7 and t["ajd"]["rows"][0]["top1"] == 98.39
    assert all("Table" in x["source"] for x in t.values())


def test_runs_land_in_their_rows_with_the_difference(tmp_path: Path) -> None:
    a = _run(tmp_path, "dla-img", "dla34", 18, image_wise=True, top1=0.95, nof=0.94, fps=12.5)
    b = _run(tmp_path, "r18-img", "resnet18", 18, image_wise=True, top1=0.97, nof=0.9, fps=30.0)
    c = _run(tmp_path, "dla-obj", "dla34", 18, image_wise=False, top1=0.9, nof=0.9, fps=11.0)
    rep = build_report([a, b, c], "backbone-cornell")
    rows = {r["arch"]: r for r in rep["tables"][0]["rows"]}
    top1 = rows["dla34"]["cells"]["top1"]
    assert top1["ours"] == pytest.approx(95.0) and top1["paper"] == 96.9
    assert top1["difference"] == pytest.approx(-1.9) and top1["from"] == str(a)
    assert rows["dla34"]["cells"]["fps"]["ours"] == 12.5 and rows["dla34"]["device"] == "test CPU"
    assert rows["resnet18"]["cells"]["top1_no_filter"]["difference"] == pytest.approx(90.0 - 95.7)
    assert rows["vgg16"]["cells"]["top1"]["ours"] is None  # the paper's row stays, ours empty
    # the object-wise run is in no row of the image-wise backbone table
    assert [u["path"] for u in rep["unplaced"]] == [str(c)]
    # the Cornell table takes the image-wise run and the object-wise run into one GKNet row
    row = build_report([a, c], "cornell")["tables"][0]["rows"][0]
    assert row["cells"]["top1_image"]["ours"] == pytest.approx(95.0)
    assert row["cells"]["top1_object"]["ours"] == pytest.approx(90.0)
    assert row["cells"]["top1_object"]["difference"] == pytest.approx(90.0 - 95.7)
    # no --table: only the tables our results fill
    names = [t["table"] for t in build_report([a, b, c])["tables"]]
    assert names == ["backbone-cornell", "cornell"]


def test_an_ajd_run_goes_to_the_ajd_tables(tmp_path: Path) -> None:
    run = _run(tmp_path, "ajd", "dla34", 36, image_wise=False, top1=0.9839, nof=0.9699, fps=23.26)
    rep = build_report([run])
    assert [t["table"] for t in rep["tables"]] == ["backbone-ajd", "ajd"]
    cell = rep["tables"][1]["rows"][0]["cells"]["top1"]
    assert cell["ours"] == pytest.approx(98.39) and cell["difference"] == pytest.approx(0.0, abs=1e-9)


def test_folders_without_results_are_named(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReportError, match="neither cv.json"):
        load_result(tmp_path / "empty")
    (tmp_path / "noeval").mkdir()
    (tmp_path / "noeval" / "config.json").write_text(json.dumps({"arch": "dla34", "num_classes": 18}))
    with pytest.raises(ReportError, match=r"not evaluated yet: it holds no checkpoint \(best.pt / last.pt\)"):
        load_result(tmp_path / "noeval")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text("{")
    with pytest.raises(ReportError, match=r"config.json:1:2: the run config is not valid JSON"):
        load_result(tmp_path / "bad")
    with pytest.raises(ReportError, match="unknown table"):
        build_report([], "table-9")
    res = CliRunner().invoke(cli, ["report", str(tmp_path / "empty")])
    assert res.exit_code == 3 and "neither cv.json" in res.stderr


@pytest.mark.slow
def test_report_reads_what_train_and_eval_write(tmp_path: Path) -> None:
    synth_dataset(SynthOptions("jacquard", 10, str(tmp_path / "src"), seed=2, size=64, views=2))
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "j.h5")))
    out = tmp_path / "run"
    cfg = TrainConfig(
        store=str(tmp_path / "j.h5"), out=str(out), arch="dla34-tiny", input_size=64, batch_size=2, epochs=1
    )
    train(cfg, say=lambda *a, **k: None, progress=False)
    r = CliRunner().invoke(
        cli,
        [
            "eval",
            "--checkpoint",
            str(out / "best.pt"),
            "--store",
            str(tmp_path / "j.h5"),
            "--speed-runs",
            "2",
        ],
    )
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "eval-test.json").read_text())
    assert validate(summary, load_schema("eval-summary")) == []
    got = load_result(out)
    assert (got.arch, got.dataset, got.kind) == ("dla34-tiny", "ajd", "run")
    assert got.metrics["top1"] == pytest.approx(100 * summary["top1_accuracy"])
    assert got.metrics["fps"] == summary["speed"]["fps"] and got.device == summary["speed"]["device"]
    res = CliRunner().invoke(cli, ["report", str(out), "--json"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.output)
    assert rep["tables"] == [] and rep["unplaced"][0]["path"] == str(out)  # dla34-tiny is no paper network


def _cv(root: Path, mode: str, top1s: list[float]) -> Path:
    import statistics

    out = root / f"cv-{mode}"
    out.mkdir()
    folds = [
        {
            "fold": i,
            "run": str(out / f"fold-{i}"),
            "test_keys": [f"k{i}"],
            "train_samples": 80,
            "val_samples": 10,
            "test_samples": 20,
            "best_epoch": 20,
            "top1": t,
            "top1_no_filter": t - 0.01,
            "top5": t,
            "top5_no_filter": t,
            "fps": 10.0 + i,
            "device": "test CPU",
        }
        for i, t in enumerate(top1s)
    ]

    def agg(fn: object) -> dict:
        return {
            k: fn([f[k] for f in folds]) for k in ("top1", "top1_no_filter", "top5", "top5_no_filter", "fps")
        }

    cv = {
        "format": "gknet-cv",
        "format_version": "1.0",
        "store": "cornell.h5",
        "folds": len(folds),
        "mode": mode,
        "recipe": "paper-cornell",
        "overrides": {},
        "arch": "dla34",
        "dataset": "cornell",
        "device": "test CPU",
        "config": {"arch": "dla34", "preset": "cornell", "num_classes": 18},
        "finished": True,
        "fold_results": folds,
        "mean": agg(statistics.mean),
        "std": agg(statistics.stdev),
    }
    assert validate(cv, load_schema("cv")) == []
    (out / "cv.json").write_text(json.dumps(cv))
    return out


def test_cross_validations_fill_the_cornell_table_with_mean_and_spread(tmp_path: Path) -> None:
    img = _cv(tmp_path, "image", [0.96, 0.97, 0.95, 0.98, 0.96])
    obj = _cv(tmp_path, "object", [0.90, 0.94, 0.92, 0.93, 0.91])
    run = _run(tmp_path, "dla-obj", "dla34", 18, image_wise=False, top1=0.5, nof=0.5, fps=1.0)
    got = load_result(img)
    assert (got.kind, got.folds, got.split_mode) == ("cv", 5, "image")
    rep = build_report([run, img, obj], "cornell")
    cells = rep["tables"][0]["rows"][0]["cells"]
    assert cells["top1_image"]["ours"] == pytest.approx(96.4)
    assert cells["top1_object"]["ours"] == pytest.approx(92.0)  # the cross-validation, not the single run
    assert cells["top1_object"]["spread"] == pytest.approx(100 * 0.015811, abs=1e-3)
    assert cells["top1_object"]["from"] == str(obj)
    assert cells["top1_object"]["difference"] == pytest.approx(92.0 - 95.7)
    assert [u["path"] for u in rep["unplaced"]] == [str(run)]
