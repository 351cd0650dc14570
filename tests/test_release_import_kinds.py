"""gknet import-official refuses tensors whose kind cannot stand for the network's weights: sparse
(or any non-dense) layouts, complex and quantized tensors, integer weights where the network holds
floats and floats where it holds integer counters (issue 25, point 8). One line naming the tensor
and its dtype / layout, exit 3 as every other refused checkpoint, nothing written."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from gkcli.gknet_cli import cli
from gknet.models import build_model
from gknet.models.release_import import ReleaseImportError, convert_release_state_dict


@pytest.fixture(scope="module")
def state() -> dict[str, torch.Tensor]:
    """A release-layout AlexNet (Cornell, 18 classes): dense float32 weights, int64 counters."""
    torch.manual_seed(0)
    return {k: v.clone() for k, v in build_model("alexnet", 18).state_dict().items()}


def _cases(state: dict[str, torch.Tensor]) -> dict[str, tuple[str, torch.Tensor, str]]:
    weight = next(k for k, v in state.items() if v.is_floating_point() and v.dim() == 4)
    counter = next(k for k in state if k.endswith("num_batches_tracked"))
    w = state[weight]
    return {
        "sparse": (weight, w.to_sparse(), "layout sparse_coo"),
        "int32": (weight, w.to(torch.int32), "dtype int32"),
        "bool": (weight, w > 0, "dtype bool"),
        "complex64": (weight, w.to(torch.complex64), "complex dtype complex64"),
        "float counter": (counter, state[counter].to(torch.float32), "dtype float32"),
    }


def test_each_wrong_kind_is_refused_naming_key_and_kind(state) -> None:
    for name, (key, value, kind) in _cases(state).items():
        bad = {**state, key: value}
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the complex cast's UserWarning must never be reached
            with pytest.raises(ReleaseImportError) as info:
                convert_release_state_dict("alexnet", "cornell", bad, source="f.pth")
        msg = str(info.value)
        assert f"tensor {key!r} has {kind};" in msg, (name, msg)


def test_what_the_release_holds_passes(state) -> None:
    """Dense float32 weights and int64 counters (the release's files), and float16 weights (a cast
    that loses nothing an import cares about), are accepted."""
    ours, rep = convert_release_state_dict("alexnet", "cornell", state)
    assert rep["tensors"] == len(state)
    half = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
    ours16, _ = convert_release_state_dict("alexnet", "cornell", half)
    assert all(ours16[k].dtype == ours[k].dtype for k in ours)


def test_cli_one_line_exit_3_nothing_written(state, tmp_path: Path) -> None:
    for name, (key, value, kind) in _cases(state).items():
        src = tmp_path / f"{name.replace(' ', '-')}.pth"
        torch.save(
            {"epoch": 3, "state_dict": {"module." + k: v for k, v in {**state, key: value}.items()}}, src
        )
        out = tmp_path / f"{src.stem}.pt"
        r = CliRunner().invoke(
            cli, ["import-official", str(src), "--arch", "alexnet", "--dataset", "cornell", "-o", str(out)]
        )
        assert r.exit_code == 3, (name, r.output)
        assert r.output.count("\n") == 1 and "Traceback" not in r.output and "UserWarning" not in r.output
        assert f"'module.{key}' has {kind};" in r.output, (name, r.output)
        assert not out.exists()
