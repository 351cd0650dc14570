"""GKNet: backbone registry -> stride-4 features -> non-local block -> heads (paper Fig. 2).

Plain torch, nothing compiled, nothing downloaded. Written from the paper, the DLA paper (Yu et
al. 2018) and the description of CenterNet's ``DLASeg`` in ``../shared/REFERENCE.md``.

Shapes (B = batch, C = orientation classes, input H x W multiples of 32, R = 4):

* input ``(B, 3, H, W)`` float, already normalised (RG-D, per-channel mean / std: ``gknet.data``);
* output ``dict`` of raw maps at ``(H / 4, W / 4)``, exactly what :func:`gknet.decode.decode` and
  :func:`gknet.losses.gknet_loss` consume: ``lm``, ``rm`` ``(B, C, H/4, W/4)`` logits; ``lm_tag``,
  ``rm_tag`` ``(B, 1, ...)`` embeddings; ``lm_reg``, ``rm_reg`` ``(B, 2, ...)`` offsets (x, y) in
  heatmap pixels; ``ct`` ``(B, 1, ...)`` centre logits (and ``ct_reg`` with ``ct_offset=True``).

Architecture
------------
* **Backbone + neck** give a ``(B, F, H/4, W/4)`` map, F = 64 at full width.

  - ``dla34``: DLA-34 (channels 16, 32, 64, 128, 256, 512; levels 1, 1, 1, 2, 2, 1; BasicBlock;
    hierarchical ``Tree`` / ``Root`` aggregation, ``level_root`` on levels 3-5, plain (not
    residual) roots as in DLA-34; residual roots are available through ``DLA(residual_root=True)``),
    followed by CenterNet's ``DLASeg`` neck: DLA-up (iterative aggregation from stride 32 down to
    stride 4) and a final IDA-up over the stride 4 / 8 / 16 outputs. **Difference from CenterNet /
    GKNet:** every aggregation node there is a *deformable* 3x3 convolution (compiled DCNv2); here it
    is a plain 3x3 ``Conv2d`` (with bias, so that the ``weight`` / ``bias`` of a DCN checkpoint load
    into it; the DCN offset branch ``conv_offset_mask`` has no counterpart and is reported skipped) +
    BatchNorm + ReLU. Upsampling is CenterNet's: grouped (depthwise) ``ConvTranspose2d`` of kernel
    ``2f``, stride ``f``, initialised to bilinear interpolation, learnable.
    The reference DLA also builds a 1x1 ``project`` in the two outer level-2 trees (levels 3 and 4)
    whose output is never used (the inner tree computes its own); it is not built here (41,728
    parameters fewer, no parameters without gradient; checkpoint copies are reported skipped).
    Without them DLA-34 + its ImageNet classifier counts 15,742,104 = the paper's 15.74M; with them
    it would be 15,783,832 (15.78M), so the paper's figure was evidently counted without them too.
  - ``resnet18``, ``resnet50`` (torchvision-style ResNet v1.5), ``vgg16`` (the 13-conv VGG-16 with
    BatchNorm, for training from scratch), ``alexnet`` (torchvision's five convolutions, with
    padding chosen so that every stage is an exact power-of-two reduction): each backbone ends at
    stride 32 and is brought to stride 4 by CenterNet's ResNet neck: three stages of
    (3x3 conv + BN + ReLU, the plain stand-in for its deformable conv) then (a full C -> C 4x4
    stride-2 ``ConvTranspose2d`` initialised as per-channel bilinear upsampling, i.e. bilinear on
    the diagonal and 0 elsewhere, + BN + ReLU), with 256, 128, 64 channels.
  - ``*-tiny``: the same architecture at a channel multiplier (``dla34-tiny``: 0.25 width, i.e.
    DLA channels 4..128 and 16 feature channels, head conv 32, 1.20M parameters; ``resnet18-tiny``:
    0.25 width, head conv 32, 0.92M). They exist so that a CPU training run takes minutes: one
    Adam step of ``dla34-tiny`` on a batch of 8 at 128 px takes ~0.13 s on 2 cores (~0.6 s at
    256 px). Any arch also takes ``width=`` (channels rounded to even numbers, at least 4).
* **Non-local block** (embedded Gaussian, Wang et al. 2018, as GKNet: inner channels F/2, 2x2
  max-pool on the phi and g paths, output 1x1 conv followed by a BatchNorm initialised to zero so
  that the block starts as the identity) between the features and the grasp-hypotheses heads
  ``lm``, ``rm``, ``lm_tag``, ``rm_tag``, ``lm_reg``, ``rm_reg``; the validation heads (``ct``,
  ``ct_reg``) read the features before it. The attention is computed with
  ``scaled_dot_product_attention(scale=1)``: exactly softmax(theta^T phi) g, without materialising
  the (HW x HW/4) matrix where the backend allows.
* **Heads** (CenterNet): 3x3 conv F -> head_conv (256 for DLA, 64 for the other backbones, as
  GKNet's release), ReLU, 1x1 conv -> outputs. Heatmap heads (``lm``, ``rm``, ``ct``) start with
  final bias -2.19 (sigmoid 0.1, the focal-loss prior); the other heads with bias 0. (GKNet's
  release sets -2.19 on every head through an always-true condition; not reproduced.)

Parameter counts (:func:`parameter_breakdown`) follow the paper's convention for its backbone
table: the ImageNet classifier network (backbone + its classifier), which is how the paper's
15.74M for DLA-34 and 25.56M for ResNet-50 arise. See :data:`PAPER_BACKBONE_PARAMS`.

Initial weights come only from a local file: :func:`load_init_weights`.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = [
    "ARCHS",
    "ArchSpec",
    "GKNet",
    "KEY_MAPS",
    "LoadReport",
    "NonLocalBlock",
    "PAPER_BACKBONE_PARAMS",
    "build_model",
    "count_parameters",
    "gknet_heads",
    "load_init_weights",
    "parameter_breakdown",
]

#: Output stride of every architecture.
STRIDE = 4
#: Input sides must be multiples of this (the backbones reduce by 32).
INPUT_MULTIPLE = 32
#: Heads that are heatmaps (focal loss, bias prior).
HEATMAP_HEADS = ("lm", "rm", "ct")
#: Heads of the validation branch: they read the features before the non-local block.
VALIDATION_HEADS = ("ct", "ct_reg")
#: Initial bias of the heatmap heads: sigmoid(-2.19) = 0.1.
HEATMAP_BIAS = -2.19

#: Parameter counts the paper reports ("Backbone Network Comparison" table), in parameters.
#: The convention is the ImageNet classifier network: DLA-34 15.74M (GKNet's own row); ResNet-50
#: 25.56M is the figure the same table gives for the ResNet-50 backbones of other works. The paper
#: gives no count for ResNet-18, VGG-16 or AlexNet (None).
PAPER_BACKBONE_PARAMS: dict[str, float | None] = {
    "dla34": 15.74e6,
    "resnet18": None,
    "resnet50": 25.56e6,
    "vgg16": None,
    "alexnet": None,
}


def gknet_heads(num_classes: int, *, ct_offset: bool = False) -> dict[str, int]:
    """The heads, declared once: name -> output channels."""
    if num_classes < 1:
        raise ValueError(f"num_classes must be >= 1, got {num_classes}")
    heads = {"lm": num_classes, "rm": num_classes, "lm_tag": 1, "rm_tag": 1, "lm_reg": 2, "rm_reg": 2, "ct": 1}
    if ct_offset:
        heads["ct_reg"] = 2
    return heads


def _scaled(channels: int, width: float) -> int:
    """Channels at a width multiplier (at least 4, rounded to an even number so F/2 is exact)."""
    if width == 1.0:
        return channels
    return max(4, 2 * int(round(channels * width / 2)))


def _bn(c: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c, momentum=0.1)


def _init_convs(module: nn.Module) -> None:
    """He-normal (fan-out) convolutions and unit BatchNorm, as DLA and ResNet initialise; leaves
    transposed convolutions (bilinear) alone."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def _bilinear_kernel(size: int) -> torch.Tensor:
    """(size, size) kernel of a transposed convolution that upsamples bilinearly by ``size // 2``."""
    factor = (size + 1) // 2
    centre = factor - 1 if size % 2 == 1 else factor - 0.5
    r = torch.arange(size, dtype=torch.float64)
    k1 = 1 - torch.abs(r - centre) / factor
    return (k1[:, None] * k1[None, :]).float()


def _bilinear_upsampler(channels: int, factor: int, *, grouped: bool) -> nn.ConvTranspose2d:
    """ConvTranspose2d (kernel 2f, stride f, padding f//2, no bias) doing bilinear x f at init.

    grouped: one filter per channel (CenterNet's IDA-up); otherwise a full (C -> C) layer whose
    diagonal is bilinear and off-diagonal zero (CenterNet's ResNet neck, made an exact upsampler).
    """
    up = nn.ConvTranspose2d(channels, channels, 2 * factor, stride=factor, padding=factor // 2,
                            output_padding=0, groups=channels if grouped else 1, bias=False)
    k = _bilinear_kernel(2 * factor)
    with torch.no_grad():
        if grouped:
            up.weight.copy_(k.expand_as(up.weight))
        else:
            up.weight.zero_()
            idx = torch.arange(channels)
            up.weight[idx, idx] = k
    return up


# --------------------------------------------------------------------------------------------
# DLA-34
# --------------------------------------------------------------------------------------------


class BasicBlock(nn.Module):
    """Two 3x3 conv + BN, residual added before the last ReLU; ``residual`` may be given."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = _bn(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, stride=1, padding=1, bias=False)
        self.bn2 = _bn(out_channels)

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        residual = x if residual is None else residual
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + residual)


class Root(nn.Module):
    """Aggregation node: concatenate the children, 1x1 conv + BN (+ first child) + ReLU."""

    def __init__(self, in_channels: int, out_channels: int, *, residual: bool) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 1, stride=1, padding=0, bias=False)
        self.bn = _bn(out_channels)
        self.residual = residual

    def forward(self, *children: torch.Tensor) -> torch.Tensor:
        x = self.bn(self.conv(torch.cat(children, 1)))
        if self.residual:
            x = x + children[0]
        return F.relu(x)


class Tree(nn.Module):
    """Hierarchical deep aggregation of depth ``levels`` (DLA section 3).

    A level-1 tree is two blocks merged by a :class:`Root`; a level-n tree is two level-(n-1) trees
    whose second one receives, as extra children for its root, the first one's output and (with
    ``level_root``) the downsampled input of the stage.
    """

    def __init__(self, levels: int, in_channels: int, out_channels: int, stride: int = 1, *,
                 level_root: bool = False, root_dim: int = 0, residual_root: bool = False) -> None:
        super().__init__()
        if root_dim == 0:
            root_dim = 2 * out_channels
        if level_root:
            root_dim += in_channels
        self.levels = levels
        self.level_root = level_root
        if levels == 1:
            self.tree1: nn.Module = BasicBlock(in_channels, out_channels, stride)
            self.tree2: nn.Module = BasicBlock(out_channels, out_channels, 1)
            self.root = Root(root_dim, out_channels, residual=residual_root)
        else:
            self.tree1 = Tree(levels - 1, in_channels, out_channels, stride, residual_root=residual_root)
            self.tree2 = Tree(levels - 1, out_channels, out_channels, 1, root_dim=root_dim + out_channels,
                              residual_root=residual_root)
        self.downsample = nn.MaxPool2d(stride, stride=stride) if stride > 1 else None
        # the residual projection is only consumed by a block (levels == 1); see module docstring
        self.project = (nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride=1, bias=False), _bn(out_channels))
                        if in_channels != out_channels and levels == 1 else None)

    def forward(self, x: torch.Tensor, children: list[torch.Tensor] | None = None) -> torch.Tensor:
        children = [] if children is None else children
        bottom = self.downsample(x) if self.downsample is not None else x
        if self.level_root:
            children.append(bottom)
        if self.levels == 1:
            residual = self.project(bottom) if self.project is not None else bottom
            x1 = self.tree1(x, residual)
            x2 = self.tree2(x1)
            return self.root(x2, x1, *children)
        x1 = self.tree1(x)
        children.append(x1)
        return self.tree2(x1, children=children)


def _conv_level(in_channels: int, out_channels: int, convs: int, stride: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(convs):
        layers += [nn.Conv2d(in_channels if i == 0 else out_channels, out_channels, 3,
                             stride=stride if i == 0 else 1, padding=1, bias=False),
                   _bn(out_channels), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class DLA(nn.Module):
    """Deep Layer Aggregation backbone; ``forward`` returns the six level outputs, strides 1..32.

    Module names follow the DLA reference (``base_layer``, ``level0`` .. ``level5``, ``tree1``,
    ``tree2``, ``root``, ``project``, ``conv1`` / ``bn1``...) so that ImageNet / CenterNet weights
    load by name.
    """

    def __init__(self, levels: Sequence[int] = (1, 1, 1, 2, 2, 1),
                 channels: Sequence[int] = (16, 32, 64, 128, 256, 512), *,
                 in_channels: int = 3, residual_root: bool = False) -> None:
        super().__init__()
        if len(levels) != 6 or len(channels) != 6:
            raise ValueError("DLA takes 6 levels and 6 channel counts")
        c = list(channels)
        self.channels = c
        self.strides = [1, 2, 4, 8, 16, 32]
        self.base_layer = nn.Sequential(nn.Conv2d(in_channels, c[0], 7, stride=1, padding=3, bias=False),
                                        _bn(c[0]), nn.ReLU(inplace=True))
        self.level0 = _conv_level(c[0], c[0], levels[0], 1)
        self.level1 = _conv_level(c[0], c[1], levels[1], 2)
        self.level2 = Tree(levels[2], c[1], c[2], 2, level_root=False, residual_root=residual_root)
        self.level3 = Tree(levels[3], c[2], c[3], 2, level_root=True, residual_root=residual_root)
        self.level4 = Tree(levels[4], c[3], c[4], 2, level_root=True, residual_root=residual_root)
        self.level5 = Tree(levels[5], c[4], c[5], 2, level_root=True, residual_root=residual_root)
        _init_convs(self)

    @property
    def imagenet_classifier_params(self) -> int:
        """Parameters of the 1000-way 1x1-conv classifier the ImageNet DLA carries (``fc``)."""
        return self.channels[-1] * 1000 + 1000

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.base_layer(x)
        out = []
        for i in range(6):
            x = getattr(self, f"level{i}")(x)
            out.append(x)
        return out


class AggregationConv(nn.Module):
    """3x3 conv (with bias) + BN + ReLU: the plain stand-in for CenterNet's deformable conv node.
    Names ``conv`` / ``actf`` match CenterNet's ``DeformConv`` so its weights load."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, stride=1, padding=1, bias=True)
        self.actf = nn.Sequential(_bn(out_channels), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.actf(self.conv(x))


class IDAUp(nn.Module):
    """Iterative deep aggregation upwards: layer i is projected to ``out_channels``, upsampled by
    ``up_factors[i]`` onto layer i-1's grid, added to it and refined by a node; in place on a list.

    ``channels[0]`` / ``up_factors[0]`` describe the layer everything is aggregated onto.
    """

    def __init__(self, out_channels: int, channels: Sequence[int], up_factors: Sequence[int]) -> None:
        super().__init__()
        for i in range(1, len(channels)):
            f = int(up_factors[i])
            setattr(self, f"proj_{i}", AggregationConv(channels[i], out_channels))
            setattr(self, f"up_{i}", _bilinear_upsampler(out_channels, f, grouped=True))
            setattr(self, f"node_{i}", AggregationConv(out_channels, out_channels))

    def forward(self, layers: list[torch.Tensor], start: int, end: int) -> None:
        for i in range(start + 1, end):
            k = i - start
            up = getattr(self, f"up_{k}")(getattr(self, f"proj_{k}")(layers[i]))
            layers[i] = getattr(self, f"node_{k}")(up + layers[i - 1])


class DLAUp(nn.Module):
    """DLA-up: IDA steps from the deepest level towards ``first_level``; returns the aggregated map
    of each step, finest first (strides 4, 8, 16, 32 for first_level 2)."""

    def __init__(self, first_level: int, channels: Sequence[int], scales: Sequence[int]) -> None:
        super().__init__()
        self.first_level = first_level
        chans = list(channels)
        in_ch = list(channels)
        sc = [int(s) for s in scales]
        for i in range(len(chans) - 1):
            j = len(chans) - i - 2
            setattr(self, f"ida_{i}", IDAUp(chans[j], in_ch[j:], [s // sc[j] for s in sc[j:]]))
            sc[j + 1:] = [sc[j]] * (len(sc) - j - 1)
            in_ch[j + 1:] = [chans[j]] * (len(in_ch) - j - 1)

    def forward(self, layers: list[torch.Tensor]) -> list[torch.Tensor]:
        layers = list(layers)
        out = [layers[-1]]
        n = len(layers)
        for i in range(n - self.first_level - 1):
            getattr(self, f"ida_{i}")(layers, n - i - 2, n)
            out.insert(0, layers[-1])
        return out


class DLANeck(nn.Module):
    """CenterNet's DLASeg neck: DLA-up, then IDA-up of the stride 4 / 8 / 16 results -> stride 4."""

    def __init__(self, channels: Sequence[int], *, first_level: int = 2, last_level: int = 5) -> None:
        super().__init__()
        c = list(channels)
        self.first_level, self.last_level = first_level, last_level
        self.dla_up = DLAUp(first_level, c[first_level:], [2**i for i in range(len(c) - first_level)])
        self.out_channels = c[first_level]
        self.ida_up = IDAUp(self.out_channels, c[first_level:last_level],
                            [2**i for i in range(last_level - first_level)])
        _init_convs(self)  # leaves the bilinear ConvTranspose2d untouched

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        x = self.dla_up(features)
        y = list(x[: self.last_level - self.first_level])
        self.ida_up(y, 0, len(y))
        return y[-1]


# --------------------------------------------------------------------------------------------
# ablation backbones: ResNet-18 / 50, VGG-16, AlexNet (all to stride 32) + deconv neck
# --------------------------------------------------------------------------------------------


class ResidualBlock(nn.Module):
    """ResNet basic block (expansion 1) with an optional 1x1 downsample on the shortcut."""

    expansion = 1

    def __init__(self, in_channels: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = _bn(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = _bn(planes)
        self.downsample = _shortcut(in_channels, planes, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(out)) + identity)


class Bottleneck(nn.Module):
    """ResNet v1.5 bottleneck (stride on the 3x3 conv), expansion 4."""

    expansion = 4

    def __init__(self, in_channels: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        out = planes * 4
        self.conv1 = nn.Conv2d(in_channels, planes, 1, bias=False)
        self.bn1 = _bn(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = _bn(planes)
        self.conv3 = nn.Conv2d(planes, out, 1, bias=False)
        self.bn3 = _bn(out)
        self.downsample = _shortcut(in_channels, out, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        return F.relu(self.bn3(self.conv3(out)) + identity)


def _shortcut(in_channels: int, out_channels: int, stride: int) -> nn.Sequential | None:
    if stride == 1 and in_channels == out_channels:
        return None
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), _bn(out_channels))


class ResNet(nn.Module):
    """ResNet feature extractor (torchvision module names); ``forward`` -> [stride-32 map]."""

    def __init__(self, block: type[ResidualBlock] | type[Bottleneck], layers: Sequence[int], *,
                 width: float = 1.0, in_channels: int = 3) -> None:
        super().__init__()
        c0 = _scaled(64, width)
        self.conv1 = nn.Conv2d(in_channels, c0, 7, stride=2, padding=3, bias=False)
        self.bn1 = _bn(c0)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        c = c0
        for i, n in enumerate(layers):
            planes = _scaled(64 * 2**i, width)
            blocks = []
            for j in range(n):
                blocks.append(block(c, planes, 2 if (j == 0 and i > 0) else 1))
                c = planes * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
        self.out_channels = c
        _init_convs(self)

    @property
    def imagenet_classifier_params(self) -> int:
        """The 1000-way ``fc`` of the ImageNet ResNet."""
        return self.out_channels * 1000 + 1000

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return [x]


VGG16_LAYOUT = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M")


class VGG16(nn.Module):
    """VGG-16 convolutions with BatchNorm (torchvision ``vgg16_bn`` ``features`` indices)."""

    def __init__(self, *, width: float = 1.0, in_channels: int = 3) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for v in VGG16_LAYOUT:
            if v == "M":
                layers.append(nn.MaxPool2d(2, stride=2))
            else:
                out = _scaled(int(v), width)
                layers += [nn.Conv2d(c, out, 3, padding=1), _bn(out), nn.ReLU(inplace=True)]
                c = out
        self.features = nn.Sequential(*layers)
        self.out_channels = c
        _init_convs(self)

    @property
    def imagenet_classifier_params(self) -> int:
        """VGG's three fully connected layers on the 7x7 pooled map (4096, 4096, 1000)."""
        return (self.out_channels * 49 * 4096 + 4096) + (4096 * 4096 + 4096) + (4096 * 1000 + 1000)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return [self.features(x)]


class AlexNet(nn.Module):
    """AlexNet's five convolutions (torchvision channels 64, 192, 384, 256, 256 and ``features``
    indices). Conv1 is padded by 5 (not 2) and the 3x3 / 2 max-pools by 1, so that an input of side
    32 m gives exactly 8 m, 4 m, 2 m and m: stride 32 like the other backbones."""

    def __init__(self, *, width: float = 1.0, in_channels: int = 3) -> None:
        super().__init__()
        c = [_scaled(v, width) for v in (64, 192, 384, 256, 256)]
        self.features = nn.Sequential(
            nn.Conv2d(in_channels, c[0], 11, stride=4, padding=5), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
            nn.Conv2d(c[0], c[1], 5, padding=2), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
            nn.Conv2d(c[1], c[2], 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(c[2], c[3], 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(c[3], c[4], 3, padding=1), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        self.out_channels = c[4]
        _init_convs(self)

    @property
    def imagenet_classifier_params(self) -> int:
        """AlexNet's three fully connected layers on the 6x6 pooled map (4096, 4096, 1000)."""
        return (self.out_channels * 36 * 4096 + 4096) + (4096 * 4096 + 4096) + (4096 * 1000 + 1000)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return [self.features(x)]


class DeconvNeck(nn.Module):
    """CenterNet's ResNet neck with plain convs: per stage 3x3 conv + BN + ReLU, then a bilinear-
    initialised 4x4 stride-2 ConvTranspose2d + BN + ReLU; three stages take stride 32 to 4."""

    def __init__(self, in_channels: int, channels: Sequence[int] = (256, 128, 64)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for out in channels:
            layers += [nn.Conv2d(c, out, 3, padding=1, bias=False), _bn(out), nn.ReLU(inplace=True)]
            _init_convs(layers[-3])
            layers += [_bilinear_upsampler(out, 2, grouped=False), _bn(out), nn.ReLU(inplace=True)]
            c = out
        self.layers = nn.Sequential(*layers)
        self.out_channels = c
        for m in self.layers:
            if isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        return self.layers(features[-1])


# --------------------------------------------------------------------------------------------
# non-local block, heads, the network
# --------------------------------------------------------------------------------------------


class NonLocalBlock(nn.Module):
    """Embedded-Gaussian non-local block (Wang et al. 2018), 2-D, with sub-sampling.

    ``z = x + BN(W_z(y))``, ``y_i = sum_j softmax_j(theta(x_i) . phi(x)_j) g(x)_j``, where
    ``theta``, ``phi``, ``g`` are 1x1 convs to ``inner = C / 2`` channels and ``phi``, ``g`` are
    2x2 max-pooled. ``out_bn`` starts at zero (gamma = beta = 0), so the block is the identity at
    initialisation. Input and output (B, C, H, W); H and W even.
    """

    def __init__(self, channels: int, inner_channels: int | None = None, *, sub_sample: bool = True) -> None:
        super().__init__()
        inner = inner_channels or max(1, channels // 2)
        self.inner_channels = inner
        self.sub_sample = sub_sample
        self.theta = nn.Conv2d(channels, inner, 1)
        self.phi = nn.Conv2d(channels, inner, 1)
        self.g = nn.Conv2d(channels, inner, 1)
        self.out = nn.Conv2d(inner, channels, 1)
        self.out_bn = nn.BatchNorm2d(channels)
        nn.init.zeros_(self.out_bn.weight)
        nn.init.zeros_(self.out_bn.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        q = self.theta(x)
        k, v = self.phi(x), self.g(x)
        if self.sub_sample:
            k, v = F.max_pool2d(k, 2), F.max_pool2d(v, 2)
        # (B, 1, positions, inner), contiguous: the CPU attention kernel is ~6x slower on strided input
        q = q.flatten(2).transpose(1, 2)[:, None].contiguous()  # (B, 1, HW, inner)
        k = k.flatten(2).transpose(1, 2)[:, None].contiguous()  # (B, 1, HW/4, inner)
        v = v.flatten(2).transpose(1, 2)[:, None].contiguous()
        y = F.scaled_dot_product_attention(q, k, v, scale=1.0)  # softmax(q k^T) v, unscaled as Wang et al.
        y = y[:, 0].transpose(1, 2).reshape(b, self.inner_channels, h, w)
        return x + self.out_bn(self.out(y))


def _head(in_channels: int, head_conv: int, out_channels: int, *, heatmap: bool) -> nn.Sequential:
    head = nn.Sequential(nn.Conv2d(in_channels, head_conv, 3, padding=1, bias=True), nn.ReLU(inplace=True),
                         nn.Conv2d(head_conv, out_channels, 1, bias=True))
    with torch.no_grad():
        head[0].bias.zero_()
        head[2].bias.fill_(HEATMAP_BIAS if heatmap else 0.0)
    return head


class GKNet(nn.Module):
    """Backbone (``base``) -> neck -> features F; ``non_local(F)`` feeds the grasp-hypotheses heads,
    ``F`` itself feeds the validation heads. ``forward(x)`` -> dict of raw maps (module docstring).

    Args:
        base: feature extractor returning a list of maps (the neck consumes it).
        neck: module taking that list to (B, F, H/4, W/4); must expose ``out_channels``.
        heads: name -> output channels (:func:`gknet_heads`).
        head_conv: channels of each head's 3x3 conv.
        non_local: insert the non-local block (``False``: identity, for ablation).
    """

    def __init__(self, base: nn.Module, neck: nn.Module, heads: Mapping[str, int], *, head_conv: int,
                 non_local: bool = True) -> None:
        super().__init__()
        self.base = base
        self.neck = neck
        f = int(neck.out_channels)
        self.feature_channels = f
        self.non_local: nn.Module = NonLocalBlock(f) if non_local else nn.Identity()
        self.head_names = tuple(heads)
        self.heads = nn.ModuleDict({n: _head(f, head_conv, c, heatmap=n in HEATMAP_HEADS) for n, c in heads.items()})

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        if x.dim() != 4:
            raise ValueError(f"GKNet takes a (B, 3, H, W) batch, got a tensor of shape {tuple(x.shape)}")
        h, w = x.shape[-2:]
        if h % INPUT_MULTIPLE or w % INPUT_MULTIPLE or h == 0 or w == 0:
            raise ValueError(f"input height and width must be positive multiples of {INPUT_MULTIPLE}, got {h}x{w} "
                             f"(e.g. {max(1, round(h / 32)) * 32}x{max(1, round(w / 32)) * 32})")
        feats = self.neck(self.base(x))
        coupled = self.non_local(feats)
        return {n: head(feats if n in VALIDATION_HEADS else coupled) for n, head in self.heads.items()}


# --------------------------------------------------------------------------------------------
# registry
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArchSpec:
    """One registry entry. ``make(width, in_channels) -> (base, neck)``."""

    name: str
    make: Callable[[float, int], tuple[nn.Module, nn.Module]]
    head_conv: int
    width: float = 1.0
    description: str = ""

    @property
    def paper_params(self) -> float | None:
        """The paper's backbone count for this family (full width only), else None."""
        return PAPER_BACKBONE_PARAMS.get(self.name) if self.width == 1.0 else None


def _make_dla34(width: float, in_channels: int) -> tuple[nn.Module, nn.Module]:
    channels = [_scaled(c, width) for c in (16, 32, 64, 128, 256, 512)]
    base = DLA((1, 1, 1, 2, 2, 1), channels, in_channels=in_channels)
    return base, DLANeck(channels)


def _deconv_neck(width: float, in_channels: int) -> DeconvNeck:
    return DeconvNeck(in_channels, [_scaled(c, width) for c in (256, 128, 64)])


def _make_resnet18(width: float, in_channels: int) -> tuple[nn.Module, nn.Module]:
    base = ResNet(ResidualBlock, (2, 2, 2, 2), width=width, in_channels=in_channels)
    return base, _deconv_neck(width, base.out_channels)


def _make_resnet50(width: float, in_channels: int) -> tuple[nn.Module, nn.Module]:
    base = ResNet(Bottleneck, (3, 4, 6, 3), width=width, in_channels=in_channels)
    return base, _deconv_neck(width, base.out_channels)


def _make_vgg16(width: float, in_channels: int) -> tuple[nn.Module, nn.Module]:
    base = VGG16(width=width, in_channels=in_channels)
    return base, _deconv_neck(width, base.out_channels)


def _make_alexnet(width: float, in_channels: int) -> tuple[nn.Module, nn.Module]:
    base = AlexNet(width=width, in_channels=in_channels)
    return base, _deconv_neck(width, base.out_channels)


ARCHS: dict[str, ArchSpec] = {
    "dla34": ArchSpec("dla34", _make_dla34, 256, 1.0, "DLA-34 + DLA-up/IDA-up (plain convs), the paper's GKNet"),
    "resnet18": ArchSpec("resnet18", _make_resnet18, 64, 1.0, "ResNet-18 + 3-stage deconv neck"),
    "resnet50": ArchSpec("resnet50", _make_resnet50, 64, 1.0, "ResNet-50 + 3-stage deconv neck"),
    "vgg16": ArchSpec("vgg16", _make_vgg16, 64, 1.0, "VGG-16 (BN) + 3-stage deconv neck"),
    "alexnet": ArchSpec("alexnet", _make_alexnet, 64, 1.0, "AlexNet convs + 3-stage deconv neck"),
    "dla34-tiny": ArchSpec("dla34-tiny", _make_dla34, 32, 0.25, "DLA-34 at 0.25 width (CPU training)"),
    "resnet18-tiny": ArchSpec("resnet18-tiny", _make_resnet18, 32, 0.25, "ResNet-18 at 0.25 width (CPU training)"),
}


def build_model(arch: str, num_classes: int, *, width: float | None = None, head_conv: int | None = None,
                non_local: bool = True, ct_offset: bool = False, in_channels: int = 3) -> GKNet:
    """A GKNet from the registry.

    Args:
        arch: a key of :data:`ARCHS` (``dla34``, ``resnet18``, ``resnet50``, ``vgg16``, ``alexnet``,
            ``dla34-tiny``, ``resnet18-tiny``).
        num_classes: orientation classes C (18 Cornell, 36 Jacquard / AJD).
        width: channel multiplier (default: the arch's; 1.0 for the paper's).
        head_conv: channels of the heads' 3x3 conv (default: the arch's: 256 DLA, 64 others).
        non_local: insert the non-local block before the grasp-hypotheses heads.
        ct_offset: also build a ``ct_reg`` (2) head, as GKNet's release has (unused by the decoder).
        in_channels: input channels (3: RG-D).
    """
    if arch not in ARCHS:
        raise ValueError(f"unknown arch {arch!r}; choose one of {', '.join(ARCHS)}")
    spec = ARCHS[arch]
    w = spec.width if width is None else float(width)
    if not 0 < w <= 4:
        raise ValueError(f"width must be in (0, 4], got {w}")
    base, neck = spec.make(w, in_channels)
    return GKNet(base, neck, gknet_heads(num_classes, ct_offset=ct_offset),
                 head_conv=spec.head_conv if head_conv is None else int(head_conv), non_local=non_local)


def count_parameters(model: nn.Module, *, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters; buffers (BN running statistics) are not parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def parameter_breakdown(model: GKNet) -> dict[str, int]:
    """Parameters by part: ``base``, ``neck``, ``non_local``, ``heads``, ``total``, and
    ``base_imagenet``: the base plus the ImageNet classifier that network carries (the paper's
    convention for its backbone table; compare with :data:`PAPER_BACKBONE_PARAMS`)."""
    parts = {name: count_parameters(getattr(model, name)) for name in ("base", "neck", "non_local", "heads")}
    parts["total"] = count_parameters(model)
    extra = getattr(model.base, "imagenet_classifier_params", 0)
    parts["base_imagenet"] = parts["base"] + int(extra)
    return parts


# --------------------------------------------------------------------------------------------
# initial weights from a local file
# --------------------------------------------------------------------------------------------

#: Key maps: ordered (regex, replacement) pairs applied to each checkpoint key with re.sub.
KEY_MAPS: dict[str, tuple[tuple[str, str], ...]] = {
    # nn.DataParallel / DDP prefix only
    "none": ((r"^module\.", ""),),
    # CenterNet DLASeg (ctdet_coco_dla_2x.pth) and GKNet's DLASeg_nonlocal checkpoints
    "gknet": (
        (r"^module\.", ""),
        (r"^(dla_up|ida_up)\.", r"neck.\1."),
        (r"^non_local\.(g|phi)\.0\.", r"non_local.\1."),
        (r"^non_local\.W_z\.0\.", "non_local.out."),
        (r"^non_local\.W_z\.1\.", "non_local.out_bn."),
        (r"^(lm_tag|rm_tag|lm_reg|rm_reg|ct_reg|lm|rm|ct)\.", r"heads.\1."),
    ),
    # an ImageNet classifier's state dict (DLA, ResNet, VGG, AlexNet with our padding): into base
    "imagenet": ((r"^module\.", ""), (r"^", "base.")),
}
KEY_MAPS["centernet"] = KEY_MAPS["gknet"]


@dataclass
class LoadReport:
    """What :func:`load_init_weights` did. ``loaded``: model keys filled from the file;
    ``skipped``: checkpoint key -> why it was not used; ``missing``: model keys left at init."""

    path: str
    loaded: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)

    def summary(self) -> str:
        return (f"{self.path}: loaded {len(self.loaded)} tensors, skipped {len(self.skipped)}, "
                f"{len(self.missing)} model tensors left at their initial values")

    def __str__(self) -> str:
        return self.summary()


def _state_dict_of(obj: object, path: str) -> Mapping[str, object]:
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model", "model_state_dict"):
            inner = obj.get(key)
            if isinstance(inner, Mapping):
                return inner
        return obj
    raise ValueError(f"{path}: expected a state dict (or a dict holding 'state_dict'), got {type(obj).__name__}")


#: Why a checkpoint key has no counterpart here, by pattern (for the report).
_KNOWN_ABSENT = (
    (r"conv_offset_mask\.", "deformable-conv offset branch (plain 3x3 convs here)"),
    (r"^base\.level[34]\.project\.", "projection never used by the reference DLA (not built here)"),
    (r"^(base\.)?fc\.", "ImageNet classifier (not part of GKNet)"),
)


def load_init_weights(model: nn.Module, path: str | Path, *,
                      key_map: str | Sequence[tuple[str, str]] = "gknet", class_shift: int = 0) -> LoadReport:
    """Initialise ``model`` from a local checkpoint, tensor by tensor; never downloads.

    The file is read with ``torch.load(weights_only=True)``; a dict holding ``state_dict`` (CenterNet
    / GKNet) or ``model`` is unwrapped. Each key goes through ``key_map`` (a name in
    :data:`KEY_MAPS` or (regex, replacement) pairs, applied in order); a tensor is copied only when
    the mapped key exists in the model (parameters and buffers) with the same shape. Everything
    else is reported, not raised: a class-count change (18 vs 36 channels), the DCN offset branch,
    CenterNet's ``hm`` / ``wh`` / ``reg`` heads, the ImageNet ``fc``.

    ``class_shift``: output channel c of the ``lm`` / ``rm`` heads takes the file's channel
    ``(c - class_shift) mod C``. GKNet's released checkpoints need ``class_shift=1``: their decoder
    reads channel j as the angle ``180 (j + 1) / C - 90`` degrees (Cornell ``10 (j + 1) - 90``, AJD
    ``5 j - 85``), ours reads class c as ``180 c / C - 90`` (CONVENTIONS).

    Raises:
        ValueError: ``path`` is a URL, or the file does not hold a state dict.
        FileNotFoundError: no such file.
    """
    p = str(path)
    if re.match(r"^[a-z][a-z0-9+.-]*://", p, re.IGNORECASE):
        raise ValueError(f"load_init_weights reads local files only (no downloads): {p}")
    if not Path(p).is_file():
        raise FileNotFoundError(f"no checkpoint file at {p}")
    if isinstance(key_map, str) and key_map not in KEY_MAPS:
        raise ValueError(f"unknown key map {key_map!r}; choose one of {', '.join(KEY_MAPS)}")
    rules = KEY_MAPS[key_map] if isinstance(key_map, str) else tuple(key_map)
    ckpt = _state_dict_of(torch.load(p, map_location="cpu", weights_only=True), p)
    target = model.state_dict()
    report = LoadReport(path=p)
    new: dict[str, torch.Tensor] = {}
    source: dict[str, str] = {}
    for key, value in ckpt.items():
        name = str(key)
        for pattern, repl in rules:
            name = re.sub(pattern, repl, name)
        if not isinstance(value, torch.Tensor):
            report.skipped[str(key)] = f"not a tensor ({type(value).__name__})"
        elif name not in target:
            why = next((w for pat, w in _KNOWN_ABSENT if re.search(pat, name)), None)
            report.skipped[str(key)] = f"no model tensor named {name!r}" + (f": {why}" if why else "")
        elif tuple(value.shape) != tuple(target[name].shape):
            report.skipped[str(key)] = (f"shape {tuple(value.shape)} in the file, {tuple(target[name].shape)} "
                                        f"in the model ({name})")
        elif name in new:
            report.skipped[str(key)] = f"maps to {name!r}, already loaded from {source[name]!r}"
        else:
            if class_shift and re.fullmatch(r"heads\.(lm|rm)\.2\.(weight|bias)", name):
                value = torch.roll(value, shifts=int(class_shift), dims=0)
            new[name] = value.to(dtype=target[name].dtype)
            source[name] = str(key)
    model.load_state_dict(new, strict=False)
    report.loaded = sorted(new)
    report.missing = sorted(k for k in target if k not in new)
    return report
