"""``gkdata demo --curation``: the manifest-answering reviewer against a hand-made queue (fast),
and the loop end to end at small sizes (slow): the after-run trained on the curated store (the
dropped grasps gone, the added ones there), the summary valid."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from gkdata.curation.grasp_review import GraspImage, GraspItem
from gkdata.grasp_ids import grasp_ids
from gkdata.schemas import load_schema, validate
from gkdata.store import open_store
from gknet.demo_curation import clean_lines, planted_rates
from gknet.demo_reviewer import NOT_MISSING, answer_counts, answers_csv, manifest_answers


def _item(key: str, gid: str, kind: str, i: int, v: tuple, findings: tuple = (), score: float | None = None):
    return GraspItem(key, gid, kind, i, tuple(float(x) for x in v), findings, score, None)  # type: ignore[arg-type]


def _image(key: str, items: list[GraspItem]) -> GraspImage:
    z = np.zeros((0, 5), np.float32)
    return GraspImage(key, z, [], {}, z, np.zeros(0, np.float32), items)


def test_the_manifest_reviewer_answers_exactly_the_planted_grasps() -> None:
    # image k1: annotation a clean (flagged unsupported), b planted turned, c an exact repeat;
    # a grasp removed at (50, 50); suggestions: s1 on it (IoU 1), s2 on it too but scored lower
    # (the removed grasp is added once), s3 far from it. Image k2: a clean annotation flagged by a rule.
    manifest = {
        "images": [
            {
                "key": "k1",
                "lines": 3,
                "grasp_defects": [
                    {"kind": "turned", "line": 1, "id": "bbb"},
                    {"kind": "duplicate", "line": 2, "id": "aaa~2", "of": 0},
                ],
                "missing_grasps": [{"id": "mmm", "grasp": [50.0, 50.0, 20.0, 10.0, 0.0]}],
            },
            {"key": "k2", "lines": 1, "grasp_defects": [], "missing_grasps": []},
        ]
    }
    k1 = _image(
        "k1",
        [
            _item("k1", "aaa", "annotation", 0, (20, 20, 20, 10, 0), ("unsupported",)),
            _item("k1", "bbb", "annotation", 1, (30, 30, 20, 10, 1.5), ("jaw_on_object",)),
            _item("k1", "aaa~2", "annotation", 2, (20, 20, 20, 10, 0), ("near_duplicate",)),
            _item("k1", "s2", "suggestion", 1, (51, 50, 20, 10, 0.02), score=0.8),
            _item("k1", "s1", "suggestion", 0, (50, 50, 20, 10, 0), score=0.9),
            _item("k1", "s3", "suggestion", 2, (100, 100, 20, 10, 1.0), score=0.95),
        ],
    )
    k2 = _image("k2", [_item("k2", "ccc", "annotation", 0, (60, 60, 20, 10, 0), ("off_object",))])
    rows = manifest_answers(manifest, [k1, k2], "manifest", iou=0.2)
    assert rows == [
        ("k1", "aaa", "keep", "", "manifest"),
        ("k1", "bbb", "drop", "jaw_on_object", "manifest"),  # turned trips jaw_on_object
        ("k1", "aaa~2", "drop", "near_duplicate", "manifest"),
        ("k1", "s2", "drop", NOT_MISSING, "manifest"),  # the removed grasp went to s1, scored higher
        ("k1", "s1", "add", "", "manifest"),
        ("k1", "s3", "drop", NOT_MISSING, "manifest"),
        ("k2", "ccc", "keep", "", "manifest"),  # flagged, but not planted: a reviewer keeps it
    ]
    c = answer_counts(rows)
    assert c["images_shown"] == 2 and c["grasps_answered"] == 7
    assert c["decisions"] == {"keep": 2, "drop": 2, "add": 1, "reject_suggestion": 2}
    assert c["drops_by_reason"] == {"jaw_on_object": 1, "near_duplicate": 1}
    text = answers_csv(rows)
    back = list(csv.reader(text.splitlines()))
    assert back[0] == ["key", "grasp_id", "decision", "reason", "reviewer"]
    assert [tuple(r) for r in back[1:]] == rows


def test_clean_lines_and_rates_follow_the_manifest() -> None:
    img = {
        "key": "k",
        "lines": 4,
        "grasp_defects": [
            {"kind": "off_object", "line": 1, "id": "x"},
            {"kind": "near_duplicate", "line": 3, "id": "y"},
        ],
        "missing_grasps": [{"id": "z", "grasp": [10.0, 20.0, 30.0, 5.0, math.pi / 4]}],
    }
    noisy = ["1;2;0;3;4", "bad", "5;6;7;8;9", "near"]
    assert clean_lines(noisy, img) == ["1;2;0;3;4", "5;6;7;8;9", "10.00000;20.00000;45.0000;30.0000;5.0000"]
    r = planted_rates({"images": [img]})
    # 4 lines: 1 wrong, 1 repeat; the generator's grasps: 4 - 2 + 1 removed = 3
    assert r["clean_grasps"] == 3 and r["wrong_rate"] == 0.25 and r["repeated_rate"] == 0.25
    assert r["missing_rate"] == pytest.approx(1 / 3)
    assert r["by_kind"] == {"missing": 1, "near_duplicate": 1, "off_object": 1}


def _ids(store: Path) -> dict[str, tuple[np.ndarray, list[str]]]:
    with open_store(store) as s:
        out = {}
        for k in s.keys:
            g = np.asarray(s.read(k, "grasps", writeable=False)["grasps"], np.float32).reshape(-1, 5)
            out[k] = (g, grasp_ids(k, g))
        return out


@pytest.mark.slow
def test_the_curation_loop_end_to_end(tmp_path: Path) -> None:
    from gkcli.gkdata_cli import cli

    out = tmp_path / "c"
    res = CliRunner().invoke(
        cli,
        [
            "demo",
            "--curation",
            "--out",
            str(out),
            "-n",
            "40",
            "--train-epochs",
            "2",
            "--grasp-defects",
            "0.4",
        ],
        env={"COLUMNS": "80"},
    )
    assert res.exit_code == 0, res.output
    for i in range(1, 10):
        assert f"[{i}/9] " in res.output
    assert res.output.count("epoch ") >= 4  # an epoch line per epoch of each training
    summary = json.loads((out / "summary.json").read_text())
    assert validate(summary, load_schema("demo-curation-summary")) == []
    manifest = json.loads((out / "synth" / "manifest.json").read_text())

    # the after-run trained on the curated AJD, from the same start
    b, a = summary["runs"]["before"], summary["runs"]["after"]
    cfg_b = json.loads((out / "run-before" / "config.json").read_text())
    cfg_a = json.loads((out / "run-after" / "config.json").read_text())
    assert Path(cfg_a["store"]).name == "ajd-curated.h5" and Path(cfg_b["store"]).name == "ajd.h5"
    assert {k: v for k, v in cfg_a.items() if k not in ("store", "out")} == {
        k: v for k, v in cfg_b.items() if k not in ("store", "out")
    }
    assert b["train_samples"] == a["train_samples"]

    # the CSV's drops are gone from the curated store, its adds there; nothing else changed
    rows = list(csv.DictReader((out / "grasp-answers.csv").read_text().splitlines()))
    assert rows and all(r["reviewer"] == "manifest" for r in rows)
    before, after = _ids(out / "ajd.h5"), _ids(out / "ajd-curated.h5")
    assert set(before) == set(after)
    drops = {(r["key"], r["grasp_id"]) for r in rows if r["decision"] == "drop"}
    planted = {(i["key"], d["id"]) for i in manifest["images"] for d in i["grasp_defects"]}
    ann_drops = drops & {(k, g) for k, (_, ids) in before.items() for g in ids}
    assert ann_drops and ann_drops <= planted  # only planted annotations dropped
    adds = [r for r in rows if r["decision"] == "add"]
    for k, (g0, ids0) in before.items():
        gone = {g for g in ids0 if (k, g) in ann_drops}
        g1, ids1 = after[k]
        assert not gone & set(ids1)
        kept = [i for i, g in enumerate(ids0) if g not in gone]
        n_add = sum(r["key"] == k for r in adds)
        assert len(g1) == len(kept) + n_add
        np.testing.assert_array_equal(g1[: len(kept)], g0[kept])
    d = summary["steps"]["review"]["decisions"]
    assert d["drop"] == len(ann_drops) and d["add"] == len(adds)
    assert summary["steps"]["rebuild_ajd"]["grasp_edits"]["dropped"] == len(ann_drops)

    # the clean test labels: the generator's truth of the test images
    by_key = {i["key"]: i for i in manifest["images"]}
    with open_store(out / "clean-test.h5") as s:
        keys = list(s.keys)
        for k in keys:
            g = s.read(k, "grasps", writeable=False)["grasps"]
            img = by_key[k]
            n_noisy = img["lines"]
            assert len(g) == n_noisy - len(img["grasp_defects"]) + len(img["missing_grasps"])
    assert summary["steps"]["eval"]["test_images"] == len(keys) > 0
    assert b["samples"] == a["samples"] == len(keys)
    assert summary["gain_top1"] == pytest.approx(a["top1_clean"] - b["top1_clean"])
