"""Decisions taken on an exception's type or ``kind``, never on its text (issue 28.15; STYLE.md 12).

Each case builds the input that takes one branch and checks the branch's own result."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from gkdata.readers.jacquard import parse_jacquard_grasps
from gknet.checkpoint import CheckpointError, load_checkpoint
from gknet.training import TrainingError


def test_jacquard_line_problems_say_which_check_failed() -> None:
    text = "1;2;3;4\n1;2;3;4;0x5\n10;20;0;8;4\n"
    g, problems = parse_jacquard_grasps(text, file="k_grasps.txt")
    assert g.shape == (1, 5) and g[0, :4].tolist() == [10, 20, 8, 4]
    assert [(p.kind, p.line, p.message) for p in problems] == [
        ("malformed_line", 1, "expected 5 fields 'x;y;theta;opening;jaw', found 4; line dropped"),
        ("malformed_line", 2, "a field is not a plain decimal number; line dropped"),
    ]


@pytest.mark.filterwarnings("ignore")  # torch's notes on TorchScript and on torch.jit.save
def test_a_torchscript_archive_is_refused_as_code_not_weights(tmp_path: Path) -> None:
    """TorchScript is recognised by its archive (constants.pkl), not by torch's message; a plain
    torch file that is no checkpoint gets the other message."""
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), str(tmp_path / "ts.pt"))
    torch.save({"a": 1}, tmp_path / "plain.pt")
    with pytest.raises(CheckpointError) as ts:
        load_checkpoint(tmp_path / "ts.pt")
    assert "loads without running code" in str(ts.value) and "weights_only" not in str(ts.value)
    with pytest.raises(CheckpointError, match="no format 'gknet-checkpoint'"):
        load_checkpoint(tmp_path / "plain.pt")


def test_training_error_carries_its_kind() -> None:
    assert TrainingError("x").kind == "stopped"
    assert TrainingError("x", kind="non_finite").kind == "non_finite"
