"""Bad samples are reported once (gknet.bad_samples): the dataset warns the first time a key fails,
collect_bad_samples gathers the warnings, and `gknet train` on a store where half the samples lack
depth prints one summary line with the count and the keys instead of a warning per fetch."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from gkcli.gknet_cli import cli
from gkdata.sample import Sample
from gkdata.store import StoreBuilder
from gknet.bad_samples import BadSampleWarning, collect_bad_samples
from gknet.data import GraspDataset

BAD = ["1_b", "3_d", "4_e"]  # the samples without depth


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six 64 px samples with one grasp each; three of them (BAD) have no depth."""
    path = tmp_path_factory.mktemp("bad") / "half.h5"
    g = np.array([[32, 32, 20, 8, 0.0]], np.float32)
    with StoreBuilder(path, source="jacquard") as b:
        for key in ["0_a", "1_b", "2_c", "3_d", "4_e", "5_f"]:
            rgb = np.full((64, 64, 3), 90, np.uint8)
            depth = None if key in BAD else np.full((64, 64), 1.0, np.float32)
            b.add_sample(Sample(key=key, source="jacquard", rgb=rgb, depth=depth, grasps=g, object_id=key))
    return path


def test_collect_gathers_each_bad_key_once_and_lets_other_warnings_through(store: Path) -> None:
    ds = GraspDataset(store, input_size=64)
    with warnings.catch_warnings(record=True) as other, collect_bad_samples() as log:
        warnings.simplefilter("always")
        for _epoch in range(3):  # every epoch meets the same bad samples again
            got = [ds[i]["key"] for i in range(len(ds))]
        warnings.warn("unrelated", UserWarning, stacklevel=1)
    # each bad index is replaced by the next good one (by hand: 1_b -> 2_c, 3_d -> 4_e -> 5_f)
    assert got == ["0_a", "2_c", "2_c", "5_f", "5_f", "5_f"]
    assert list(log.samples) == BAD and all("no 'depth'" in r for r in log.samples.values())
    assert [str(w.message) for w in other] == ["unrelated"]  # not swallowed
    line = log.summary()
    assert line is not None and line.startswith("3 bad samples skipped") and "1_b, 3_d, 4_e" in line
    assert "\n" not in line
    # outside the context the warning is raised again, once per key per dataset
    fresh = GraspDataset(store, input_size=64)
    with pytest.warns(BadSampleWarning) as raw:
        [fresh[i] for i in range(len(fresh))] + [fresh[i] for i in range(len(fresh))]
    assert [w.message.key for w in raw] == BAD


def test_one_sample_is_singular() -> None:
    with collect_bad_samples() as log:
        warnings.warn(BadSampleWarning("x", "k1", "SampleError: no depth"), stacklevel=1)
    assert (
        log.summary()
        == "1 bad sample skipped, each replaced by the next one: k1 (first: SampleError: no depth)"
    )


def test_train_prints_one_summary_line(store: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"train_split": "all", "val_split": "all"}))
    args = ["train", "--store", str(store), "--arch", "dla34-tiny", "--input-size", "64", "--batch-size", "2"]
    args += ["--epochs", "1", "--device", "cpu", "--config", str(cfg), "--out", str(tmp_path / "r")]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.stderr.splitlines() if "bad sample" in ln]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("gknet: warning: 3 bad samples skipped") and all(k in lines[0] for k in BAD)
    assert "BadSampleWarning" not in res.output and "warnings.warn" not in res.output
