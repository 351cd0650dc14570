"""gknet report under damaged inputs, on small stores, and at 80 columns (issue 25 point 9, issue 29
points 8 and 11).

- cv.json, eval summaries and config.json are read capped (gkdata.inputs) and checked against
  their schemas (accuracies are fractions in [0, 1]) before use; a cross-validation's mean and
  standard deviation must be those of its folds (within gknet.report.CV_TOLERANCE). A bad file is
  one line naming the file and the field, exit 3.
- Every result given is shown: beside the paper's row where one fits (held-out test results),
  else under "your runs" with its split named; a run without an evaluation gets a command that
  works on it.
- Tables read at 80 columns with nothing cut; --json holds the full values.
"""

from __future__ import annotations

import json
import re
import shlex
import statistics
from pathlib import Path

import pytest
from click.testing import CliRunner
from factories import write_jacquard

from gkcli.gknet_cli import cli
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.store import open_store
from gknet.data import split_keys
from gknet.report import CV_TOLERANCE, build_report

METRICS = ("top1", "top1_no_filter", "top5", "top5_no_filter", "fps")


def _summary(run: Path, arch: str, classes: int, split: str, top1: float, nof: float, fps: float) -> dict:
    return {
        "format": "gknet-eval-summary",
        "format_version": "1.0",
        "samples": 40,
        "selected": 40,
        "unusable": [],
        "top1_accuracy": top1,
        "top5_accuracy": min(1.0, top1 + 0.01),
        "top1_accuracy_no_filter": nof,
        "top5_accuracy_no_filter": min(1.0, nof + 0.01),
        "height": 20.0,
        "height_source": "checkpoint (mean h of its training split)",
        "mode": "checkpoint",
        "checkpoint": str(run / "best.pt"),
        "store": "s.h5",
        "split": split,
        "arch": {"arch": arch, "num_classes": classes},
        "epoch": 3,
        "speed": {
            "device": "a test CPU with a rather long name, 2 threads",
            "runs": 5,
            "forward_ms": 1.0,
            "decode_ms": 1.0,
            "total_ms": 2.0,
            "fps": fps,
            "input_size": 512,
        },
        "per_sample_file": str(run / f"eval-{split}.jsonl"),
    }


def _run(root: Path, name: str, arch: str, *, split: str = "test", top1=0.9512, nof=0.9344, fps=12.5) -> Path:
    run = root / name
    run.mkdir()
    cfg = {"arch": arch, "num_classes": 36, "preset": "ajd", "image_wise_split": False, "folds": 0}
    (run / "config.json").write_text(json.dumps(cfg))
    doc = _summary(run, arch, 36, split, top1, nof, fps)
    assert validate(doc, load_schema("eval-summary")) == []
    (run / f"eval-{split}.json").write_text(json.dumps(doc))
    return run


def _cv_doc(out: Path, top1s: list[float]) -> dict:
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
    return {
        "format": "gknet-cv",
        "format_version": "1.0",
        "store": "ajd.h5",
        "folds": len(folds),
        "mode": "image",
        "recipe": None,
        "overrides": {},
        "arch": "resnet18",
        "dataset": "ajd",
        "device": "test CPU",
        "config": {"arch": "resnet18", "preset": "ajd", "num_classes": 36},
        "finished": True,
        "fold_results": folds,
        "mean": {k: statistics.mean(f[k] for f in folds) for k in METRICS},
        "std": {k: statistics.stdev(f[k] for f in folds) for k in METRICS},
    }


def _report(*args: str, env: dict | None = None) -> tuple[int, str]:
    r = CliRunner(env=env or {"COLUMNS": "80"}).invoke(cli, ["report", *args])
    return r.exit_code, r.output


# -- damaged files: one line, exit 3, the file and the field named ---------------------------------


def _write(path: Path, doc: object) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def _cv_cases(tmp_path: Path) -> dict[str, tuple[object, str]]:
    good = _cv_doc(tmp_path, [0.96, 0.97, 0.95])
    assert validate(good, load_schema("cv")) == []

    def changed(fn) -> dict:
        doc = json.loads(json.dumps(good))
        fn(doc)
        return doc

    return {
        "text in the mean": (changed(lambda d: d["mean"].update(top1="abc")), "/mean/top1"),
        "a list": ([good], "/: "),
        "deep nesting": ("[" * 100_000, "nests too deeply"),
        "a percentage in a fold": (
            changed(lambda d: d["fold_results"][1].update(top1=57)),
            "/fold_results/1/top1",
        ),
        "a percentage in the mean": (changed(lambda d: d["mean"].update(top1=57)), "/mean/top1"),
        "a mean that is not the folds'": (changed(lambda d: d["mean"].update(top1=0.5)), "/mean/top1"),
        "a std that is not the folds'": (changed(lambda d: d["std"].update(fps=0.0)), "/std/fps"),
        "fold numbers twice": (changed(lambda d: d["fold_results"][2].update(fold=0)), "/fold_results"),
        "finished with folds missing": (changed(lambda d: d.update(folds=4)), "/finished"),
        "not JSON": ("{", "not valid JSON"),
    }


def test_each_damaged_cv_json_is_one_line_naming_the_file_and_field(tmp_path: Path) -> None:
    for i, (name, (doc, field)) in enumerate(_cv_cases(tmp_path).items()):
        path = _write(tmp_path / f"cv{i}" / "cv.json", doc)
        code, text = _report(str(path.parent))
        assert code == 3, (name, text)
        assert text.count("\n") == 1 and "Traceback" not in text, (name, text)
        assert f"{path}:" in text and field in text, (name, text)


def test_the_mean_is_checked_against_the_folds_within_the_stated_tolerance(tmp_path: Path) -> None:
    doc = _cv_doc(tmp_path, [0.96, 0.97, 0.95])
    doc["mean"]["top1"] += CV_TOLERANCE / 2  # another writer's rounding: accepted
    p = _write(tmp_path / "ok" / "cv.json", doc)
    assert build_report([p.parent])["results"][0]["metrics"]["top1"] == pytest.approx(96.0, abs=1e-3)
    doc["mean"]["top1"] += CV_TOLERANCE  # now 1.5 tolerances off
    _write(p, doc)
    code, text = _report(str(p.parent))
    assert code == 3 and "/mean/top1" in text and "tolerance 1e-06" in text and "0.96" in text, text


def test_each_damaged_eval_summary_and_config_is_one_line_naming_the_file_and_field(tmp_path: Path) -> None:
    good = _summary(tmp_path, "dla34", 36, "test", 0.9, 0.9, 10.0)
    cases = {
        "a percentage": ({**good, "top1_accuracy": 57}, "/top1_accuracy"),
        "text": ({**good, "top1_accuracy_no_filter": "abc"}, "/top1_accuracy_no_filter"),
        "a list": ([good], "/: "),
        "deep nesting": ("[" * 100_000, "nests too deeply"),
        "top-5 under top-1": ({**good, "top5_accuracy": 0.5}, "/top5_accuracy"),
        "images that do not add up": ({**good, "selected": 41}, "/samples"),
    }
    for i, (name, (doc, field)) in enumerate(cases.items()):
        run = _run(tmp_path, f"r{i}", "dla34")
        path = _write(run / "eval-test.json", doc)
        code, text = _report(str(run))
        assert code == 3 and text.count("\n") == 1 and "Traceback" not in text, (name, text)
        assert f"{path}:" in text and field in text, (name, text)
    config_cases = [([{"arch": "dla34"}], "must be a JSON object"), ({"arch": 5}, "/arch")]
    for i, (doc, field) in enumerate(config_cases):
        run = _run(tmp_path, f"c{i}", "dla34")
        path = _write(run / "config.json", doc)
        code, text = _report(str(run))
        assert code == 3 and text.count("\n") == 1 and f"{path}:" in text and field in text, text


# -- every result is shown; 80 columns ----------------------------------------------------------------


def _no_cut(text: str, width: int) -> None:
    assert "…" not in text and ".." not in text, text
    too_long = [line for line in text.splitlines() if len(line) > width]
    assert not too_long, too_long


def test_tables_read_at_80_columns_with_every_value_whole(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # short folder names, as a user types them
    tmp_path = Path(".")
    a = _run(tmp_path, "dla", "dla34", top1=0.9512, nof=0.9344, fps=12.5)
    b = _run(tmp_path, "vgg", "vgg16", top1=0.9901, nof=0.9777, fps=3.25)
    cv = _write(tmp_path / "cv" / "cv.json", _cv_doc(tmp_path / "cv", [0.96, 0.97, 0.95]))
    c = _run(tmp_path, "tiny", "dla34-tiny", split="all", top1=0.932, nof=0.9, fps=44.0)
    args = [str(a), str(b), str(cv.parent), str(c), "--table", "backbone-ajd"]
    code, text = _report(*args)
    assert code == 0, text
    _no_cut(text, 80)
    rep = build_report([a, b, cv.parent, c], "backbone-ajd")
    # every number of the table is printed whole: ours, the paper's and the difference
    for row in rep["tables"][0]["rows"]:
        for cell in row["cells"].values():
            for key in ("ours", "paper"):
                if cell[key] is not None:
                    assert f"{cell[key]:.2f}" in text, (row["approach"], key)
            if cell["difference"] is not None:
                assert f"{cell['difference']:+.2f}" in text
    assert "95.12" in text and "98.39" in text and "-3.27" in text  # DLA: ours, the paper's, ours - paper
    assert "96.00 ± 1.00" in text  # the cross-validation's mean ± std over its folds
    # the dla34-tiny run evaluated on 'all' is shown under "your runs", its split named
    assert "your runs" in text and "93.20 %" in text and "evaluated on: all" in text
    # --json: the full values
    code, out = _report(*args, "--json")
    rows = {r["arch"]: r for r in json.loads(out)["tables"][0]["rows"]}
    assert rows["dla34"]["cells"]["top1"]["ours"] == pytest.approx(95.12)
    # a wide terminal gets the columns side by side, still nothing cut
    code, wide = _report(*args, env={"COLUMNS": "200"})
    assert code == 0 and len(wide.splitlines()) < len(text.splitlines())
    _no_cut(wide, 200)
    assert any(line.count("ours") == 3 for line in wide.splitlines())


def test_a_result_that_fits_no_paper_row_is_shown_in_your_runs(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    tmp_path = Path(".")
    tiny = _run(tmp_path, "tiny", "dla34-tiny", top1=0.875, nof=0.75, fps=30.0)
    code, text = _report(str(tiny))
    assert code == 0, text
    _no_cut(text, 80)
    assert "your runs" in text and "87.50 %" in text and "75.00 %" in text and "30.00" in text
    assert "dla34-tiny is none of the paper's networks" in " ".join(text.split())
    # a paper network on its test split fills the row; on split 'all' it is apart, the split said
    tables = build_report([_run(tmp_path, "dla-all", "dla34", split="all")])
    assert tables["tables"] == [] and tables["unplaced"][0]["split"] == "all"
    assert "not on held-out test images" in tables["unplaced"][0]["reason"]


# -- a small store: the hint is a command that works, and its result is shown --------------------------


@pytest.mark.slow  # a 1-epoch training of dla34-tiny (~10 s)
def test_the_hint_on_a_run_of_a_small_store_works_and_its_number_is_shown(
    tmp_path: Path, monkeypatch
) -> None:
    from gknet.training import TrainConfig, train

    monkeypatch.chdir(tmp_path)
    tmp_path = Path(".")
    write_jacquard(tmp_path / "src", 2, 2, size=64, seed=0)
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "j.h5")))
    s = open_store(tmp_path / "j.h5")
    try:  # the precondition, from the split itself: this store's test and val splits are empty
        assert [len(split_keys(s, p)) for p in ("train", "val", "test")] == [4, 0, 0]
    finally:
        s.close()
    run = tmp_path / "run"
    cfg = TrainConfig(
        store=str(tmp_path / "j.h5"), out=str(run), arch="dla34-tiny", input_size=64, batch_size=2, epochs=1
    )
    train(cfg, say=lambda *a, **k: None, progress=False)
    code, text = _report(str(run))
    assert code == 3 and text.count("\n") == 1 and "not evaluated yet" in text, text
    cmd = re.search(r"run '(gknet eval [^']+)'", text)
    assert cmd is not None and "--split all" in cmd.group(1), text
    argv = shlex.split(cmd.group(1))[1:]
    r = CliRunner().invoke(cli, [*argv, "--speed-runs", "1"])
    assert r.exit_code == 0, r.output
    summary = json.loads((run / "eval-all.json").read_text())
    code, text = _report(str(run))
    assert code == 0, text
    _no_cut(text, 80)
    assert f"{100 * summary['top1_accuracy']:.2f} %" in text and "evaluated on: all" in text
