"""The release's seven architectures: state-dict keys and shapes against a fixture derived from the
release's network files, the key map, forward contracts at small widths, the hourglass's stacks in
training, the deformable nodes, 1.0 checkpoints' arch names, and `gknet archs`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from gknet.checkpoint import CHECKPOINT_VERSION, load_checkpoint, save_checkpoint
from gknet.losses import gknet_loss
from gknet.models import (
    ARCHS,
    RELEASE_ARCHS,
    build_model,
    count_parameters,
    gknet_heads,
    map_release_state_dict,
    parameter_breakdown,
)
from gknet.models.dcn import DCN
from gknet.models.dla import DLASegGKNet
from gknet.models.gknet import GKNet

FIXTURE = json.loads((Path(__file__).parent / "fixtures" / "release_params.json").read_text())


def _meta(arch: str, num_classes: int) -> torch.nn.Module:
    with torch.device("meta"):  # shapes only: fast even for hg104
        return build_model(arch, num_classes)


def test_the_release_has_exactly_our_seven() -> None:
    assert (
        set(FIXTURE["archs"])
        == set(RELEASE_ARCHS)
        == {"dla34", "resnet18", "resnet50", "vgg16", "alexnet", "hg52", "hg104"}
    )
    assert all(ARCHS[a].release and ARCHS[a].ct_offset for a in RELEASE_ARCHS)
    assert not any(ARCHS[a].release for a in ARCHS if a not in RELEASE_ARCHS)


@pytest.mark.parametrize("arch", sorted(FIXTURE["archs"]))
def test_state_dict_keys_and_shapes_are_the_releases(arch: str) -> None:
    """Our build_model(arch, 36) holds exactly the release's tensors (after its key map), same shapes;
    with 18 classes exactly the fixture's Cornell changes differ."""
    entry = FIXTURE["archs"][arch]
    release = {k: tuple(s) for k, s in entry["ajd"]}
    mapped, dropped = map_release_state_dict(arch, release)  # the map only renames: values pass through
    ours = {k: tuple(v.shape) for k, v in _meta(arch, 36).state_dict().items()}
    assert ours == mapped
    cornell = dict(release)
    cornell.update({k: tuple(s) for k, s in entry["cornell_changes"]})
    ours18 = {k: tuple(v.shape) for k, v in _meta(arch, 18).state_dict().items()}
    assert ours18 == map_release_state_dict(arch, cornell)[0]
    changed = {k for k, _ in entry["cornell_changes"]}
    stacks = 2 if arch == "hg104" else 1
    assert len(changed) == 4 * stacks and all(k.split(".")[0] in ("lm", "rm") for k in changed)
    assert not dropped or arch == "dla34"


def test_release_key_map_drops_only_the_unused_dla_tensors() -> None:
    release = {k: torch.empty(0) for k, _ in FIXTURE["archs"]["dla34"]["ajd"]}
    prefixed = {"module." + k: v for k, v in release.items()}
    mapped, dropped = map_release_state_dict("dla34", prefixed)
    assert sorted(k for k in dropped if ".fc." in k) == ["module.base.fc.bias", "module.base.fc.weight"]
    projections = sorted(k for k in dropped if ".project." in k)
    assert len(projections) == 12 and all(
        k.startswith(("module.base.level3.project.", "module.base.level4.project.")) for k in projections
    )
    assert len(dropped) == 14 and len(mapped) == len(release) - 14
    assert all(not k.startswith("module.") for k in mapped)
    assert "ImageNet classifier" in dropped["module.base.fc.weight"]
    with pytest.raises(ValueError, match="no architecture 'dla34-plain'"):
        map_release_state_dict("dla34-plain", release)


def test_dla34_has_the_sixteen_deformable_nodes_and_plain_has_none() -> None:
    dcn = [n for n, m in _meta("dla34", 36).named_modules() if isinstance(m, DCN)]
    assert len(dcn) == 16
    assert sum(n.startswith("dla_up.") for n in dcn) == 12 and sum(n.startswith("ida_up.") for n in dcn) == 4
    assert all(n.rsplit(".", 2)[-2].startswith(("proj_", "node_")) and n.endswith(".conv") for n in dcn)
    assert not any(isinstance(m, DCN) for m in _meta("dla34-plain", 36).modules())


_SMALL = {
    "dla34": (0.25, 64),
    "resnet18": (0.25, 64),
    "resnet50": (0.125, 64),
    "vgg16": (0.125, 64),
    "alexnet": (0.25, 64),
    "hg52": (0.0625, 128),
    "hg104": (0.0625, 128),
}


@pytest.mark.parametrize("arch", list(RELEASE_ARCHS))
def test_forward_contract_at_a_small_width(arch: str) -> None:
    torch.manual_seed(0)
    width, side = _SMALL[arch]
    model = build_model(arch, 18, width=width).eval()
    x = torch.randn(1, 3, side, 2 * side)  # non-square: catches an H / W swap
    with torch.no_grad():
        out = model(x)
    assert set(out) == set(gknet_heads(18, ct_offset=True))
    for name, channels in gknet_heads(18, ct_offset=True).items():
        assert tuple(out[name].shape) == (1, channels, side // 4, side // 2), name
        assert torch.isfinite(out[name]).all(), name
    bad = side + ARCHS[arch].input_multiple // 2
    with pytest.raises(ValueError, match=f"multiples of {ARCHS[arch].input_multiple}"):
        model(torch.zeros(1, 3, bad, bad))


def test_alexnet_needs_64_pixels() -> None:
    model = build_model("alexnet", 18, width=0.25).eval()
    with pytest.raises(ValueError, match="at least 64"):
        model(torch.zeros(1, 3, 32, 32))


def test_validation_heads_bypass_the_release_non_local_block() -> None:
    torch.manual_seed(0)
    model = build_model("resnet18", 18, width=0.25).eval()
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        before = model(x)
        model.non_local.W_z[1].weight.fill_(3.0)  # starts at zero (identity); no longer
        after = model(x)
    for name in ("ct", "ct_reg"):
        assert torch.equal(before[name], after[name]), name
    for name in ("lm", "rm", "lm_tag", "rm_tag", "lm_reg", "rm_reg"):
        assert not torch.allclose(before[name], after[name]), name


def _targets(batch: int, classes: int, side: int) -> dict[str, torch.Tensor]:
    h = side // 4
    t = {
        "lm": torch.zeros(batch, classes, h, h),
        "rm": torch.zeros(batch, classes, h, h),
        "ct": torch.zeros(batch, 1, h, h),
        "mask": torch.ones(batch, 1, dtype=torch.bool),
    }
    for k, (c, y, x) in {"lm": (3, 5, 4), "rm": (3, 5, 12), "ct": (0, 5, 8)}.items():
        t[k][:, c, y, x] = 1.0
        t[f"{k}_index"] = torch.full((batch, 1), y * h + x, dtype=torch.int64)
        t[f"{k}_offset"] = torch.full((batch, 1, 2), 0.25)
    return t


def test_hg104_trains_on_both_stacks_and_evaluates_the_last() -> None:
    torch.manual_seed(0)
    model = build_model("hg104", 18, width=0.0625)
    x = torch.randn(2, 3, 128, 128)
    model.train()
    stacks = model(x)
    assert isinstance(stacks, list) and len(stacks) == 2
    t = _targets(2, 18, 128)
    total, parts = gknet_loss(stacks, t)
    each = [gknet_loss(s, t) for s in stacks]
    assert torch.allclose(
        total, (each[0][0] + each[1][0]) / 2
    )  # the release: sum over stacks of loss / stacks
    assert abs(parts["focal_lm"] - (each[0][1]["focal_lm"] + each[1][1]["focal_lm"]) / 2) < 1e-6
    assert each[0][1]["total"] != each[1][1]["total"]
    total.backward()
    assert model.lm[0][1].weight.grad.abs().sum() > 0 and model.lm[1][1].weight.grad.abs().sum() > 0
    assert model.inters[0].conv1.weight.grad.abs().sum() > 0
    model.eval()
    with torch.no_grad():
        last = model(x)
    assert isinstance(last, dict) and set(last) == set(gknet_heads(18, ct_offset=True))
    with pytest.raises(ValueError, match="empty list"):
        gknet_loss([], t)


def test_hg52_is_one_stack_and_returns_a_dict_in_training() -> None:
    model = build_model("hg52", 18, width=0.0625).train()
    assert model.stacks == 1 and not hasattr(model, "inters_") or len(model.inters_) == 0
    assert isinstance(model(torch.randn(2, 3, 128, 128)), dict)


def test_parameter_counts_of_the_release_archs() -> None:
    """DLA-34's backbone as the paper counts it (with its ImageNet classifier) is the paper's 15.74M;
    the deformable neck adds the 16 offset branches (27 outputs each, 3x3) to the plain one."""
    dla, plain = parameter_breakdown(_meta("dla34", 36)), parameter_breakdown(_meta("dla34-plain", 36))
    assert dla["base_imagenet"] == plain["base_imagenet"] == 15_742_104
    offsets = sum(
        m.conv_offset_mask.weight.numel() + m.conv_offset_mask.bias.numel()
        for m in _meta("dla34", 36).modules()
        if isinstance(m, DCN)
    )
    assert dla["neck"] == plain["neck"] + offsets
    assert parameter_breakdown(_meta("resnet50", 36))["base_imagenet"] == 25_557_032  # the paper's 25.56M
    hg52, hg104 = count_parameters(_meta("hg52", 36)), count_parameters(_meta("hg104", 36))
    assert 1.9 < hg104 / hg52 < 2.1
    for arch in RELEASE_ARCHS:
        total = sum(
            torch.Size(s).numel()
            for k, s in FIXTURE["archs"][arch]["ajd"]
            if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))
        )
        dropped = sum(
            torch.Size(s).numel()
            for k, s in FIXTURE["archs"][arch]["ajd"]
            if k.startswith(("base.fc.", "base.level3.project.", "base.level4.project."))
            and not k.endswith(("running_mean", "running_var", "num_batches_tracked"))
        )
        assert count_parameters(_meta(arch, 36)) == total - dropped, arch


def test_archs_command_json() -> None:
    from gkcli.gknet_cli import cli

    res = CliRunner().invoke(cli, ["archs", "--json"])
    assert res.exit_code == 0, res.output
    rows = {r["arch"]: r for r in json.loads(res.stdout)}
    assert set(rows) == set(ARCHS)
    assert rows["dla34"]["backbone"] == 15_742_104 and rows["dla34"]["paper_backbone"] == 15.74e6
    assert rows["dla34"]["total_ajd"] - rows["dla34"]["total_cornell"] == 2 * 18 * (
        256 + 1
    )  # lm, rm: 1x1 from 256
    assert rows["hg104"]["total_ajd"] - rows["hg104"]["total_cornell"] == 2 * 2 * 18 * (
        256 + 1
    )  # and per stack
    assert rows["resnet50"]["paper_backbone"] == 25.56e6 and rows["resnet50"]["backbone"] == 25_557_032
    assert (
        rows["dla34-tiny"]["paper_backbone"] is None
        and rows["dla34"]["release"]
        and not rows["dla34-plain"]["release"]
    )
    text = CliRunner().invoke(cli, ["archs"])
    assert text.exit_code == 0 and "15.74M" in text.output and "hg104" in text.output


def _plain_checkpoint(path: Path, version: str, arch: str) -> GKNet:
    torch.manual_seed(4)
    model = build_model("dla34-plain", 18, width=0.25)
    payload = {
        "model": model.state_dict(),
        "arch": {"arch": arch, "num_classes": 18, "width": 0.25, "non_local": True},
        "config": {"arch": arch},
        "normalization": {"mean": [0.0] * 3, "std": [1.0] * 3},
        "input_size": 64,
        "num_classes": 18,
        "format_version": version,
    }
    save_checkpoint(path, payload)
    return model


def test_format_1_0_checkpoints_named_the_plain_network(tmp_path: Path) -> None:
    """A 1.0 checkpoint's 'dla34' was the plain network: it loads as dla34-plain with its weights;
    a 1.1 'dla34' is the deformable one."""
    from gknet.predict import load_model

    assert CHECKPOINT_VERSION in ("1.1", "1.2")  # 1.2 added optional fields only
    old = tmp_path / "old.pt"
    source = _plain_checkpoint(old, "1.0", "dla34")
    ck = load_checkpoint(old)
    assert ck["arch"]["arch"] == "dla34-plain" and ck["config"]["arch"] == "dla34-plain"
    model, _ = load_model(old)
    assert isinstance(model, GKNet)
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), source.state_dict().values()))
    for name in ("resnet18", "resnet50", "vgg16", "alexnet"):
        save_checkpoint(
            tmp_path / "n.pt", {**torch.load(old, weights_only=True), "arch": {"arch": name}, "config": {}}
        )
        assert load_checkpoint(tmp_path / "n.pt")["arch"]["arch"] == f"{name}-plain"
    save_checkpoint(tmp_path / "t.pt", {**torch.load(old, weights_only=True), "arch": {"arch": "dla34-tiny"}})
    assert load_checkpoint(tmp_path / "t.pt")["arch"]["arch"] == "dla34-tiny"  # unchanged names stay
    new = tmp_path / "new.pt"
    _plain_checkpoint(new, CHECKPOINT_VERSION, "dla34")
    assert load_checkpoint(new)["arch"]["arch"] == "dla34"
    from gknet.checkpoint import CheckpointError

    with pytest.raises(
        CheckpointError, match="do not fit"
    ):  # 1.1 'dla34' is DLASegGKNet: plain weights do not fit
        load_model(new)
    assert isinstance(build_model("dla34", 18, width=0.25), DLASegGKNet)
