"""`gknet eval --oracle`: render -> oracle maps -> decoder -> metric, on generated and real stores."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from factories import write_jacquard

import gkdata
from gkcli.gknet_cli import cli
from gkdata.geometry import affine_grasps, invert_affine, letterbox_matrix
from gkdata.ingest import IngestOptions, ingest
from gkdata.splits import split_of
from gknet.evaluate import evaluate_oracle


@pytest.fixture(scope="module")
def real_stores(samples: Path, tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("real")
    out = {}
    for fmt in ("cornell", "jacquard"):
        out[fmt] = d / f"{fmt}.h5"
        ingest(IngestOptions(fmt, str(samples / fmt), str(out[fmt])))
    return out


@pytest.mark.parametrize("fmt", ["cornell", "jacquard"])
def test_oracle_on_real_samples_is_at_least_99_percent(real_stores, fmt: str) -> None:
    rep = evaluate_oracle(gkdata.open_store(real_stores[fmt]))
    assert rep["samples"] == {"cornell": 15, "jacquard": 10}[fmt]
    assert rep["top1_accuracy"] >= 0.99 and rep["top5_accuracy"] >= 0.99, rep["failures"]
    assert (
        rep["kept_grasps"] + rep["dropped_collision"] + rep["duplicate_keypoints"] + rep["dropped_outside"]
        == rep["grasps"]
    )
    assert rep["distinct_grasps"] == rep["kept_grasps"] + rep["dropped_collision"]
    assert rep["collision_drop_rate"] == pytest.approx(rep["dropped_collision"] / rep["distinct_grasps"])
    # measured (512 px, 36 classes / Cornell 256 px, 18 classes; stride 4): Jacquard's jaw-size repeats share
    # lm and rm pixels and class, so they are duplicates, not collisions; 5 of 268 distinct grasps collide
    want = {"cornell": (76, 74, 0, 2), "jacquard": (941, 263, 673, 5)}[fmt]
    assert (rep["grasps"], rep["kept_grasps"], rep["duplicate_keypoints"], rep["dropped_collision"]) == want


def test_oracle_ablations_on_real_jacquard(real_stores) -> None:
    s = gkdata.open_store(real_stores["jacquard"])
    for kw in ({"radius": "legacy"}, {"orientation_filter": False}, {"preset": "cornell", "input_size": 256}):
        assert evaluate_oracle(s, **kw)["top1_accuracy"] >= 0.99, kw


def test_letterbox_round_trip() -> None:
    m = letterbox_matrix((640, 480), (256, 256))
    assert np.allclose(m, [[0.4, 0, 0], [0, 0.4, 32]])
    g = np.array([[320, 240, 50, 20, 0.7], [10, 470, 5, 3, -1.2]], np.float32)
    back = affine_grasps(affine_grasps(g, m), invert_affine(m))
    assert np.allclose(back, g, atol=1e-3)
    rot = np.array([[0, -1, 100], [1, 0, 0]], np.float64)  # a quarter turn: theta + pi/2, sizes kept
    r = affine_grasps(g[:1], rot)
    assert np.allclose(r[0, :4], [-140, 320, 50, 20], atol=1e-4)


def test_splits_are_object_wise_and_stable() -> None:
    got = {split_of(f"{v}_obj{o}", f"obj{o}") for o in range(3) for v in range(5)}
    assert got <= {"train", "val", "test"}
    for o in range(50):
        assert len({split_of(f"{v}_obj{o}", f"obj{o}") for v in range(5)}) == 1
    counts = [split_of(f"k{i}", None) for i in range(3000)]
    assert 0.76 < counts.count("train") / 3000 < 0.84


def test_gknet_eval_oracle_cli(tmp_path: Path) -> None:
    write_jacquard(tmp_path / "src", 3, 2, size=256, seed=41)
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "j.h5")))
    jl = tmp_path / "rows.jsonl"
    r = CliRunner().invoke(
        cli, ["eval", "--oracle", "--store", str(tmp_path / "j.h5"), "--per-sample", str(jl), "--json"]
    )
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    rows = [json.loads(x) for x in jl.read_text().splitlines()]
    assert rep["samples"] == 6 and len(rows) == 6 and "per_sample" not in rep  # --json: the summary
    assert rep["top1_accuracy"] == sum(x["top1"] for x in rows) / 6
    r = CliRunner().invoke(cli, ["eval", "--store", str(tmp_path / "j.h5")])
    assert r.exit_code == 2 and "--oracle" in r.stderr
    r = CliRunner().invoke(cli, ["eval", "--oracle", "--store", str(tmp_path / "j.h5"), "--radius", "bogus"])
    assert r.exit_code == 3 and "radius" in r.stderr
