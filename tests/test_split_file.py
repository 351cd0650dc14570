"""--split-file (gknet train / cv / eval): a split given in a file is used exactly (the keys trained
on, validated on and evaluated are the file's), a fold file reproduces its folds in cv, bad files
give one line and exit 2, and folds are called object-wise only when they are. Also eval's
per-sample rows: each image's top-k grasps with their scores, from which the metric recomputes
the row's hits; eval --json prints the summary only.

A tiny synthetic Cornell store (6 images, 3 objects of 2 views), dla34-tiny at 64 px, 1 epoch."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from gkcli.gknet_cli import cli
from gkdata.geometry import grasp_correct
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.splits import SplitFileError, read_split_file, split_file_parts, split_kind
from gkdata.store import open_store
from gkdata.synth import SynthOptions, synth_dataset

TINY = ["--arch", "dla34-tiny", "--input-size", "64", "--epochs", "1", "--batch-size", "2", "--lr", "1e-3"]
TINY += ["--device", "cpu"]


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("splitfile")
    src = root / "src"
    synth_dataset(SynthOptions("cornell", 6, str(src), seed=6, size=96, views=2))
    for z in src.rglob("z.txt"):
        z.unlink()
    ingest(
        IngestOptions("cornell", str(src), str(root / "objects.h5"), object_map=str(src / "object_map.txt"))
    )
    # the workaround the issue saw: an object map giving every image an object of its own
    own = root / "own_objects.txt"
    own.write_text(
        "".join(f"{line.split()[0]} obj-{line.split()[0]}\n" for line in open(src / "object_map.txt"))
    )
    ingest(IngestOptions("cornell", str(src), str(root / "single.h5"), object_map=str(own)))
    return {"objects": root / "objects.h5", "single": root / "single.h5", "root": root}


def _objects(store: Path) -> dict[str, str]:
    s = open_store(store)
    try:
        return {k: str(s.object_id(k)) for k in s.keys}
    finally:
        s.close()


def _write(path: Path, doc: Any) -> Path:
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def _kval(key: str) -> bool:
    """The documented val rule of a fold file, computed here from sha256 itself: a key is val when
    the first 8 bytes of sha256("kval:key:KEY") as a fraction of 2**64 are under 0.1."""
    return int.from_bytes(hashlib.sha256(f"kval:key:{key}".encode()).digest()[:8], "big") / 2**64 < 0.1


# -- the file's forms and the rules, without training --------------------------------------------


def test_the_three_forms_and_their_parts(stores: dict[str, Path], tmp_path: Path) -> None:
    objs = _objects(stores["objects"])
    keys = list(objs)  # pcd0100 .. pcd0105, store order
    order = [(k, objs[k]) for k in keys]
    p = _write(tmp_path / "p.json", {"val": ["pcd0101"], "test": ["pcd0105", "pcd0103"]})
    rec = read_split_file(p, keys)
    assert rec["form"] == "parts" and rec["sha256"] == hashlib.sha256(p.read_bytes()).hexdigest()
    parts = split_file_parts(rec, order)
    # train left out: every store key in no other part, in store order; test in the file's order
    assert parts == {
        "train": ["pcd0100", "pcd0102", "pcd0104"],
        "val": ["pcd0101"],
        "test": ["pcd0105", "pcd0103"],
        "unused": [],
    }
    given = _write(tmp_path / "g.json", {"train": ["pcd0104", "pcd0100"], "test": ["pcd0102"]})
    parts = split_file_parts(read_split_file(given, keys), order)
    assert parts == {
        "train": ["pcd0104", "pcd0100"],
        "val": [],
        "test": ["pcd0102"],
        "unused": ["pcd0101", "pcd0103", "pcd0105"],
    }
    text = _write(tmp_path / "t.txt", "# peer's test images\n  pcd0102 \n\npcd0100\r\n")
    rec = read_split_file(text, keys)
    assert rec["form"] == "test-list" and rec["test"] == ["pcd0102", "pcd0100"]
    assert split_file_parts(rec, order)["train"] == ["pcd0101", "pcd0103", "pcd0104", "pcd0105"]
    folds = [["pcd0100", "pcd0101", "pcd0102"], ["pcd0103", "pcd0104"]]
    f = _write(tmp_path / "f.json", {"folds": folds})
    rec = read_split_file(f, keys)
    assert validate(json.loads(f.read_text()), load_schema("split-file")) == []
    for i in (0, 1):
        parts = split_file_parts(rec, order, fold=i)
        others = folds[1 - i]
        assert parts["test"] == folds[i] and parts["unused"] == ["pcd0105"]
        assert parts["val"] == [k for k in others if _kval(k)] and parts["train"] == [
            k for k in others if not _kval(k)
        ]


def test_folds_are_object_wise_only_when_they_are(stores: dict[str, Path]) -> None:
    objs = _objects(stores["objects"])  # pcd0100/1, pcd0102/3, pcd0104/5 share an object
    assert (
        split_kind([["pcd0100", "pcd0101"], ["pcd0102", "pcd0103", "pcd0104", "pcd0105"]], objs) == "object"
    )
    assert split_kind([["pcd0100", "pcd0102"], ["pcd0101", "pcd0103"]], objs) == "image"  # objects split
    single = _objects(stores["single"])
    assert split_kind([["pcd0100", "pcd0101"], ["pcd0102"]], single) == "image"  # one image per object
    assert split_kind([["pcd0100"], ["pcd0101"]], {"pcd0100": "a"}) == "image"  # a key without an object id
    # the workaround: object-wise folds over an object map of one image per object are
    # called image-wise (the line is said before any training; stop there)
    from gknet.cv import run_cv

    said: list[str] = []

    class Stop(Exception):
        pass

    def say(m: str) -> None:
        said.append(m)
        if m.startswith("cross-validation:"):
            raise Stop

    with pytest.raises(Stop):
        run_cv(
            stores["single"],
            out=stores["root"] / "cv-single",
            folds=2,
            mode="object",
            say=say,
            settings={"arch": "dla34-tiny", "input_size": 64},
        )
    assert said[-1].startswith(
        "cross-validation: 2 image-wise folds (every object has one image) of 6 samples"
    )


BAD: list[tuple[str, Any, str, str]] = [
    (
        "unknown",
        {"test": ["pcd0100", *[f"nope{i}" for i in range(7)]]},
        "unknown_keys",
        "7 of its 8 keys are not samples of .*'nope0', 'nope1', 'nope2', 'nope3', 'nope4' ... and 2 more",
    ),
    (
        "two_parts",
        {"train": ["pcd0100", "pcd0101"], "test": ["pcd0101"]},
        "duplicate",
        "'pcd0101' is in both train and test",
    ),
    ("twice", {"test": ["pcd0100", "pcd0100"]}, "duplicate", "'pcd0100' is twice in test"),
    ("two_folds", {"folds": [["pcd0100"], ["pcd0102", "pcd0100"]]}, "duplicate", "in both fold 0 and fold 1"),
    ("not_json", '{"train": ["pcd0100",]}', "form", r":1:\d+: the split file is not valid JSON"),
    ("array", '["pcd0100"]', "form", "must be an object"),
    ("member", {"train": ["pcd0100"], "tests": []}, "form", "unknown: 'tests'"),
    ("one_fold", {"folds": [["pcd0100"]]}, "form", "at least two lists"),
    ("not_a_key", {"test": ["pcd0100", 3]}, "form", r'"test"\[1\] must be a sample key'),
    ("empty_list", "# nothing\n\n", "empty", "holds no keys"),
    ("spaces", "pcd0100 pcd0101\n", "form", ":1: .*holds a space"),
    (
        "no_train",
        {"test": ["pcd0100", "pcd0101", "pcd0102", "pcd0103", "pcd0104", "pcd0105"]},
        "empty",
        "leaves no key to train on",
    ),
]


@pytest.mark.parametrize(("name", "doc", "kind", "message"), BAD, ids=[b[0] for b in BAD])
def test_a_bad_split_file_is_one_line_and_exit_2(
    stores: dict[str, Path], tmp_path: Path, name: str, doc: Any, kind: str, message: str
) -> None:
    import re

    from gknet.training.config import split_file_settings

    path = _write(tmp_path / f"{name}.json", doc)
    with pytest.raises(SplitFileError, match=message) as err:
        split_file_settings(str(path), str(stores["objects"]), {})
    assert err.value.kind == kind
    out = tmp_path / "run"
    r = CliRunner().invoke(
        cli, ["train", "--store", str(stores["objects"]), "--split-file", str(path), *TINY, "--out", str(out)]
    )
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and re.search(message, lines[0]) and not out.exists()


def test_bad_split_files_in_cv_and_eval(stores: dict[str, Path], tmp_path: Path) -> None:
    folder = tmp_path / "a-folder"
    folder.mkdir()
    parts = _write(tmp_path / "parts.json", {"test": ["pcd0100"]})
    mixed = _write(tmp_path / "mixed.json", {"folds": [["pcd0100", "pcd0102"], ["pcd0101", "pcd0103"]]})
    store = str(stores["objects"])
    cases = [
        (["cv", "--store", store, "--split-file", str(folder)], "is a folder, not a regular file"),
        (["cv", "--store", store, "--split-file", str(parts)], "gknet cv needs a fold file"),
        (
            ["cv", "--store", store, "--split-file", str(mixed), "--folds", "3"],
            "holds 2 folds, --folds 3 asked",
        ),
        (
            ["cv", "--store", store, "--split-file", str(mixed), "--mode", "object"],
            "its folds are not object-wise",
        ),
        (
            ["train", "--store", store, "--split-file", str(mixed), "--fold", "2"],
            "--fold must be 0 .. 1, got 2",
        ),
        (["train", "--store", store, "--split-file", str(parts), "--folds", "3"], "leave --folds out"),
        (["train", "--store", store, "--split-file", str(mixed), "--fold-mode", "object"], "not object-wise"),
    ]
    for args, message in cases:
        r = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "o")])
        lines = r.stderr.strip().splitlines()
        assert r.exit_code == 2 and len(lines) == 1 and message in lines[0], (args, r.output)
        assert not (tmp_path / "o").exists()


# -- a given split trains, validates and evaluates on exactly the file's keys ---------------------


@pytest.fixture(scope="module")
def trained(stores: dict[str, Path]) -> dict[str, Any]:
    root = stores["root"]
    split = _write(
        root / "peer.json",
        {"train": ["pcd0103", "pcd0100"], "val": ["pcd0104"], "test": ["pcd0105", "pcd0101"]},
    )
    r = CliRunner().invoke(
        cli,
        [
            "train",
            "--store",
            str(stores["objects"]),
            "--split-file",
            str(split),
            *TINY,
            "--out",
            str(root / "run"),
        ],
    )
    assert r.exit_code == 0, r.output
    return {"split": split, "run": root / "run", "output": r.output}


def test_training_uses_the_files_keys_and_records_the_file(
    stores: dict[str, Path], trained: dict[str, Any]
) -> None:
    from gknet.checkpoint import load_checkpoint
    from gknet.data import compute_normalization

    split, run = trained["split"], trained["run"]
    assert (
        f"split: {split} (train 2 / val 1 / test 2); 1 store keys in no part, not used, image-wise"
        in trained["output"]
    )
    assert "2 train / 1 val images" in trained["output"]
    cfg = json.loads((run / "config.json").read_text())
    assert validate(cfg, load_schema("train-config")) == []
    rec = cfg["split_file"]
    assert rec["sha256"] == hashlib.sha256(split.read_bytes()).hexdigest() and rec["path"] == str(split)
    assert (rec["train"], rec["val"], rec["test"], rec["folds"]) == (
        ["pcd0103", "pcd0100"],
        ["pcd0104"],
        ["pcd0105", "pcd0101"],
        None,
    )
    assert cfg["image_wise_split"] is True  # pcd0100 / pcd0101 share an object across train and test
    ck = load_checkpoint(run / "last.pt")
    # the whitening and the evaluation height are those of exactly the file's two training images
    s = open_store(stores["objects"])
    try:
        h = np.concatenate([s.read(k, "grasps")["grasps"][:, 3] for k in ("pcd0103", "pcd0100")]).mean()
    finally:
        s.close()
    assert ck["height"] == pytest.approx(float(h), rel=1e-6)
    norm = compute_normalization(str(stores["objects"]), ["pcd0103", "pcd0100"], input_size=64)
    every = compute_normalization(str(stores["objects"]), None, input_size=64, image_wise_split=True)
    assert ck["normalization"]["mean"] == pytest.approx(list(norm.mean))
    assert ck["normalization"]["mean"] != pytest.approx(list(every.mean))  # the check tells them apart


def test_eval_uses_the_checkpoints_split_file_or_the_one_given(
    stores: dict[str, Path], trained: dict[str, Any], tmp_path: Path
) -> None:
    ck = str(trained["run"] / "last.pt")
    store = str(stores["objects"])
    base = ["eval", "--checkpoint", ck, "--store", store, "--speed-runs", "0"]
    for extra, want in (
        ([], ["pcd0105", "pcd0101"]),  # the checkpoint's own file, its test part, in the file's order
        (["--split", "val"], ["pcd0104"]),
    ):
        jl = tmp_path / "rows.jsonl"
        r = CliRunner().invoke(cli, [*base, *extra, "--per-sample", str(jl), "--json"])
        assert r.exit_code == 0, r.output
        assert [json.loads(x)["key"] for x in jl.read_text().splitlines()] == want
        rep = json.loads(r.stdout)
        assert rep["split_file"]["path"] == str(trained["split"])
        assert rep["split"].endswith(
            f"(split: {trained['split']} (train 2 / val 1 / test 2); 1 store keys in no part, not used)"
        )
    other = _write(tmp_path / "other.txt", "pcd0102\npcd0100\n")
    jl = tmp_path / "other.jsonl"
    r = CliRunner().invoke(cli, [*base, "--split-file", str(other), "--per-sample", str(jl)])
    assert r.exit_code == 0, r.output
    assert [json.loads(x)["key"] for x in jl.read_text().splitlines()] == ["pcd0102", "pcd0100"]
    assert f"split: {other} (train 4 / val 0 / test 2)" in " ".join(r.output.split())
    bad = _write(tmp_path / "bad.json", {"test": ["missing-key"]})
    r = CliRunner().invoke(cli, [*base, "--split-file", str(bad), "--per-sample", str(jl)])
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1 and "'missing-key'" in r.stderr


# -- cv: a fold file's folds, exactly -------------------------------------------------------------


def test_cv_reproduces_the_folds_of_a_fold_file(stores: dict[str, Path], tmp_path: Path) -> None:
    # object-disjoint folds of unequal size (the hash would give others), pcd0105 left out
    folds = [["pcd0103", "pcd0102"], ["pcd0100", "pcd0101", "pcd0104"]]
    f = _write(tmp_path / "folds.json", {"folds": folds})
    out = tmp_path / "cv"
    r = CliRunner().invoke(
        cli,
        [
            "cv",
            "--store",
            str(stores["objects"]),
            "--split-file",
            str(f),
            *TINY[:8],
            "--device",
            "cpu",
            "--speed-runs",
            "0",
            "--out",
            str(out),
        ],
    )
    assert r.exit_code == 0, r.output
    assert "cross-validation: 2 object-wise folds of 6 samples" in r.output
    assert f"split: {f} (2 folds of 2 / 3 test keys; 1 store keys in no fold, not used)" in r.output
    assert f"split: {f} (fold 0 of 2: train" in r.output and f"split: {f} (fold 1 of 2: train" in r.output
    assert "mean +- std over 2 of 2 object-wise folds" in r.output
    doc = json.loads((out / "cv.json").read_text())
    assert validate(doc, load_schema("cv")) == []
    assert doc["split_file"] == {"path": str(f), "sha256": hashlib.sha256(f.read_bytes()).hexdigest()}
    assert (doc["folds"], doc["mode"], doc["folds_kind"]) == (2, "object", "object")
    assert [fr["test_keys"] for fr in doc["fold_results"]] == folds
    for i, fr in enumerate(doc["fold_results"]):
        cfg = json.loads((Path(fr["run"]) / "config.json").read_text())
        assert cfg["split_file"]["folds"] == folds and (cfg["folds"], cfg["fold"]) == (2, i)
        assert fr["train_samples"] + fr["val_samples"] == len(folds[1 - i]) and fr["test_samples"] == len(
            folds[i]
        )


# -- eval's per-sample rows: the top-k grasps with their scores ------------------------------------


def _check_rows(rows: list[dict[str, Any]], store: Path, height: float, k: int) -> None:
    """Each row validates, holds min(k, predictions) grasps (scores best first), and the metric on
    its first grasp (and on any of its first five) gives the row's hit flags, with and without the
    orientation filter."""
    s = open_store(store)
    try:
        for row in rows:
            assert validate(row, load_schema("eval-row")) == [], row
            gts = s.read(row["key"], "grasps")["grasps"]
            for suffix in ("", "_no_filter"):
                g = np.asarray(row[f"top_grasps{suffix}"], np.float32).reshape(-1, 5)
                sc = row[f"top_scores{suffix}"]
                assert len(g) == len(sc) == min(k, row[f"predictions{suffix}"])
                assert sc == sorted(sc, reverse=True)
                assert np.allclose(g[:, 3], height)  # h is the evaluation height
                assert np.all((g[:, 4] >= -np.pi / 2) & (g[:, 4] < np.pi / 2))
                hit = bool(len(g)) and bool(grasp_correct(g[0], gts, h=height))
                assert hit == row[f"top1{suffix}"]
                if k >= 5:
                    assert any(bool(grasp_correct(x, gts, h=height)) for x in g[:5]) == row[f"top5{suffix}"]
    finally:
        s.close()


def test_rows_hold_the_top_k_grasps_the_metric_scored(stores: dict[str, Path]) -> None:
    """A model whose outputs are the ground truth's (gknet.oracle), so most top-1 grasps hit: the
    hit flags recomputed from the rows' grasps are the rows' (hits and misses both)."""
    import torch

    from gkdata.geometry import affine_grasps
    from gkdata.render import render_targets
    from gknet.data import GraspDataset
    from gknet.decode import PRESETS
    from gknet.evaluate import evaluate_model
    from gknet.oracle import oracle_outputs

    store = str(stores["objects"])
    ds = GraspDataset(store, None, input_size=64, num_classes=18)
    s = open_store(store)
    try:
        targets = [
            render_targets(
                affine_grasps(s.read(k, "grasps")["grasps"], ds.load(i)["matrix"].numpy()), ds.settings
            )
            for i, k in enumerate(ds.keys)
        ]
    finally:
        s.close()

    class Oracle(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.i = 0

        def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
            out = oracle_outputs(targets[self.i : self.i + len(x)])
            self.i += len(x)
            return out

    height = 20.0
    rep = evaluate_model(Oracle(), ds, params=PRESETS["cornell"], height=height, batch_size=1, top_k=5)
    rows = rep["per_sample"]
    assert len(rows) == 6 and any(r["top1"] for r in rows) and sum(r["predictions"] for r in rows) > 6
    _check_rows(rows, stores["objects"], height, 5)


def test_eval_per_sample_has_the_top_k_and_json_is_the_summary(
    stores: dict[str, Path], trained: dict[str, Any], tmp_path: Path
) -> None:
    jl = tmp_path / "rows.jsonl"
    args = ["eval", "--checkpoint", str(trained["run"] / "last.pt"), "--store", str(stores["objects"])]
    r = CliRunner().invoke(
        cli, [*args, "--speed-runs", "0", "--per-sample", str(jl), "--top-k", "3", "--json"]
    )
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert "per_sample" not in rep and validate(rep, load_schema("eval-summary")) == []
    assert rep == json.loads(Path(rep["summary_file"]).read_text())  # what --json prints is the summary file
    rows = [json.loads(x) for x in jl.read_text().splitlines()]
    assert [x["key"] for x in rows] == ["pcd0105", "pcd0101"] and rep["samples"] == 2
    _check_rows(rows, stores["objects"], rep["height"], 3)
    assert any(x["predictions"] >= 3 for x in rows)  # the untrained network gives grasps, 3 of them kept
    r = CliRunner().invoke(cli, [*args, "--speed-runs", "0", "--per-sample", str(jl), "--top-k", "0"])
    assert r.exit_code == 0 and all("top_grasps" not in json.loads(x) for x in jl.read_text().splitlines())
