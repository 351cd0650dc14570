"""gknet cv: k-fold cross-validation on a tiny synthetic Cornell store (dla34-tiny, 64 px, 1
epoch): disjoint test folds covering the store, never trained or selected on, mean +- std of the
folds, resumable fold by fold, object-wise folds refused without object ids."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest
from click.testing import CliRunner

from gkcli.gknet_cli import cli
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.store import open_store
from gkdata.synth import SynthOptions, synth_dataset
from gknet.cv import CVError, run_cv
from gknet.training import fold_keys

TINY = {"arch": "dla34-tiny", "input_size": 64, "epochs": 1, "batch_size": 2, "device": "cpu", "lr": 1e-3}


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("cv")
    src = root / "src"
    synth_dataset(SynthOptions("cornell", 12, str(src), seed=6, size=96, views=2))
    for z in src.rglob("z.txt"):  # a download without its object file
        z.unlink()
    ingest(
        IngestOptions("cornell", str(src), str(root / "objects.h5"), object_map=str(src / "object_map.txt"))
    )
    ingest(IngestOptions("cornell", str(src), str(root / "plain.h5")))
    return {"objects": root / "objects.h5", "plain": root / "plain.h5"}


def _keys(store: Path) -> list[str]:
    s = open_store(store)
    try:
        return list(s.keys)
    finally:
        s.close()


@pytest.mark.slow  # ~60 s of CPU: two trainings, four evaluations
def test_cv_trains_and_evaluates_every_fold_and_resumes(stores: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "cv"
    args = ["cv", "--store", str(stores["objects"]), "--folds", "2", "--mode", "object", "--out", str(out)]
    tiny = [
        "--arch",
        "dla34-tiny",
        "--input-size",
        "64",
        "--epochs",
        "1",
        "--batch-size",
        "2",
        "--device",
        "cpu",
    ]
    r = CliRunner().invoke(cli, [*args, *tiny, "--speed-runs", "2"])
    assert r.exit_code == 0, r.output
    assert "mean +- std over 2 of 2 object-wise folds: top-1" in r.output
    doc = json.loads((out / "cv.json").read_text())
    assert validate(doc, load_schema("cv")) == []
    assert doc["finished"] and [f["fold"] for f in doc["fold_results"]] == [0, 1]
    assert doc["overrides"] == {} and doc["recipe"] is None and doc["dataset"] == "cornell"
    tests = [set(f["test_keys"]) for f in doc["fold_results"]]
    assert not tests[0] & tests[1] and tests[0] | tests[1] == set(_keys(stores["objects"]))
    s = open_store(stores["objects"])
    objects = {k: s.object_id(k) for k in s.keys}
    s.close()
    for f, test in zip(doc["fold_results"], tests):
        cfg = json.loads((Path(f["run"]) / "config.json").read_text())
        seen = set(fold_keys(cfg, "train")) | set(fold_keys(cfg, "val"))
        assert not seen & test  # never trained or selected on its test fold
        assert not {objects[k] for k in seen} & {objects[k] for k in test}  # object-wise: no shared object
        assert f["test_samples"] == len(test) and f["fps"] > 0 and f["device"]
    top1 = [f["top1"] for f in doc["fold_results"]]
    assert doc["mean"]["top1"] == pytest.approx(sum(top1) / 2)
    assert doc["std"]["top1"] == pytest.approx(statistics.stdev(top1))
    # gknet report reads the cross-validation
    from gknet.report import load_result

    res = load_result(out)
    assert (res.kind, res.arch, res.dataset, res.split_mode) == ("cv", "dla34-tiny", "cornell", "object")
    assert res.metrics["top1"] == pytest.approx(100 * doc["mean"]["top1"])

    # run again: nothing is redone
    lines: list[str] = []
    again = run_cv(
        stores["objects"],
        out=out,
        folds=2,
        mode="object",
        settings=TINY,
        speed_runs=2,
        say=lines.append,
        progress=False,
    )
    assert sum("done before" in m for m in lines) == 2 and again["fold_results"] == doc["fold_results"]

    # a fold killed before it was recorded resumes from its checkpoint
    partial = {**doc, "fold_results": doc["fold_results"][:1], "finished": False}
    (out / "cv.json").write_text(json.dumps(partial))
    lines.clear()
    run_cv(
        stores["objects"],
        out=out,
        folds=2,
        mode="object",
        settings=TINY,
        speed_runs=2,
        say=lines.append,
        progress=False,
    )
    assert any(m.startswith("fold 0: done before") for m in lines)
    assert any(m.startswith("fold 1: resuming its run") for m in lines)
    assert json.loads((out / "cv.json").read_text())["finished"]

    # the folder of another cross-validation is refused
    with pytest.raises(CVError, match="holds another cross-validation .*mode 'object' there, 'image' asked"):
        run_cv(stores["objects"], out=out, folds=2, mode="image", settings=TINY, say=lines.append)


def test_object_wise_folds_need_object_ids(stores: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(CVError, match="have no object id .*object-wise folds are impossible.*--mode image"):
        run_cv(stores["plain"], out=tmp_path / "x", folds=2, mode="object", settings=TINY)
    r = CliRunner().invoke(
        cli, ["cv", "--store", str(stores["plain"]), "--mode", "object", "--out", str(tmp_path / "y")]
    )
    assert r.exit_code == 2 and "object-wise folds are impossible" in r.output
    assert not (tmp_path / "y").exists()
    with pytest.raises(CVError, match="fold 1 of 3 object-wise folds has 0 test .*use fewer folds"):
        run_cv(stores["objects"], out=tmp_path / "z", folds=3, mode="object", settings=TINY)


def test_summarise_is_the_mean_and_the_sample_std_of_the_folds() -> None:
    from gknet.cv import summarise

    folds = [
        {"top1": 0.9, "top1_no_filter": 0.8, "top5": 1.0, "top5_no_filter": 0.9, "fps": 10.0},
        {"top1": 0.7, "top1_no_filter": 0.6, "top5": 0.9, "top5_no_filter": 0.8, "fps": None},
    ]
    mean, std = summarise(folds)
    assert mean["top1"] == pytest.approx(0.8) and std["top1"] == pytest.approx(0.1414213562)  # sqrt(0.02)
    assert mean["fps"] is None and std["fps"] is None  # a fold without fps: no mean of fps
    mean, std = summarise(folds[:1])
    assert mean["top5"] == 1.0 and std["top5"] is None  # one fold: no spread
