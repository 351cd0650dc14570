"""``gkdata render-gt`` picks its classes and input size from the store's dataset as ``gknet eval
--oracle`` and ``gknet train`` do (issue 29, point 14). The expected numbers are the paper's:
"Cornell Dataset" (256 x 256 inputs, 18 orientation classes of 10 degrees) and "Jacquard Dataset"
(512 x 512, 36 classes of 5 degrees)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from factories import write_cornell, write_jacquard

from gkcli.gkdata_cli import cli
from gkdata.ingest import IngestOptions, ingest
from gkdata.store import read_derived

# (the paper's classes, the paper's input side) per dataset
PAPER = {"cornell": (18, 256), "jacquard": (36, 512)}


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("preset")
    write_cornell(root / "c", 2, seed=3, pcd=False)
    write_jacquard(root / "j", 2, 2, size=96, seed=4)
    ingest(IngestOptions("cornell", str(root / "c"), str(root / "c.h5")))
    ingest(IngestOptions("jacquard", str(root / "j"), str(root / "j.h5")))
    return {"cornell": root / "c.h5", "jacquard": root / "j.h5"}


@pytest.mark.parametrize("dataset", ["cornell", "jacquard"])
def test_render_gt_defaults_to_the_stores_preset(stores: dict[str, Path], dataset: str) -> None:
    store = stores[dataset]
    r = CliRunner().invoke(cli, ["render-gt", str(store), "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    classes, side = PAPER[dataset]
    assert summary["settings"]["num_classes"] == classes
    assert summary["settings"]["input_size"] == [side, side]
    assert summary["preset"] == ("cornell" if dataset == "cornell" else "ajd")
    arrays, attrs = read_derived(store, "targets")
    assert attrs["settings"]["num_classes"] == classes and list(attrs["settings"]["input_size"]) == [
        side,
        side,
    ]
    # the letterbox really maps to that side: a 640 x 480 Cornell image scales by 256 / 640 = 0.4,
    # a 96 x 96 Jacquard image by 512 / 96
    scale = side / (640 if dataset == "cornell" else 96)
    assert np.allclose(np.asarray(arrays["matrix"])[:, 0, 0], scale)
    # every kept class is one of the preset's
    assert int(np.asarray(arrays["classes"]).max(initial=0)) < classes


def test_render_gt_options_still_override_the_preset(stores: dict[str, Path]) -> None:
    store = stores["cornell"]
    r = CliRunner().invoke(cli, ["render-gt", str(store), "--classes", "36", "--input-size", "128", "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)["settings"]
    assert (s["num_classes"], s["input_size"]) == (36, [128, 128])
    # one given, the other from the preset
    r = CliRunner().invoke(cli, ["render-gt", str(store), "--input-size", "128"])
    assert r.exit_code == 0 and "18 classes" in r.output and "from the cornell preset" in r.output


def test_eval_train_and_render_read_one_table() -> None:
    """gknet's decoder presets, eval's default input and training's defaults are the paper's
    numbers, the same render-gt takes (one table: gkdata.presets)."""
    from gkdata.presets import preset_for_source
    from gkdata.render import settings_for_source
    from gknet.decode import PRESETS
    from gknet.evaluate import DEFAULT_INPUT
    from gknet.training.config import PRESET_DEFAULTS

    for source, preset in (("cornell", "cornell"), ("jacquard", "ajd"), ("ajd", "ajd")):
        classes, side = PAPER["cornell" if source == "cornell" else "jacquard"]
        assert preset_for_source(source).name == preset
        assert (PRESETS[preset].num_classes, DEFAULT_INPUT[preset]) == (classes, side)
        assert (PRESET_DEFAULTS[preset]["num_classes"], PRESET_DEFAULTS[preset]["input_size"]) == (
            classes,
            side,
        )
        rs = settings_for_source(source)
        assert (rs.num_classes, rs.input_size, rs.stride) == (classes, (side, side), PRESETS[preset].stride)
