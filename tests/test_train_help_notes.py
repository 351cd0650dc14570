"""gknet train's help says how the split is drawn for every store, and a paper recipe without
starting weights says that its lr is the paper's for them (issue 28, point 12)."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner
from factories import write_jacquard

from gkcli.gknet_cli import cli
from gkdata.ingest import IngestOptions, ingest
from gknet.training.recipes import SCRATCH_LR, load_recipe


def test_help_says_when_the_split_is_object_wise() -> None:
    r = CliRunner(env={"COLUMNS": "400"}).invoke(cli, ["train", "--help"])
    text = " ".join(r.output.split())
    assert r.exit_code == 0
    assert "Splits are object-wise." not in text  # untrue for a store without object ids
    assert "object-wise (by object id) unless --split-mode image" in text
    assert "a store without object ids" in text and "needs --split-mode image" in text


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("note")
    write_jacquard(root / "src", 2, 1, size=64, seed=3)
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "j.h5")))
    return root / "j.h5"


def _start(store: Path, tmp_path: Path, *extra: str) -> str:
    """stderr of a train call that stops right after its settings are checked (the run folder
    already holds a run): what a user sees before any training."""
    out = tmp_path / "run"
    out.mkdir(exist_ok=True)
    (out / "last.pt").write_bytes(b"")
    r = CliRunner().invoke(cli, ["train", "--store", str(store), "--out", str(out), *extra])
    assert r.exit_code == 3 and "already holds a run" in r.stderr, r.output
    return r.stderr


def test_a_paper_recipe_without_init_names_the_scratch_lr(store: Path, tmp_path: Path) -> None:
    paper_lr = load_recipe("paper-ajd").settings["lr"]
    assert paper_lr == 1.25e-4  # the paper's Adam rate, 'Deep Network Architecture and Training'
    err = _start(store, tmp_path, "--recipe", "paper-ajd")
    notes = [line for line in err.splitlines() if line.startswith("note:")]
    assert len(notes) == 1, err
    assert SCRATCH_LR == 1e-3  # benchmarks/bench_train_synth.py's default, a from-scratch run
    assert "lr 1.25e-4 is the paper's" in notes[0] and "--init" in notes[0] and "--lr 1e-3" in notes[0]
    # the note is not shown when the lr was chosen, or starting weights are given, or no recipe is used
    assert "note:" not in _start(store, tmp_path, "--recipe", "paper-ajd", "--lr", "1e-3")
    weights = tmp_path / "w.pt"
    weights.write_bytes(b"x")
    assert "note:" not in _start(store, tmp_path, "--recipe", "paper-ajd", "--init", str(weights))
    assert "note:" not in _start(store, tmp_path)
