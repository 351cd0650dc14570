"""The JSON files the project writes match their schemas in schemas/: the synth manifest, the demo
summary, a training run's config.json and summary.json, and the lines of `gknet eval --per-sample`.
Each file is made by the project's own code on tiny generated data and read back from disk; each
schema is also shown to reject a broken copy, so that it constrains something."""

from __future__ import annotations

import copy
import json
from dataclasses import fields
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from gkdata.schemas import SCHEMA_DIR, load_schema, validate
from gkdata.synth import SynthOptions, synth_dataset

NEW_SCHEMAS = (
    "synth-manifest",
    "demo-summary",
    "train-config",
    "train-summary",
    "eval-row",
    "grasp-checks",
    "suggestions",
    "demo-curation-summary",
)
DROP = object()  # broken(): remove the key instead of setting it


def read(path: Path) -> Any:
    return json.loads(path.read_text())


def broken(doc: Any, path: str, value: Any = DROP) -> Any:
    """A deep copy of ``doc`` with ``path`` ('a/0/b') set to ``value``, or removed."""
    out = copy.deepcopy(doc)
    *parents, last = path.split("/")
    node = out
    for p in parents:
        node = node[int(p)] if isinstance(node, list) else node[p]
    if value is DROP:
        del node[last]
    else:
        node[int(last) if isinstance(node, list) else last] = value
    return out


def assert_valid(doc: Any, name: str) -> None:
    errors = validate(doc, load_schema(name))
    assert errors == [], "\n".join(errors)


def assert_rejected(doc: Any, name: str, *changes: tuple[Any, ...]) -> None:
    """Every change (path, value) or (path,) to ``doc`` makes it invalid."""
    schema = load_schema(name)
    for change in changes:
        assert validate(broken(doc, *change), schema) != [], f"{name}: {change} was accepted"


#: what gkdata.schemas.validate checks (its docstring), and the annotations it ignores
KEYWORDS = {
    "type",
    "enum",
    "const",
    "properties",
    "required",
    "additionalProperties",
    "patternProperties",
    "propertyNames",
    "items",
    "minItems",
    "maxItems",
    "minimum",
    "maximum",
    "exclusiveMinimum",
    "exclusiveMaximum",
    "pattern",
    "minLength",
    "anyOf",
    "$ref",
}
ANNOTATIONS = {"$schema", "$id", "title", "description", "$defs"}


def test_new_schemas_use_only_checked_keywords_and_describe_every_property() -> None:
    """A keyword the project's validator does not know would be silently ignored. Every property
    has a description, except where an anyOf branch narrows a property described beside it."""

    def walk(schema: dict[str, Any], where: str, in_branch: bool) -> None:
        assert isinstance(schema, dict), f"{where}: not a schema"
        unknown = set(schema) - KEYWORDS - ANNOTATIONS
        assert not unknown, f"{where}: keywords the validator ignores: {sorted(unknown)}"
        for k in ("properties", "patternProperties", "$defs"):
            for name, sub in schema.get(k, {}).items():
                assert k != "properties" or in_branch or "description" in sub, (
                    f"{where}/{k}/{name}: no description"
                )
                walk(sub, f"{where}/{k}/{name}", in_branch)
        for k in ("items", "additionalProperties", "propertyNames"):
            if isinstance(schema.get(k), dict):
                walk(schema[k], f"{where}/{k}", in_branch)
        for i, sub in enumerate(schema.get("anyOf", [])):
            walk(sub, f"{where}/anyOf/{i}", True)

    for name in NEW_SCHEMAS:
        s = load_schema(name)
        assert (
            s["$schema"].endswith("2020-12/schema")
            and s["$id"].endswith(f"/{name}.schema.json")
            and s["description"]
        )
        walk(s, name, False)


def test_every_schema_uses_only_keywords_the_validator_checks() -> None:
    """Across schemas/: an unknown keyword would be ignored silently (prediction.schema.json's
    exclusiveMinimum was, until the validator learnt it)."""

    def walk(node: Any, where: str) -> None:
        if isinstance(node, dict):
            if "type" in node or "properties" in node or "anyOf" in node or "$ref" in node or "enum" in node:
                unknown = set(node) - KEYWORDS - ANNOTATIONS
                assert not unknown, f"{where}: keywords the validator ignores: {sorted(unknown)}"
            for k, v in node.items():
                if k not in ("enum", "const", "required"):
                    walk(v, f"{where}/{k}")
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, f"{where}/{i}")

    names = sorted(p.name[: -len(".schema.json")] for p in SCHEMA_DIR.glob("*.schema.json"))
    assert len(names) >= 12
    for name in names:
        walk(load_schema(name), name)
    assert validate(0, {"type": "number", "exclusiveMinimum": 0}) and not validate(
        0.5, {"type": "number", "exclusiveMinimum": 0}
    )
    assert validate(1, {"type": "number", "exclusiveMaximum": 1}) and not validate(
        0.5, {"type": "number", "exclusiveMaximum": 1}
    )


# -- gkdata synth: manifest.json --------------------------------------------------------------------


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("synth")
    ret = synth_dataset(SynthOptions("jacquard", 4, str(root / "j"), seed=3, size=96), keep=True)
    synth_dataset(SynthOptions("cornell", 4, str(root / "c"), seed=0))
    return {
        "root": root,
        "returned": ret,
        "jacquard": read(root / "j" / "manifest.json"),
        "cornell": read(root / "c" / "manifest.json"),
    }


def test_synth_manifests_match_the_schema(synth: dict[str, Any]) -> None:
    j, c = synth["jacquard"], synth["cornell"]
    assert_valid(j, "synth-manifest")
    assert_valid(c, "synth-manifest")
    assert {i["defect"] for i in j["images"]} > {None}  # the defect enum and null both exercised
    # the file is the returned manifest without "truth" (the SynthImage objects, never written)
    ret = synth["returned"]
    assert {k: v for k, v in ret.items() if k != "truth"} == j
    assert validate(ret, load_schema("synth-manifest")) != []


def test_synth_manifest_schema_rejects_broken_copies(synth: dict[str, Any]) -> None:
    j, c = synth["jacquard"], synth["cornell"]
    assert_rejected(
        j,
        "synth-manifest",
        ("images/0/defect",),
        ("images/0/defect", "smudged"),
        ("dataset", "graspnet"),
        ("format_version", "2.0"),
        ("images/0/neg_grasps", 2),
        ("images/0/grasps", -1),
        ("images/0/lines",),
        ("images/0/kind", "sphere"),
        ("images/0/background", "pcdb0001"),
        ("truth", []),
        ("size", [96]),
        ("images", []),
    )
    assert_rejected(
        c,
        "synth-manifest",
        ("images/0/nan_rectangle",),
        ("images/0/background", "pcdb0003"),
        ("images/0/defect", "sparse"),
        ("images/0/key", "0_" + c["images"][0]["object_id"]),
        ("defect_fraction", 0.3),
        ("size", [96, 96]),
        ("dataset", "jacquard"),
        ("compression", "lzw"),
    )
    # a Cornell frame whose cneg.txt is empty has no negatives
    cneg = broken(broken(c, "images/0/empty_cneg", True), "images/0/neg_grasps", 3)
    assert validate(cneg, load_schema("synth-manifest")) != []
    assert_valid(broken(broken(c, "images/0/empty_cneg", True), "images/0/neg_grasps", 0), "synth-manifest")


# -- gkdata demo: summary.json (and the manifest, config and summary its steps write) -----------------


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from gknet.demo import DemoOptions, run_demo

    root = tmp_path_factory.mktemp("demo")
    # 20 Jacquard images (4 objects): the short training, and an eval on held-out objects
    run_demo(
        DemoOptions(out=str(root / "j"), n=20, size=128, views=5, seed=0, train_epochs=1, train_input=64),
        say=lambda m: None,
    )
    run_demo(DemoOptions(out=str(root / "c"), fmt="cornell", n=5, seed=0, train_epochs=0), say=lambda m: None)
    return {"jacquard": root / "j", "cornell": root / "c"}


def test_demo_summaries_match_the_schema(demos: dict[str, Path]) -> None:
    j, c = read(demos["jacquard"] / "summary.json"), read(demos["cornell"] / "summary.json")
    assert_valid(j, "demo-summary")
    assert_valid(c, "demo-summary")
    assert (
        j["steps"]["eval"]["split"] in ("test", "val")
        and "train" not in c["steps"]
        and "skipped" in c["steps"]["build_ajd"]
    )
    # the files the demo's steps wrote
    for fmt in ("jacquard", "cornell"):
        assert_valid(read(demos[fmt] / "synth" / "manifest.json"), "synth-manifest")
    assert_valid(read(demos["jacquard"] / "run" / "config.json"), "train-config")
    s = read(demos["jacquard"] / "run" / "summary.json")
    assert_valid(s, "train-summary")
    assert s["best"]["metric"] == "last (no val split)"  # the demo trains without a val split


def test_demo_summary_schema_rejects_broken_copies(demos: dict[str, Path]) -> None:
    j, c = read(demos["jacquard"] / "summary.json"), read(demos["cornell"] / "summary.json")
    assert_rejected(
        j,
        "demo-summary",
        ("steps/render_gt",),
        ("format", "graspnet"),
        ("steps/build_ajd/precision", 1.5),
        ("steps/eval",),
        ("steps/eval/split", "train"),
        ("steps/synth/images", 0),
        ("steps/build_ajd", c["steps"]["build_ajd"]),  # a Jacquard run has a real AJD step
        ("steps/build_ajd/defects_by_kind/smudged", {"planted": 1, "kept": 0}),
        ("steps/build_ajd/ratio_histogram", [1, 2, 3]),
        ("steps/train/best_val_top1", "n/a"),
        ("seconds", -1),
        ("verdict", "great"),
        ("headline",),
        ("options/train_lr", 0),
        ("steps/eval/unseen_objects", -1),
    )
    assert_rejected(
        c,
        "demo-summary",
        ("format", "jacquard"),
        ("steps/build_ajd/skipped",),
        ("steps/eval", j["steps"]["eval"]),
        ("steps/eval_oracle/top1_accuracy", None),
        ("recording",),
    )


# -- gknet train: config.json and summary.json; gknet eval: per-sample lines -------------------------


@pytest.fixture(scope="module")
def run(synth: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One epoch of the smallest training (tests/test_train.py's tiny configuration) on the 4
    synthetic Jacquard images, validated on the same images."""
    from gkdata.ingest import IngestOptions, ingest
    from gknet.training import TrainConfig, train

    root = tmp_path_factory.mktemp("run")
    ingest(IngestOptions("jacquard", str(synth["root"] / "j"), str(root / "j.h5")))
    train(
        TrainConfig(
            store=str(root / "j.h5"),
            out=str(root / "run"),
            arch="dla34-tiny",
            input_size=64,
            batch_size=2,
            lr=1e-3,
            seed=3,
            epochs=1,
            lr_steps=[1],
            train_split="all",
            val_split="all",
        ),
        say=lambda m: None,
        progress=False,
    )
    return root / "run"


def test_train_config_matches_the_schema(run: Path) -> None:
    from gknet.training import TrainConfig

    cfg = read(run / "config.json")
    assert_valid(cfg, "train-config")
    schema = load_schema("train-config")
    names = {f.name for f in fields(TrainConfig)}
    assert (
        set(schema["required"]) == set(schema["properties"]) == names == set(cfg)
    )  # a new field needs the schema updated
    assert_rejected(
        cfg,
        "train-config",
        ("lr",),
        ("arch", "dla35"),
        ("val_split", "test"),
        ("folds", 1),
        ("preset", None),
        ("input_size", 16),
        ("radius", "wide"),
        ("aug_scale", [0.8]),
        ("device", "tpu"),
        ("amp", 1),
        ("unknown_setting", 0),
    )


def test_train_summary_matches_the_schema(run: Path, tmp_path: Path) -> None:
    s = read(run / "summary.json")
    assert_valid(s, "train-summary")
    assert s["finished"] and s["best"]["metric"] == "val_top1" and "val_top1" in s["last"]
    assert_rejected(
        s,
        "train-summary",
        ("best/metric", "val_top5"),
        ("device", "tpu"),
        ("last/train_loss",),
        ("last/val_top1",),
        ("world_size", 0),
        ("best/value", 2.0),
        ("finished", "yes"),
        ("steps", 1.5),
        ("train_samples", 0),
    )
    # a run stopped before its first epoch ended: no epoch metrics yet
    from gknet.training import TrainConfig, train

    cfg = read(run / "config.json")
    cfg.update(out=str(tmp_path / "stopped"), epochs=2)
    train(TrainConfig(**cfg), say=lambda m: None, progress=False, stop_after_steps=1)
    stopped = read(tmp_path / "stopped" / "summary.json")
    assert_valid(stopped, "train-summary")
    assert_valid(read(tmp_path / "stopped" / "config.json"), "train-config")
    assert stopped["last"] == {} and not stopped["finished"] and stopped["best"]["epoch"] is None


def test_eval_per_sample_lines_match_the_schema(run: Path, tmp_path: Path) -> None:
    from gkcli.gknet_cli import cli

    jl = tmp_path / "e.jsonl"
    store = run.parent / "j.h5"
    res = CliRunner().invoke(
        cli,
        [
            "eval",
            "--checkpoint",
            str(run / "best.pt"),
            "--store",
            str(store),
            "--split",
            "all",
            "--per-sample",
            str(jl),
            "--speed-runs",
            "0",
        ],
    )
    assert res.exit_code == 0, res.output
    lines = [json.loads(x) for x in jl.read_text().splitlines()]
    from gkdata.store import open_store

    s = open_store(store)  # an image without ground-truth grasps is left out (listed in the summary)
    try:
        judged = [k for k in s.keys if len(s.read(k, "grasps")["grasps"])]
    finally:
        s.close()
    assert len(s.keys) == 4 and [r["key"] for r in lines] == judged
    for row in lines:
        assert_valid(row, "eval-row")
    row = lines[0]
    none = {**row, "predictions": 0, "score": None, "top1": False, "top5": False}
    some = {**row, "predictions": 3, "score": 0.4, "top1": True, "top5": True}
    assert_valid(none, "eval-row")
    assert_valid(some, "eval-row")
    assert_rejected(
        some,
        "eval-row",
        ("score",),
        ("top5", False),
        ("score", None),
        ("predictions", 0),
        ("top1", "yes"),
        ("grasps", -1),
        ("key", ""),
        ("extra", 1),
    )
    assert_rejected(none, "eval-row", ("score", 0.5), ("top5", True))
    assert_rejected(
        {**row, "predictions_no_filter": 2, "top1_no_filter": True, "top5_no_filter": True},
        "eval-row",
        ("top5_no_filter", False),
        ("predictions_no_filter", 0),
    )
