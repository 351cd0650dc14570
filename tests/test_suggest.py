"""``gknet suggest`` (gknet/suggest.py) and its torch-free store layer
(gkdata/curation/suggestions.py): best IoUs against hand-computed rectangles, the summary's counts
on a hand-built case, the stored arrays read back by gkdata equal to what gknet's own prediction
path gives image by image, a stale read (the grasps changed) is None, and a bad sample is named,
counted and does not stop the run."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from gkcli.gknet_cli import cli
from gkdata.curation.suggestions import (
    DEFAULT_MIN_SCORE,
    ImageSuggestions,
    Suggestions,
    best_ious,
    match_image,
    measure_recovery,
    read_suggestions,
    suggestions_json,
)
from gkdata.sample import Sample
from gkdata.schemas import load_schema, validate
from gkdata.store import StoreBuilder, open_store

C, S = 36, 64
A = np.array([50.0, 50.0, 20.0, 10.0, 0.0], np.float32)  # a 20 x 10 rectangle, area 200


def test_best_ious_hand_cases() -> None:
    preds = np.array(
        [
            A,  # equal: IoU 1
            [60.0, 50.0, 20.0, 10.0, 0.0],  # shifted by half the opening: 100 / 300
            [150.0, 150.0, 20.0, 10.0, 0.0],  # far away: 0
            [
                50.0,
                50.0,
                20.0,
                10.0,
                -math.pi / 2,
            ],  # turned 90 degrees: overlaps 100 / 300, but the angle fails
        ],
        np.float32,
    )
    ab, abp, pb, pba = best_ious(preds, A[None])
    assert ab.tolist() == pytest.approx([1.0]) and abp.tolist() == [0]
    assert pb.tolist() == pytest.approx([1.0, 1 / 3, 0.0, 0.0], abs=1e-6)
    assert pba.tolist() == [0, 0, -1, -1]
    # the second annotation alone: the prediction at (60, 50) is its exact match; A half of it
    ab, abp, _, _ = best_ious(preds[1:3], np.stack([A, preds[1]]))
    assert ab.tolist() == pytest.approx([1 / 3, 1.0], abs=1e-6) and abp.tolist() == [0, 0]
    # nothing to compare with
    ab, abp, pb, pba = best_ious(np.zeros((0, 5)), A[None])
    assert ab.tolist() == [0.0] and abp.tolist() == [-1] and len(pb) == 0


def _planted() -> Suggestions:
    """Four images counted by hand (min_score 0.5, iou 0.2):
    a: annotations A, B; predictions A (0.9), far (0.8), far2 (0.3) -> matched; B unsupported;
       1 candidate (far; far2 is below the score).
    b: annotation A; prediction far (0.9) -> unmatched; A unsupported; 1 candidate.
    c: no annotation; prediction A (0.7) -> unmatched without annotations; 1 candidate.
    d: a bad sample with 2 annotations -> not counted anywhere but bad_samples."""
    far = np.array([[150.0, 150.0, 20.0, 10.0, 0.0]], np.float32)
    far2 = np.array([[10.0, 150.0, 20.0, 10.0, 0.3]], np.float32)
    b_ = np.array([[20.0, 20.0, 20.0, 10.0, 1.0]], np.float32)
    ims = [
        match_image(
            "a", np.stack([A, b_[0]]), np.concatenate([A[None], far, far2]), np.array([0.9, 0.8, 0.3])
        ),
        match_image("b", A[None], far, np.array([0.9])),
        match_image("c", np.zeros((0, 5), np.float32), A[None], np.array([0.7])),
        match_image("d", np.stack([A, b_[0]]), None, None, status="ValueError: no rgb image"),
    ]
    return Suggestions(
        images=ims,
        checkpoint={
            "path": "x.pt",
            "sha256": "0" * 64,
            "arch": "dla34-tiny",
            "num_classes": C,
            "input_size": S,
            "input_height": 4.0,
            "preset": "ajd",
            "store": None,
            "epoch": None,
        },
        settings={"iou": 0.2, "top": 3, "min_score": 0.5, "angle_deg": 30.0},
        store="planted.h5",
        seconds=1.0,
    )


def test_summary_counts_on_a_planted_case() -> None:
    s = _planted()
    assert s.summary() == {
        "images": 4,
        "bad_samples": 1,
        "annotations": 3,
        "predictions": 5,
        "images_unmatched": 2,
        "images_unmatched_without_annotations": 1,
        "annotations_unsupported": 2,
        "missing_label_candidates": 3,
        "images_with_candidates": 3,
    }
    # a lower score threshold makes far2 a candidate too
    assert s.summary(min_score=0.2)["missing_label_candidates"] == 4
    doc = suggestions_json(s)
    assert validate(doc, load_schema("suggestions")) == []
    assert doc["bad_samples"] == [{"key": "d", "reason": "ValueError: no rgb image"}]
    by = {im["key"]: im for im in doc["images"]}
    assert by["a"]["matched"] is True and by["a"]["unsupported"] == 1
    assert [c["index"] for c in by["a"]["candidates"]] == [1]
    assert by["d"]["matched"] is None and by["d"]["status"].startswith("ValueError")
    bad = json.loads(json.dumps(doc))
    bad["totals"]["images_unmatched"] = -1
    assert validate(bad, load_schema("suggestions")) != []


def test_recovery_of_removed_grasps_on_a_hand_case() -> None:
    """Removed grasp A of image a is the first suggestion: recovered at K = 1. Removed grasp
    (150, 150) of image b is b's only suggestion; A removed from c is c's only suggestion."""
    s = _planted()
    man = {
        "images": [
            {"key": "a", "missing_grasps": [{"id": "x", "grasp": A.tolist()}]},
            {"key": "b", "missing_grasps": [{"id": "y", "grasp": [150.0, 150.0, 20.0, 10.0, 0.0]}]},
            {"key": "c", "missing_grasps": [{"id": "z", "grasp": [10.0, 150.0, 20.0, 10.0, 0.3]}]},
        ]
    }
    # a: rank 1; b: rank 1; c: far2 is not among c's suggestions -> not recovered
    r = measure_recovery(
        man, s, tops=(1, 3), annotations={"a": np.stack([A]), "b": A[None], "c": np.zeros((0, 5))}
    )
    assert r["removed"] == 3 and r["recovered"] == {"1": pytest.approx(2 / 3), "3": pytest.approx(2 / 3)}
    # A is still annotated in a (covered); b's and c's removed grasps are not
    assert r["uncovered"] == 2 and r["recovered_uncovered"]["1"] == pytest.approx(1 / 2)


# -- the command on a store -----------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A random dla34-tiny at 64 px (biases set so that it decodes grasps), and a store of four
    64 px samples whose annotations are built from the network's own predictions: sample 0 holds
    its first prediction and a rectangle far from every prediction; sample 2 has no depth (bad)."""
    from gknet.checkpoint import save_checkpoint
    from gknet.models import build_model
    from gknet.predict import load_model, predict

    root = tmp_path_factory.mktemp("suggest")
    torch.manual_seed(0)
    model = build_model("dla34-tiny", C)
    sd = model.state_dict()
    sd["heads.ct.2.bias"].fill_(3.0)
    for k in ("lm", "rm"):
        sd[f"heads.{k}.2.bias"].fill_(-4.0)
        sd[f"heads.{k}.2.bias"][18] = 1.0
        sd[f"heads.{k}_tag.2.weight"].zero_()
    ck_path = root / "tiny.pt"
    save_checkpoint(
        ck_path,
        {
            "model": sd,
            "arch": {"arch": "dla34-tiny", "num_classes": C},
            "normalization": {"mean": [0.45, 0.42, 0.5], "std": [0.27, 0.26, 0.3]},
            "input_size": S,
            "num_classes": C,
            "height": 4.0,
            "preset": "ajd",
        },
    )
    m, ck = load_model(ck_path)
    rng = np.random.default_rng(0)
    samples, expected = [], {}
    for i in range(4):
        rgb = rng.integers(0, 255, (S, S, 3), dtype=np.uint8)
        depth = np.full((S, S), 1.0 + 0.1 * i, np.float32)
        key = f"{i}_obj{i}"
        res = predict(m, ck, rgb, depth, top=5)
        expected[key] = (
            np.asarray(res["grasps"], np.float32).reshape(-1, 5),
            np.asarray(res["scores"], np.float32),
        )
        grasps = np.array([[20.0, 20.0, 8.0, 4.0, 0.4]], np.float32)
        if i == 0:
            assert len(expected[key][0]), "the tiny network decodes no grasp"
            p = expected[key][0]
            far = np.array([-500.0, -500.0, 8.0, 4.0, 0.0], np.float32)  # far from every prediction
            grasps = np.stack([p[0], far])
        samples.append(
            Sample(
                key=key,
                source="jacquard",
                rgb=rgb,
                depth=None if i == 2 else depth,
                grasps=grasps,
                object_id=f"obj{i}",
            )
        )
    store = root / "s.h5"
    with StoreBuilder(store, source="jacquard") as b:
        for smp in samples:
            b.add_sample(smp)
    return {"ck": ck_path, "store": store, "expected": expected}


def _run(args: list[str]) -> object:
    return CliRunner().invoke(cli, ["suggest", *args], env={"COLUMNS": "80"})


@pytest.fixture(scope="module")
def ran(tiny: dict) -> dict:
    """``gknet suggest --json`` run once on the tiny store: its document."""
    res = _run(
        [
            "--checkpoint",
            str(tiny["ck"]),
            "--store",
            str(tiny["store"]),
            "--top",
            "5",
            "--device",
            "cpu",
            "--json",
        ]
    )
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_stored_suggestions_round_trip_and_equal_the_prediction_path(tiny: dict, ran: dict) -> None:
    doc = ran
    assert validate(doc, load_schema("suggestions")) == []
    assert doc["checkpoint"]["sha256"] == hashlib.sha256(Path(tiny["ck"]).read_bytes()).hexdigest()
    assert doc["checkpoint"]["arch"] == "dla34-tiny" and doc["checkpoint"]["input_size"] == S
    s = open_store(tiny["store"])
    back = read_suggestions(s)
    s.close()
    assert back is not None and back.keys == ["0_obj0", "1_obj1", "2_obj2", "3_obj3"]
    assert back.checkpoint == doc["checkpoint"] and back.settings["top"] == 5
    for key, (g, sc) in tiny["expected"].items():
        im = back.image(key)
        if key == "2_obj2":  # no depth: skipped, named, its annotation unjudged
            assert im.status.startswith("ValueError") and "depth" in im.status and len(im.grasps) == 0
            assert np.isnan(im.ann_best_iou).all()
            continue
        assert im.status == "" and im.grasps.dtype == np.float32 and im.grasps.shape == g.shape
        np.testing.assert_array_equal(im.grasps, g)
        np.testing.assert_allclose(im.scores, sc, rtol=1e-6)
    im0 = back.image("0_obj0")
    # annotation 0 is prediction 0 itself, annotation 1 is far from everything
    assert im0.ann_best_iou.tolist() == pytest.approx([1.0, 0.0], abs=1e-5)
    assert im0.ann_best_pred.tolist() == [0, -1] and im0.pred_best_iou[0] == pytest.approx(1.0, abs=1e-5)
    assert doc["totals"]["bad_samples"] == 1 and doc["bad_samples"][0]["key"] == "2_obj2"
    assert doc["totals"]["images"] == 4 and by_key(doc)["0_obj0"]["matched"] is True


def by_key(doc: dict) -> dict:
    return {im["key"]: im for im in doc["images"]}


def test_terminal_summary_fits_80_columns_and_names_the_bad_sample(tiny: dict, ran: dict) -> None:
    res = _run(["--checkpoint", str(tiny["ck"]), "--store", str(tiny["store"]), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert all(len(ln) <= 80 for ln in lines), max(lines, key=len)
    text = res.stdout
    assert "1 bad sample skipped" in text and "2_obj2" in text and "no 'depth'" in text
    assert f"scored {DEFAULT_MIN_SCORE:g} or more" in text  # the candidates' threshold is stated


def test_a_read_after_the_grasps_changed_is_stale(tiny: dict, ran: dict, tmp_path: Path) -> None:
    import shutil

    path = tmp_path / "copy.h5"
    shutil.copy(tiny["store"], path)  # with the suggestions the fixture's run stored
    with open_store(path) as s:
        assert read_suggestions(s) is not None
    with h5py.File(path, "r+") as h:
        g = h["samples/1_obj1/grasps"]
        g[0, 0] = g[0, 0] + 3.0  # one annotation moved 3 px
    s = open_store(path)
    assert read_suggestions(s) is None
    s.close()


def test_no_suggestions_stored_reads_none(tmp_path: Path) -> None:
    path = tmp_path / "plain.h5"
    with StoreBuilder(path, source="jacquard") as b:
        b.add_sample(
            Sample(
                key="0_a", source="jacquard", rgb=np.zeros((8, 8, 3), np.uint8), grasps=A[None], object_id="a"
            )
        )
    s = open_store(path)
    assert read_suggestions(s) is None
    s.close()


def test_an_unreadable_checkpoint_is_one_line_exit_3(tiny: dict, tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    res = _run(["--checkpoint", str(bad), "--store", str(tiny["store"]), "--device", "cpu"])
    assert res.exit_code == 3 and "Traceback" not in res.output
    assert res.stderr.strip().startswith("gknet: error:") and len(res.stderr.strip().splitlines()) == 1


def test_image_suggestions_rules() -> None:
    im = ImageSuggestions(
        "k",
        "",
        np.zeros((2, 5), np.float32),
        np.array([0.9, 0.4], np.float32),
        np.array([0.1, 0.5], np.float32),
        np.array([-1, 0], np.int32),
        ["i0", "i1"],
        np.array([0.5, 0.2], np.float32),
        np.array([1, -1], np.int32),
    )
    assert im.matched(0.2) and not im.matched(0.5)  # strictly above, as the metric
    assert im.unsupported(0.2).tolist() == [False, True]
    assert im.candidates(0.2, 0.5).tolist() == [True, False]
