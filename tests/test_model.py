"""GKNet model: output contract per arch, initialisation, non-local block, wiring, parameter counts
against the paper and torchvision's published counts, input checks, loading local weights."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from gknet.decode import PRESETS, decode
from gknet.models import (
    ARCHS,
    HEATMAP_BIAS,
    PAPER_BACKBONE_PARAMS,
    NonLocalBlock,
    build_model,
    count_parameters,
    gknet_heads,
    load_init_weights,
    parameter_breakdown,
)

C = 18


def _small(arch: str) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model(arch, C).eval()


@pytest.mark.parametrize(
    "arch", [a for a in ARCHS if not ARCHS[a].release]
)  # release archs: test_release_archs.py
def test_output_keys_and_shapes(arch: str) -> None:
    model = _small(arch)
    x = torch.randn(2, 3, 64, 96)  # non-square: catches an H / W swap
    with torch.no_grad():
        out = model(x)
    assert set(out) == set(gknet_heads(C))
    expected = {"lm": C, "rm": C, "lm_tag": 1, "rm_tag": 1, "lm_reg": 2, "rm_reg": 2, "ct": 1}
    for name, ch in expected.items():
        assert tuple(out[name].shape) == (2, ch, 16, 24), name
        assert torch.isfinite(out[name]).all(), name


def test_outputs_feed_the_decoder() -> None:
    model = _small("dla34-tiny")
    with torch.no_grad():
        out = model(torch.randn(1, 3, 64, 64))
    dec = decode(out, PRESETS["cornell"], h=20.0)
    assert dec.grasps.shape == (1, 100, 5)
    assert dec.valid.dtype == torch.bool


def test_ct_offset_head_optional() -> None:
    model = build_model("dla34-tiny", C, ct_offset=True).eval()
    with torch.no_grad():
        out = model(torch.randn(1, 3, 32, 32))
    assert tuple(out["ct_reg"].shape) == (1, 2, 8, 8)


def test_heatmap_bias_prior_and_zero_bias_elsewhere() -> None:
    model = build_model("dla34", C)
    for name, head in model.heads.items():
        bias = head[2].bias
        if name in ("lm", "rm", "ct"):
            assert torch.all(bias == torch.tensor(HEATMAP_BIAS)), name
        else:
            assert torch.all(bias == 0), name
    assert HEATMAP_BIAS == -2.19
    assert abs(torch.sigmoid(torch.tensor(HEATMAP_BIAS)).item() - 0.1) < 1e-3
    assert model.heads["lm"][0].out_channels == 256  # head_conv 256 for DLA
    assert build_model("resnet18", C).heads["lm"][0].out_channels == 64


def test_non_local_block_is_identity_at_init() -> None:
    torch.manual_seed(0)
    block = NonLocalBlock(16)
    assert block.inner_channels == 8
    x = torch.randn(2, 16, 8, 12)
    for mode in (block.train, block.eval):
        mode()
        assert torch.equal(block(x), x)


def test_non_local_block_equals_the_embedded_gaussian_formula() -> None:
    torch.manual_seed(0)
    block = NonLocalBlock(8).eval()
    with torch.no_grad():
        block.out_bn.weight.uniform_(0.5, 1.5)
        block.out_bn.bias.uniform_(-0.5, 0.5)
        x = torch.randn(1, 8, 6, 4)
        got = block(x)
        theta = block.theta(x).flatten(2)[0].T  # (HW, 4)
        phi = F.max_pool2d(block.phi(x), 2).flatten(2)[0]  # (4, HW/4)
        g = F.max_pool2d(block.g(x), 2).flatten(2)[0].T  # (HW/4, 4)
        y = torch.softmax(theta @ phi, dim=-1) @ g  # (HW, 4), no 1/sqrt(d) scaling
        y = y.T.reshape(1, 4, 6, 4)
        want = x + block.out_bn(block.out(y))
    assert torch.allclose(got, want, atol=1e-5)
    assert not torch.allclose(got, x)


def test_validation_branch_bypasses_the_non_local_block() -> None:
    model = _small("dla34-tiny")
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        before = model(x)
        model.non_local.out_bn.weight.fill_(3.0)  # the block is no longer the identity
        after = model(x)
    assert torch.equal(before["ct"], after["ct"])
    for name in ("lm", "rm", "lm_tag", "rm_tag", "lm_reg", "rm_reg"):
        assert not torch.allclose(before[name], after[name]), name


def test_dla34_parameter_count_matches_the_paper() -> None:
    """The paper's 15.74M is the ImageNet DLA-34 (backbone + its 1000-way 1x1 classifier): ours is
    15,742,104 = 15.74M exactly to the paper's precision. The backbone alone is 15,229,104."""
    parts = parameter_breakdown(build_model("dla34", C))
    paper = PAPER_BACKBONE_PARAMS["dla34"]
    assert paper == 15.74e6
    assert parts["base_imagenet"] == 15_742_104
    assert abs(parts["base_imagenet"] - paper) <= 0.005e6  # equal at two decimals of a million
    assert parts["base"] == 15_229_104
    assert abs(parts["base"] - paper) / paper < 0.035  # backbone without classifier: 3.2% below
    assert parts["total"] == parts["base"] + parts["neck"] + parts["non_local"] + parts["heads"]
    assert parts["non_local"] == 3 * (64 * 32 + 32) + (32 * 64 + 64) + 2 * 64


@pytest.mark.parametrize(
    ("arch", "torchvision_count"),
    [
        ("resnet18", 11_689_512),  # torchvision resnet18
        ("resnet50", 25_557_032),  # torchvision resnet50 (the paper's 25.56M)
        ("vgg16", 138_365_992),  # torchvision vgg16_bn
        ("alexnet", 61_100_840),  # torchvision alexnet
    ],
)
def test_ablation_backbones_match_published_classifier_counts(arch: str, torchvision_count: int) -> None:
    parts = parameter_breakdown(build_model(arch, C))
    assert parts["base_imagenet"] == torchvision_count
    paper = PAPER_BACKBONE_PARAMS[arch]
    if paper is not None:
        assert abs(parts["base_imagenet"] - paper) <= 0.005e6


def test_tiny_variants_are_small() -> None:
    for arch in ("dla34-tiny", "resnet18-tiny"):
        n = count_parameters(build_model(arch, C))
        assert 0.3e6 < n < 1.5e6, (arch, n)
        assert ARCHS[arch].paper_params is None
    assert count_parameters(build_model("dla34", C, width=0.5)) < count_parameters(build_model("dla34", C))


@pytest.mark.parametrize("shape", [(1, 3, 100, 96), (1, 3, 64, 48), (3, 64, 64)])
def test_bad_input_size_is_a_clear_error(shape: tuple[int, ...]) -> None:
    model = _small("dla34-tiny")
    with pytest.raises(ValueError, match="multiples of 32|\\(B, 3, H, W\\)"):
        model(torch.zeros(shape))


def test_unknown_arch_and_bad_arguments() -> None:
    with pytest.raises(ValueError, match="unknown arch"):
        build_model("hourglass104", C)
    with pytest.raises(ValueError, match="num_classes"):
        build_model("dla34-tiny", 0)


def _centernet_name(key: str) -> str:
    """Our key -> the name a CenterNet / GKNet DLASeg checkpoint (DataParallel) uses."""
    key = key.replace("neck.dla_up.", "dla_up.").replace("neck.ida_up.", "ida_up.").replace("heads.", "")
    key = key.replace("non_local.out_bn.", "non_local.W_z.1.").replace("non_local.out.", "non_local.W_z.0.")
    key = key.replace("non_local.g.", "non_local.g.0.").replace("non_local.phi.", "non_local.phi.0.")
    return "module." + key


def test_load_init_weights_from_a_centernet_style_checkpoint(tmp_path) -> None:
    torch.manual_seed(1)
    source = build_model("dla34-tiny", 36)  # 36 classes: the lm / rm final convs will not fit
    with torch.no_grad():
        for p in source.parameters():
            p.add_(torch.randn_like(p))
    state = {_centernet_name(k): v for k, v in source.state_dict().items()}
    state["module.hm.2.weight"] = torch.zeros(80, 32, 1, 1)  # CenterNet's COCO head
    state["module.dla_up.ida_0.proj_1.conv.conv_offset_mask.weight"] = torch.zeros(27, 128, 3, 3)  # DCN
    state["module.base.level3.project.0.weight"] = torch.zeros(
        32, 16, 1, 1
    )  # the reference's dead projection
    path = tmp_path / "model_last.pth"
    torch.save({"epoch": 15, "state_dict": state}, path)

    torch.manual_seed(2)
    target = build_model("dla34-tiny", C)
    report = load_init_weights(target, path)  # default key map: CenterNet / GKNet

    mine = target.state_dict()
    src = source.state_dict()
    for k in (
        "base.base_layer.0.weight",
        "neck.dla_up.ida_0.proj_1.conv.weight",
        "neck.ida_up.node_2.actf.0.running_mean",
        "non_local.out.weight",
        "non_local.g.weight",
        "heads.ct.2.bias",
        "heads.lm_tag.0.weight",
    ):
        assert k in report.loaded, k
        assert torch.equal(mine[k], src[k]), k
    for k in ("module.lm.2.weight", "module.lm.2.bias", "module.rm.2.weight", "module.rm.2.bias"):
        assert "shape" in report.skipped[k], report.skipped[k]
    assert "(36, 32, 1, 1) in the file, (18, 32, 1, 1) in the model" in report.skipped["module.lm.2.weight"]
    assert "no model tensor" in report.skipped["module.hm.2.weight"]
    assert "deformable" in report.skipped["module.dla_up.ida_0.proj_1.conv.conv_offset_mask.weight"]
    assert "never used" in report.skipped["module.base.level3.project.0.weight"]
    assert set(report.missing) == {
        "heads.lm.2.weight",
        "heads.lm.2.bias",
        "heads.rm.2.weight",
        "heads.rm.2.bias",
    }
    assert len(report.loaded) == len(mine) - 4
    assert not torch.equal(
        mine["heads.lm.2.weight"], torch.zeros_like(mine["heads.lm.2.weight"])
    )  # left at init
    assert "loaded" in str(report)


def test_load_init_weights_class_shift_for_gknet_checkpoints(tmp_path) -> None:
    """GKNet's channel j is the angle 180 (j + 1) / C - 90 degrees, our class c is 180 c / C - 90:
    with class_shift=1 our channel c takes the file's channel c - 1 (mod C)."""
    source = build_model("dla34-tiny", C)
    with torch.no_grad():
        source.heads["lm"][2].bias.copy_(torch.arange(C, dtype=torch.float32))
        source.heads["rm"][2].weight.copy_(
            torch.arange(C, dtype=torch.float32)[:, None, None, None].expand_as(source.heads["rm"][2].weight)
        )
    path = tmp_path / "gknet.pth"
    torch.save({"state_dict": {_centernet_name(k): v for k, v in source.state_dict().items()}}, path)
    model = build_model("dla34-tiny", C)
    load_init_weights(model, path, class_shift=1)
    want = torch.tensor([(c - 1) % C for c in range(C)], dtype=torch.float32)
    assert torch.equal(model.heads["lm"][2].bias, want)
    assert torch.equal(model.heads["rm"][2].weight[:, 0, 0, 0], want)
    assert torch.equal(model.heads["ct"][2].bias, source.heads["ct"][2].bias)  # not a class map
    load_init_weights(model, path)
    assert torch.equal(model.heads["lm"][2].bias, torch.arange(C, dtype=torch.float32))


def test_load_init_weights_refuses_urls_and_missing_files(tmp_path) -> None:
    model = build_model("dla34-tiny", C)
    with pytest.raises(ValueError, match="local files only"):
        load_init_weights(model, "https://example.org/ctdet_coco_dla_2x.pth")
    with pytest.raises(FileNotFoundError):
        load_init_weights(model, tmp_path / "absent.pth")
    bad = tmp_path / "list.pth"
    torch.save([1, 2, 3], bad)
    with pytest.raises(ValueError, match="state dict"):
        load_init_weights(model, bad)


def test_load_init_weights_imagenet_key_map(tmp_path) -> None:
    torch.manual_seed(3)
    donor = build_model("dla34-tiny", C)
    state = {k[len("base.") :]: v for k, v in donor.state_dict().items() if k.startswith("base.")}
    state["fc.weight"] = torch.zeros(1000, 128, 1, 1)
    path = tmp_path / "dla34-imagenet.pth"
    torch.save(state, path)
    model = build_model("dla34-tiny", C)
    report = load_init_weights(model, path, key_map="imagenet")
    assert all(k.startswith("base.") for k in report.loaded)
    assert len(report.loaded) == len(state) - 1
    assert list(report.skipped) == ["fc.weight"]
    assert torch.equal(
        model.state_dict()["base.level5.root.conv.weight"], donor.state_dict()["base.level5.root.conv.weight"]
    )


def test_bilinear_upsampling_at_init() -> None:
    """The IDA-up transposed convs start as bilinear x2 / x4: a constant map stays constant inside."""
    model = build_model("dla34-tiny", C)
    up = model.neck.ida_up.up_2  # x4
    x = torch.ones(1, up.in_channels, 4, 4)
    with torch.no_grad():
        y = up(x)
    assert y.shape[-2:] == (16, 16)
    assert torch.allclose(y[..., 2:-2, 2:-2], torch.ones_like(y[..., 2:-2, 2:-2]))
    assert math.isclose(up.weight[0, 0].sum().item(), 16.0, rel_tol=1e-6)
