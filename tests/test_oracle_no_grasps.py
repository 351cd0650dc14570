"""gknet eval --oracle leaves images without ground-truth grasps out of the ceiling and says why
(issue 29, point 3): nothing can be right on them, so they are not misses of the representation."""

from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner
from factories import write_jacquard

from gkcli.gknet_cli import cli
from gkdata.ingest import IngestOptions, ingest
from gknet.evaluate import NO_GRASPS


def _store_with_empty_images(tmp_path: Path) -> tuple[Path, list[str], int]:
    """A Jacquard store of 6 images, 2 of them with an empty grasp file; (path, their keys, total)."""
    write_jacquard(tmp_path / "src", 3, 2, size=256, seed=41)
    files = sorted((tmp_path / "src").glob("*/*_grasps.txt"))
    emptied = files[1::3]
    for f in emptied:
        f.write_text("")
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "j.h5")))
    return tmp_path / "j.h5", sorted(f.name.removesuffix("_grasps.txt") for f in emptied), len(files)


def test_images_without_grasps_are_left_out_of_the_ceiling_with_the_reason(tmp_path: Path) -> None:
    store, empty, total = _store_with_empty_images(tmp_path)
    assert len(empty) == 2 and total == 6
    jl = tmp_path / "rows.jsonl"
    r = CliRunner().invoke(
        cli, ["eval", "--oracle", "--store", str(store), "--per-sample", str(jl), "--json"]
    )
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["selected"] == 6 and rep["samples"] == 4
    assert sorted(u["key"] for u in rep["unusable"]) == empty
    assert {u["reason"] for u in rep["unusable"]} == {NO_GRASPS} == {"no ground-truth grasps"}
    rows = [json.loads(x) for x in jl.read_text().splitlines()]
    assert {x["key"] for x in rows}.isdisjoint(empty) and len(rows) == 4
    # the accuracy is over the 4 images with grasps, and none of the empty ones is a failure
    assert rep["top1_accuracy"] == sum(x["top1"] for x in rows) / 4
    assert not set(rep["failures"]) & set(empty)
    # the table says how many, which and why
    r = CliRunner().invoke(cli, ["eval", "--oracle", "--store", str(store)])
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    assert "4 of the 6 selected" in text and "no ground-truth grasps" in text
    assert all(k in text for k in empty)


def test_a_checkpoint_evaluation_leaves_them_out_too(tmp_path: Path) -> None:
    """The model's accuracy is over the same images as the ceiling: the empty ones are listed, not
    counted as misses (an untrained network; what matters is which images are counted)."""
    import torch

    from gknet.data import GraspDataset
    from gknet.decode import PRESETS
    from gknet.evaluate import evaluate_model
    from gknet.models import build_model

    store, empty, total = _store_with_empty_images(tmp_path)
    torch.manual_seed(0)
    model = build_model("dla34-tiny", 36)
    ds = GraspDataset(str(store), input_size=64, num_classes=36)
    rep = evaluate_model(model, ds, params=PRESETS["ajd"], height=20.0)
    assert (rep["selected"], rep["samples"]) == (total, total - len(empty))
    assert sorted(u["key"] for u in rep["unusable"]) == empty
    assert {u["reason"] for u in rep["unusable"]} == {NO_GRASPS}
    assert {r["key"] for r in rep["per_sample"]}.isdisjoint(empty)
    assert rep["top1_accuracy"] == sum(r["top1"] for r in rep["per_sample"]) / rep["samples"]
