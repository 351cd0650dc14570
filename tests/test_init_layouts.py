"""gknet train --init by key layout: CenterNet's COCO DLA-34, the ImageNet DLA-34, torchvision's
ResNet / VGG-16-BN / AlexNet. The state dicts are built here from those projects' published
network definitions (xingyizhou/CenterNet pose_dla_dcn.py, ucbdrive/dla dla.py, pytorch/vision
resnet.py / vgg.py / alexnet.py): names and shapes only, every value distinct, so a test can check
that each file tensor lands in the model tensor it should and nowhere else."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
import torch

from gknet.models import build_model
from gknet.models.init_layouts import InitLayoutError, detect_layout, init_from_layout

_counter = itertools.count(1)


def _t(*shape: int) -> torch.Tensor:
    """A tensor whose every value says which tensor it is (k + a small ramp)."""
    k = next(_counter)
    n = 1
    for s in shape:
        n *= s
    return (
        (k + torch.arange(n, dtype=torch.float32).reshape(shape) / (10 * n + 1)) if shape else torch.tensor(k)
    )


def _bn(sd: dict, name: str, c: int) -> None:
    sd[f"{name}.weight"], sd[f"{name}.bias"] = _t(c), _t(c)
    sd[f"{name}.running_mean"], sd[f"{name}.running_var"] = _t(c), _t(c)
    sd[f"{name}.num_batches_tracked"] = torch.tensor(next(_counter))


def _basic_block(sd: dict, name: str, cin: int, cout: int) -> None:
    sd[f"{name}.conv1.weight"] = _t(cout, cin, 3, 3)
    _bn(sd, f"{name}.bn1", cout)
    sd[f"{name}.conv2.weight"] = _t(cout, cout, 3, 3)
    _bn(sd, f"{name}.bn2", cout)


def _tree(sd: dict, name: str, levels: int, cin: int, cout: int, level_root: bool, root_dim: int = 0) -> None:
    """DLA's Tree (dla.py): two sub-trees (or two blocks at level 1), a root at level 1 taking
    root_dim channels (2 out, + in with level_root), a 1x1 projection wherever in != out."""
    if root_dim == 0:
        root_dim = 2 * cout
    if level_root:
        root_dim += cin
    if levels == 1:
        _basic_block(sd, f"{name}.tree1", cin, cout)
        _basic_block(sd, f"{name}.tree2", cout, cout)
        sd[f"{name}.root.conv.weight"] = _t(cout, root_dim, 1, 1)
        _bn(sd, f"{name}.root.bn", cout)
    else:
        _tree(sd, f"{name}.tree1", levels - 1, cin, cout, False, 0)
        _tree(sd, f"{name}.tree2", levels - 1, cout, cout, False, root_dim + cout)
    if cin != cout:
        sd[f"{name}.project.0.weight"] = _t(cout, cin, 1, 1)
        _bn(sd, f"{name}.project.1", cout)


def imagenet_dla34(prefix: str = "") -> dict[str, torch.Tensor]:
    """dla34-ba72cf86.pth's keys: DLA([1, 1, 1, 2, 2, 1], [16, 32, 64, 128, 256, 512]) + fc."""
    sd: dict[str, torch.Tensor] = {}
    ch = [16, 32, 64, 128, 256, 512]
    sd["base_layer.0.weight"] = _t(16, 3, 7, 7)
    _bn(sd, "base_layer.1", 16)
    sd["level0.0.weight"] = _t(16, 16, 3, 3)
    _bn(sd, "level0.1", 16)
    sd["level1.0.weight"] = _t(32, 16, 3, 3)
    _bn(sd, "level1.1", 32)
    _tree(sd, "level2", 1, ch[1], ch[2], False)
    _tree(sd, "level3", 2, ch[2], ch[3], True)
    _tree(sd, "level4", 2, ch[3], ch[4], True)
    _tree(sd, "level5", 1, ch[4], ch[5], True)
    sd["fc.weight"], sd["fc.bias"] = _t(1000, 512, 1, 1), _t(1000)
    return {prefix + k: v for k, v in sd.items()}


def _deform_conv(sd: dict, name: str, cin: int, cout: int) -> None:
    """CenterNet's DeformConv: actf = BN + ReLU, conv = DCNv2 (weight, bias, conv_offset_mask 27 ch)."""
    _bn(sd, f"{name}.actf.0", cout)
    sd[f"{name}.conv.weight"], sd[f"{name}.conv.bias"] = _t(cout, cin, 3, 3), _t(cout)
    sd[f"{name}.conv.conv_offset_mask.weight"] = _t(27, cin, 3, 3)
    sd[f"{name}.conv.conv_offset_mask.bias"] = _t(27)


def _ida_up(sd: dict, name: str, o: int, channels: list[int], up_f: list[int]) -> None:
    for i in range(1, len(channels)):
        _deform_conv(sd, f"{name}.proj_{i}", channels[i], o)
        f = int(up_f[i])
        sd[f"{name}.up_{i}.weight"] = _t(o, 1, 2 * f, 2 * f)  # depthwise ConvTranspose2d, no bias
        _deform_conv(sd, f"{name}.node_{i}", o, o)


def centernet_coco_dla34() -> dict[str, torch.Tensor]:
    """ctdet_coco_dla_2x.pth's state dict: DLASeg('dla34', heads {hm: 80, wh: 2, reg: 2},
    down_ratio 4, last_level 5, head_conv 256), 'module.' prefixed as CenterNet saves it."""
    sd = imagenet_dla34("base.")
    channels, scales = [64, 128, 256, 512], [1, 2, 4, 8]
    in_ch = list(channels)
    for i in range(len(channels) - 1):  # DLAUp(startp 2, channels[2:], scales)
        j = -i - 2
        _ida_up(sd, f"dla_up.ida_{i}", channels[j], in_ch[j:], [s // scales[j] for s in scales[j:]])
        scales[j + 1 :] = [scales[j]] * len(scales[j + 1 :])
        in_ch[j + 1 :] = [channels[j]] * len(in_ch[j + 1 :])
    _ida_up(sd, "ida_up", 64, [64, 128, 256], [1, 2, 4])
    for head, n in (("hm", 80), ("wh", 2), ("reg", 2)):
        sd[f"{head}.0.weight"], sd[f"{head}.0.bias"] = _t(256, 64, 3, 3), _t(256)
        sd[f"{head}.2.weight"], sd[f"{head}.2.bias"] = _t(n, 256, 1, 1), _t(n)
    return {"module." + k: v for k, v in sd.items()}


def torchvision_resnet(depth: int) -> dict[str, torch.Tensor]:
    """torchvision resnet18 / resnet50: conv1, bn1, layer1-4 (BasicBlock [2, 2, 2, 2] or
    Bottleneck [3, 4, 6, 3], expansion 4, downsample.0/1 on each layer's first block where
    needed), fc."""
    sd: dict[str, torch.Tensor] = {"conv1.weight": _t(64, 3, 7, 7)}
    _bn(sd, "bn1", 64)
    blocks, bottleneck = ([2, 2, 2, 2], False) if depth == 18 else ([3, 4, 6, 3], True)
    cin = 64
    for li, (n, width) in enumerate(zip(blocks, [64, 128, 256, 512]), start=1):
        cout = width * (4 if bottleneck else 1)
        for b in range(n):
            name = f"layer{li}.{b}"
            if bottleneck:
                sd[f"{name}.conv1.weight"] = _t(width, cin, 1, 1)
                _bn(sd, f"{name}.bn1", width)
                sd[f"{name}.conv2.weight"] = _t(width, width, 3, 3)
                _bn(sd, f"{name}.bn2", width)
                sd[f"{name}.conv3.weight"] = _t(cout, width, 1, 1)
                _bn(sd, f"{name}.bn3", cout)
            else:
                _basic_block(sd, name, cin, cout)
            if b == 0 and (li > 1 or cin != cout):
                sd[f"{name}.downsample.0.weight"] = _t(cout, cin, 1, 1)
                _bn(sd, f"{name}.downsample.1", cout)
            cin = cout
    sd["fc.weight"], sd["fc.bias"] = _t(1000, cin), _t(1000)
    return sd


def torchvision_vgg16_bn() -> dict[str, torch.Tensor]:
    """torchvision vgg16_bn: features (cfg D, conv / BN / ReLU, 'M' a max-pool), classifier 0, 3, 6."""
    cfg = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"]
    sd: dict[str, torch.Tensor] = {}
    i, cin = 0, 3
    for v in cfg:
        if v == "M":
            i += 1
            continue
        sd[f"features.{i}.weight"], sd[f"features.{i}.bias"] = _t(v, cin, 3, 3), _t(v)
        _bn(sd, f"features.{i + 1}", v)
        i, cin = i + 3, v
    for j, (o, n) in {0: (4096, 25088), 3: (4096, 4096), 6: (1000, 4096)}.items():
        sd[f"classifier.{j}.weight"], sd[f"classifier.{j}.bias"] = _t(o, n), _t(o)
    return sd


def torchvision_alexnet() -> dict[str, torch.Tensor]:
    """torchvision alexnet: features 0, 3, 6, 8, 10 (11x11, 5x5, three 3x3), classifier 1, 4, 6."""
    sd: dict[str, torch.Tensor] = {}
    for i, (o, n, k) in {
        0: (64, 3, 11),
        3: (192, 64, 5),
        6: (384, 192, 3),
        8: (256, 384, 3),
        10: (256, 256, 3),
    }.items():
        sd[f"features.{i}.weight"], sd[f"features.{i}.bias"] = _t(o, n, k, k), _t(o)
    for j, (o, n) in {1: (4096, 9216), 4: (4096, 4096), 6: (1000, 4096)}.items():
        sd[f"classifier.{j}.weight"], sd[f"classifier.{j}.bias"] = _t(o, n), _t(o)
    return sd


def _check_landed(model: torch.nn.Module, state: dict, mapping: dict[str, str]) -> None:
    """Every file tensor in ``mapping`` (file key -> model key) is now exactly that model tensor."""
    after = model.state_dict()
    for fk, mk in mapping.items():
        assert torch.equal(after[mk], state[fk].to(after[mk].dtype)), (fk, mk)


def _strip(k: str) -> str:
    return k.removeprefix("module.")


def test_centernet_coco_dla34_into_dla34_loads_backbone_and_both_necks_with_dcn_offsets() -> None:
    state = centernet_coco_dla34()
    assert detect_layout(state) == "centernet-coco-dla34"
    model = build_model("dla34", 18)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    rep = init_from_layout(model, state, "centernet-coco-dla34", family="dla34", release=True, path="ct.pth")
    used = {k: _strip(k) for k in state if not _strip(k).startswith(("hm.", "wh.", "reg.", "base.fc."))}
    used = {k: v for k, v in used.items() if not v.startswith(("base.level3.project", "base.level4.project"))}
    _check_landed(model, state, used)
    assert rep.loaded_parts() == {"backbone": 222, "DLA-up": 114, "IDA-up": 38}
    assert sum("conv_offset_mask" in k for k in rep.loaded) == 32  # 16 DCN layers, weight + bias
    assert rep.new_parts() == {"non-local block": 13, "heads": 32}
    assert set(rep.unused) == {_strip(k) for k in state} - set(used.values())
    after = model.state_dict()
    assert all(torch.equal(after[k], before[k]) for k in rep.new)  # what starts new is untouched
    assert any("DCN offset" in line for line in rep.lines())


def test_centernet_coco_into_plain_dla34_skips_only_the_offset_branches() -> None:
    state = centernet_coco_dla34()
    model = build_model("dla34-plain", 18)
    rep = init_from_layout(model, state, "centernet-coco-dla34", family="dla34", release=False)
    assert rep.loaded_parts() == {"backbone": 222, "DLA-up": 114 - 12 * 2, "IDA-up": 38 - 4 * 2}
    assert sum("DCN offset" in w for w in rep.unused.values()) == 32
    necks = {k: "neck." + _strip(k) for k in state if _strip(k).startswith(("dla_up", "ida_up"))}
    _check_landed(model, state, {k: v for k, v in necks.items() if "conv_offset_mask" not in k})


def test_imagenet_dla34_loads_the_backbone_only() -> None:
    state = imagenet_dla34()
    assert detect_layout(state) == "imagenet-dla34"
    for arch, release in (("dla34", True), ("dla34-plain", False)):
        model = build_model(arch, 36)
        rep = init_from_layout(model, state, "imagenet-dla34", family="dla34", release=release)
        mapping = {
            k: "base." + k for k in state if not k.startswith(("fc.", "level3.project", "level4.project"))
        }
        _check_landed(model, state, mapping)
        assert rep.loaded_parts() == {"backbone": 222} and len(mapping) == 222
        assert sorted(rep.unused) == sorted(set(state) - set(mapping))
        assert "backbone" not in rep.new_parts()


@pytest.mark.parametrize(
    "layout, build, archs",
    [
        ("torchvision-resnet18", lambda: torchvision_resnet(18), ("resnet18", "resnet18-plain")),
        ("torchvision-resnet50", lambda: torchvision_resnet(50), ("resnet50", "resnet50-plain")),
        ("torchvision-vgg16-bn", torchvision_vgg16_bn, ("vgg16", "vgg16-plain")),
        ("torchvision-alexnet", torchvision_alexnet, ("alexnet", "alexnet-plain")),
    ],
)
def test_torchvision_classifiers_load_into_their_backbone(layout: str, build, archs: tuple[str, str]) -> None:
    state = build()
    assert detect_layout(state) == layout
    for arch in archs:
        release = not arch.endswith("-plain")
        model = build_model(arch, 18)
        family = arch.removesuffix("-plain")
        rep = init_from_layout(model, state, layout, family=family, release=release)
        mapping = {
            k: (k if release else "base." + k) for k in state if not k.startswith(("fc.", "classifier."))
        }
        _check_landed(model, state, mapping)
        assert rep.loaded_parts() == {"backbone": len(mapping)}
        assert set(rep.unused) == {k for k in state if k.startswith(("fc.", "classifier."))}
        assert "backbone" not in rep.new_parts() and rep.new_parts()["heads"] > 0


def test_a_layout_into_another_family_or_a_truncated_file_is_refused_untouched() -> None:
    model = build_model("resnet18", 18)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(InitLayoutError, match="fits dla34, not a resnet18"):
        init_from_layout(model, imagenet_dla34(), "imagenet-dla34", family="resnet18", release=True)
    truncated = torchvision_resnet(18)
    del truncated["layer4.1.bn2.weight"]
    with pytest.raises(InitLayoutError, match="refusing a partial load"):
        init_from_layout(model, truncated, "torchvision-resnet18", family="resnet18", release=True)
    tiny = build_model("dla34-tiny", 18)
    with pytest.raises(InitLayoutError, match="has no place"):
        init_from_layout(tiny, imagenet_dla34(), "imagenet-dla34", family="dla34", release=False)
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
    assert detect_layout({"w": torch.zeros(3)}) is None


def test_train_init_by_layout_reports_parts_and_records_them(tmp_path: Path) -> None:
    """gknet.training with an ImageNet ResNet-18 file: recognised without --init-partial, the
    report names the parts, summary.json records layout and counts."""
    from gknet.training import TrainConfig
    from gknet.training.setup import _load_init

    path = tmp_path / "resnet18-imagenet.pth"
    torch.save(torchvision_resnet(18), path)
    model = build_model("resnet18-tiny", 18)
    with pytest.raises(InitLayoutError, match="has no place"):  # a quarter-width network cannot take it
        _load_init(model, TrainConfig(store="s", arch="resnet18-tiny", init=str(path)), None)
    model = build_model("resnet18-plain", 18)
    lines: list[str] = []
    doc = _load_init(model, TrainConfig(store="s", arch="resnet18-plain", init=str(path)), lines.append)
    assert doc["layout"] == "torchvision-resnet18" and doc["loaded_parts"] == {"backbone": 120}
    assert doc["loaded"] == 120 and not doc["partial"]
    assert "layout torchvision-resnet18" in lines[0] and "backbone 120" in lines[0]
    assert lines[1] == "  starts new: heads 28, neck 36, non-local block 13"
    assert "2 (the ImageNet classifier" in lines[2]
