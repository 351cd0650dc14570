"""Recipes (gknet/recipes/*.json): the paper's protocols as data, layered under --config and the
command line, recorded in config.json; the presets' schedules."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from gkcli.gknet_cli import cli
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.synth import SynthOptions, synth_dataset
from gknet.training import PRESET_DEFAULTS, TrainConfig
from gknet.training.recipes import RECIPES, RecipeError, compose_settings, load_recipe


def test_the_paper_recipes_hold_the_papers_schedule_and_cite_every_value() -> None:
    cornell, ajd = load_recipe("paper-cornell"), load_recipe("paper-ajd")
    # the paper, "Deep Network Architecture and Training" and the datasets' sections
    assert (cornell.settings["epochs"], cornell.settings["lr_steps"]) == (20, [10, 15])
    assert (ajd.settings["epochs"], ajd.settings["lr_steps"]) == (30, [20, 25])
    for r, size, classes in ((cornell, 256, 18), (ajd, 512, 36)):
        s = r.settings
        assert (s["batch_size"], s["lr"], s["input_size"], s["num_classes"], s["arch"]) == (
            8,
            1.25e-4,
            size,
            classes,
            "dla34",
        )
        assert s["color_aug"] and s["augment"] and s["aug_scale"] == [0.6, 1.3]
        assert set(s) <= set(r.sources), set(s) - set(r.sources)  # every value says where it comes from
        assert r.differences and r.name in RECIPES
        TrainConfig(store="x", **s).check()
    for name in RECIPES:
        doc = json.loads(
            (Path(__file__).resolve().parents[1] / "gknet" / "recipes" / f"{name}.json").read_text()
        )
        assert validate(doc, load_schema("recipe")) == []


def test_the_presets_default_to_the_papers_schedules() -> None:
    c = TrainConfig(store="x").resolved("cornell")
    a = TrainConfig(store="x").resolved("jacquard")
    assert (c.epochs, c.lr_steps, c.input_size, c.num_classes) == (20, [10, 15], 256, 18)
    assert (a.epochs, a.lr_steps, a.input_size, a.num_classes) == (30, [20, 25], 512, 36)
    assert TrainConfig(store="x", epochs=3, lr_steps=[2]).resolved("cornell").epochs == 3
    assert PRESET_DEFAULTS["cornell"]["lr_steps"] == [10, 15]


def test_compose_layers_recipe_then_config_file_then_command_line_and_records_overrides() -> None:
    s = compose_settings(
        recipe="paper-cornell",
        config_file={"epochs": 5, "workers": 2},
        command_line={"epochs": 7, "batch_size": 4, "seed": None},
    )
    assert s["epochs"] == 7 and s["batch_size"] == 4 and s["workers"] == 2 and s["lr_steps"] == [10, 15]
    assert s["recipe"] == "paper-cornell"
    # workers is not a recipe setting: not an override; epochs came last from the command line
    assert s["overrides"] == {"epochs": "command line", "batch_size": "command line"}
    assert "seed" not in s
    plain = compose_settings(command_line={"epochs": 2})
    assert plain["recipe"] is None and plain["overrides"] == {}
    with pytest.raises(RecipeError, match="unknown recipe 'paper-coco'"):
        compose_settings(recipe="paper-coco")


def test_a_recipe_file_is_checked_naming_file_and_field(tmp_path: Path) -> None:
    bad = tmp_path / "mine.json"
    doc = json.loads(Path(load_recipe("paper-ajd").path).read_text())
    doc["settings"]["store"] = "x.h5"
    bad.write_text(json.dumps(doc))
    with pytest.raises(RecipeError, match=r"mine\.json: not a valid recipe: /settings"):
        load_recipe(str(bad))
    doc["settings"].pop("store")
    doc["settings"]["epochs"] = "twenty"
    bad.write_text(json.dumps(doc))
    with pytest.raises(RecipeError, match=r"mine\.json: setting 'epochs' must be int \| None"):
        load_recipe(str(bad))
    doc["settings"]["epochs"] = 2
    bad.write_text(json.dumps(doc))
    assert load_recipe(str(bad)).settings["epochs"] == 2


def test_gknet_train_recipe_records_the_recipe_and_each_override(tmp_path: Path) -> None:
    root = tmp_path / "src"
    synth_dataset(SynthOptions("cornell", 6, str(root), seed=4, size=128, views=1))
    ingest(
        IngestOptions("cornell", str(root), str(tmp_path / "c.h5"), object_map=str(root / "object_map.txt"))
    )
    out = tmp_path / "run"
    args = ["train", "--store", str(tmp_path / "c.h5"), "--recipe", "paper-cornell", "--out", str(out)]
    tiny = [
        "--arch",
        "dla34-tiny",
        "--input-size",
        "64",
        "--epochs",
        "1",
        "--batch-size",
        "2",
        "--split-mode",
        "image",
    ]
    r = CliRunner().invoke(cli, [*args, *tiny, "--json"])
    assert r.exit_code == 0, r.output
    cfg = json.loads((out / "config.json").read_text())
    assert validate(cfg, load_schema("train-config")) == []
    assert cfg["recipe"] == "paper-cornell"
    assert cfg["overrides"] == {k: "command line" for k in ("arch", "input_size", "epochs", "batch_size")}
    assert (cfg["lr_steps"], cfg["lr"], cfg["color_aug"], cfg["num_classes"]) == ([10, 15], 1.25e-4, True, 18)
    r = CliRunner().invoke(cli, [*args[:-1], str(tmp_path / "r2"), "--recipe", "nope"])
    assert r.exit_code == 2 and "unknown recipe 'nope'" in r.output
    # the colour augmentation and the --init layout as options, recorded as command-line overrides
    out3 = tmp_path / "r3"
    r = CliRunner().invoke(
        cli, [*args[:-1], str(out3), *tiny, "--no-color-aug", "--no-color-aug-depth", "--json"]
    )
    assert r.exit_code == 0, r.output
    cfg = json.loads((out3 / "config.json").read_text())
    assert (cfg["color_aug"], cfg["color_aug_depth"]) == (False, False)
    assert (
        cfg["overrides"]["color_aug"] == "command line"
        and cfg["overrides"]["color_aug_depth"] == "command line"
    )
    r = CliRunner().invoke(cli, [*args[:-1], str(tmp_path / "r4"), *tiny, "--init-layout", "imagenet-vgg"])
    assert r.exit_code == 2 and "unknown init_layout 'imagenet-vgg'" in r.output


def test_every_train_option_is_a_train_config_field_or_handled_by_name() -> None:
    """`gknet train` passes its options on to TrainConfig by name: each must be a field (or one of
    the few the command turns into fields itself)."""
    from dataclasses import fields

    from gkcli.train_cli import train_cmd
    from gknet.training import TrainConfig

    handled = {
        "store_path",
        "recipe",
        "config_path",
        "lr_steps",
        "no_augment",
        "split_mode",
        "resume",
        "as_json",
    }
    names = {p.name for p in train_cmd.params}
    assert handled <= names
    assert names - handled <= {f.name for f in fields(TrainConfig)}
