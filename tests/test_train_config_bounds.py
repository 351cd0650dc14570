"""Training settings bounded by what the preset and the decoder support (issue 25, point 12):
``num_classes`` must be the preset's orientation class count (18 Cornell, 36 AJD), ``lr_steps``
the user gives must lie inside the epochs; config and recipe files are read capped. Every refusal
is one line and exit 2, before anything is trained or written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner
from factories import write_jacquard

from gkcli.gknet_cli import cli
from gkdata.ingest import IngestOptions, ingest
from gknet.training.config import CONFIG_CAP, PRESET_DEFAULTS, TrainConfig, check_schedule
from gknet.training.recipes import build_config

TINY = ["--arch", "dla34-tiny", "--input-size", "64", "--batch-size", "2"]


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("bounds")
    write_jacquard(root / "src", 3, 2, size=64, seed=5)
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "j.h5")))
    return root / "j.h5"  # a Jacquard store: the ajd preset, 36 classes, 30 epochs by default


def _train(store: Path, tmp_path: Path, settings: dict, *extra: str) -> tuple[int, str]:
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps(settings))
    out = tmp_path / "run"
    r = CliRunner().invoke(
        cli, ["train", "--store", str(store), *TINY, "--config", str(cfg), "--out", str(out), *extra]
    )
    assert not out.exists(), "a refused run writes nothing"
    return r.exit_code, r.output


@pytest.mark.parametrize("classes", [100000, 0, -3, 17, 18])
def test_num_classes_other_than_the_presets_is_refused(store: Path, tmp_path: Path, classes: int) -> None:
    code, text = _train(store, tmp_path, {"num_classes": classes})
    assert code == 2, text
    assert text.count("\n") == 1 and "Traceback" not in text and "num_classes" in text
    assert str(classes) in text and "36" in text


def test_the_presets_class_counts_are_what_is_accepted(store: Path) -> None:
    counts = {p: d["num_classes"] for p, d in PRESET_DEFAULTS.items()}
    assert counts == {"cornell": 18, "ajd": 36}  # the paper's and the release's
    assert build_config(str(store), command_line={"num_classes": 36}).num_classes == 36
    # 18 is Cornell's: refused on a Jacquard store, accepted with the cornell preset asked for
    with pytest.raises(ValueError, match="does not fit the ajd preset"):
        build_config(str(store), command_line={"num_classes": 18})
    cfg = build_config(str(store), command_line={"num_classes": 18, "preset": "cornell"})
    assert cfg.resolved("jacquard").num_classes == 18
    with pytest.raises(ValueError, match="num_classes must be"):
        TrainConfig(store="s", preset="cornell", num_classes=36).check()


def test_lr_steps_must_lie_inside_the_epochs(store: Path, tmp_path: Path) -> None:
    code, text = _train(store, tmp_path, {"lr_steps": [1, 5]}, "--epochs", "2")
    assert code == 2 and text.count("\n") == 1 and "lr_steps [1, 5]" in text and "2 epochs" in text, text
    # the preset's 30 epochs when none are given: 31 is outside, 30 inside
    code, text = _train(store, tmp_path, {"lr_steps": [31]})
    assert code == 2 and "30 epochs" in text, text
    assert build_config(str(store), command_line={"lr_steps": [30]}).lr_steps == [30]
    r = CliRunner().invoke(
        cli,
        [
            "train",
            "--store",
            str(store),
            *TINY,
            "--epochs",
            "3",
            "--lr-steps",
            "4",
            "--out",
            str(tmp_path / "o"),
        ],
    )
    assert r.exit_code == 2 and "lr_steps [4]" in r.output and not (tmp_path / "o").exists()
    # a step on the last epoch is inside (it drops after the run's last epoch: the tests' 1-epoch runs)
    check_schedule(TrainConfig(store="s", epochs=1, lr_steps=[1]), "jacquard")
    # a recipe's own schedule with fewer epochs is the recipe's, not refused
    assert build_config(str(store), recipe="paper-ajd", command_line={"epochs": 1}).lr_steps == [20, 25]


def test_config_and_recipe_files_are_read_capped(store: Path, tmp_path: Path) -> None:
    big = tmp_path / "big.json"
    big.write_text("{" + " " * CONFIG_CAP + "}")
    r = CliRunner().invoke(
        cli, ["train", "--store", str(store), "--config", str(big), "--out", str(tmp_path / "o")]
    )
    assert r.exit_code == 2 and "larger than the 1 MB cap" in r.output and str(big) in r.output, r.output
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    for opt in ("--config", "--recipe"):
        r = CliRunner().invoke(
            cli, ["train", "--store", str(store), opt, str(deep), "--out", str(tmp_path / "o")]
        )
        assert r.exit_code == 2 and r.output.count("\n") == 1 and "Traceback" not in r.output, (opt, r.output)
        assert str(deep) in r.output
    r = CliRunner().invoke(
        cli, ["train", "--store", str(store), "--config", "/dev/zero", "--out", str(tmp_path / "o")]
    )
    assert r.exit_code == 2 and "not a regular file" in r.output, r.output
    # a value is shown as a bounded excerpt, never its whole repr
    huge = tmp_path / "huge.json"
    huge.write_text(json.dumps({"seed": ["x" * 1000] * 500}))
    r = CliRunner().invoke(
        cli, ["train", "--store", str(store), "--config", str(huge), "--out", str(tmp_path / "o")]
    )
    assert r.exit_code == 2 and "'seed'" in r.output and len(r.output) < 400, r.output


def test_cv_refuses_the_same_settings_with_exit_2(store: Path, tmp_path: Path) -> None:
    for settings, needle in (({"num_classes": 100000}, "num_classes"), ({"lr_steps": [99]}, "lr_steps [99]")):
        cfg = tmp_path / "c.json"
        cfg.write_text(json.dumps(settings))
        out = tmp_path / "cv"
        r = CliRunner().invoke(
            cli,
            ["cv", "--store", str(store), "--folds", "2", "--config", str(cfg), "--out", str(out), *TINY[:2]],
        )
        assert r.exit_code == 2 and r.output.count("\n") == 1 and needle in r.output, r.output
        assert not out.exists()
