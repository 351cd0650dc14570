"""DLA-34 (Yu et al. 2018) and CenterNet's DLA-up / IDA-up neck, with plain or deformable nodes.

* :class:`DLA`: channels 16, 32, 64, 128, 256, 512; levels 1, 1, 1, 2, 2, 1; BasicBlock;
  hierarchical ``Tree`` / ``Root`` aggregation, ``level_root`` on levels 3-5, plain (not residual)
  roots as in DLA-34 (residual roots: ``DLA(residual_root=True)``). ``forward`` returns the six
  level outputs, strides 1..32. Module names follow the DLA reference (``base_layer``,
  ``level0`` .. ``level5``, ``tree1``, ``tree2``, ``root``, ``project``...), so ImageNet,
  CenterNet and release weights load by name.
  The reference also builds a 1x1 ``project`` in the two outer level-2 trees (levels 3 and 4) whose
  output is never used (the inner tree computes its own); it is not built here (41,728 parameters
  fewer, none without gradient; the release key map drops them, :mod:`gknet.models.loading`).
  Without them DLA-34 + its ImageNet classifier counts 15,742,104 = the paper's 15.74M; with them
  15,783,832 (15.78M), so the paper's figure was evidently counted without them too.
* Neck (CenterNet's ``DLASeg``): DLA-up (iterative aggregation from stride 32 down to stride 4)
  and a final IDA-up over the stride 4 / 8 / 16 outputs. Each ``IDAUp`` step projects a level
  (``proj_i``), upsamples it with a grouped (depthwise) ``ConvTranspose2d`` of kernel ``2f``,
  stride ``f`` initialised to bilinear interpolation (``up_i``, learnable), adds the finer level and
  refines the sum (``node_i``). DLA-34 has 16 such nodes (12 in DLA-up, 4 in IDA-up).

  - ``dla34``: every node a *deformable* 3x3 convolution (DCNv2) + BN + ReLU, exactly the release
    (:class:`DLASegGKNet`, the release's ``DLASeg_nonlocal``, state-dict keys equal to its own);
  - ``dla34-plain``, ``dla34-tiny``: the nodes are plain 3x3 ``Conv2d`` (with bias, so that a DCN
    node's ``weight`` / ``bias`` load into it; its offset branch has no counterpart) + BN + ReLU,
    inside the generic :class:`gknet.models.gknet.GKNet`; for CPU work (BENCHMARKS.md).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from gknet.models.heads import ReleaseHeads
from gknet.models.layers import INPUT_MULTIPLE, bilinear_upsampler, bn, check_input, init_convs, scaled
from gknet.models.nonlocal_block import ReleaseNonLocalBlock

__all__ = [
    "DLA",
    "DLANeck",
    "DLAUp",
    "IDAUp",
    "AggregationConv",
    "DeformAggregation",
    "DLASegGKNet",
    "dla34_channels",
]

#: DLA-34's levels and channels.
DLA34_LEVELS = (1, 1, 1, 2, 2, 1)
DLA34_CHANNELS = (16, 32, 64, 128, 256, 512)


def dla34_channels(width: float) -> list[int]:
    """DLA-34's six channel counts at a width multiplier."""
    return [scaled(c, width) for c in DLA34_CHANNELS]


class BasicBlock(nn.Module):
    """Two 3x3 conv + BN, residual added before the last ReLU; ``residual`` may be given."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = bn(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, stride=1, padding=1, bias=False)
        self.bn2 = bn(out_channels)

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
        self.bn = bn(out_channels)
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

    def __init__(
        self,
        levels: int,
        in_channels: int,
        out_channels: int,
        stride: int = 1,
        *,
        level_root: bool = False,
        root_dim: int = 0,
        residual_root: bool = False,
    ) -> None:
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
            self.tree2 = Tree(
                levels - 1,
                out_channels,
                out_channels,
                1,
                root_dim=root_dim + out_channels,
                residual_root=residual_root,
            )
        self.downsample = nn.MaxPool2d(stride, stride=stride) if stride > 1 else None
        # the residual projection is only consumed by a block (levels == 1); see module docstring
        self.project = (
            nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride=1, bias=False), bn(out_channels))
            if in_channels != out_channels and levels == 1
            else None
        )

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
        layers += [
            nn.Conv2d(
                in_channels if i == 0 else out_channels,
                out_channels,
                3,
                stride=stride if i == 0 else 1,
                padding=1,
                bias=False,
            ),
            bn(out_channels),
            nn.ReLU(inplace=True),
        ]
    return nn.Sequential(*layers)


class DLA(nn.Module):
    """Deep Layer Aggregation backbone; ``forward`` returns the six level outputs, strides 1..32.

    Module names follow the DLA reference (``base_layer``, ``level0`` .. ``level5``, ``tree1``,
    ``tree2``, ``root``, ``project``, ``conv1`` / ``bn1``...) so that ImageNet / CenterNet weights
    load by name.
    """

    def __init__(
        self,
        levels: Sequence[int] = (1, 1, 1, 2, 2, 1),
        channels: Sequence[int] = (16, 32, 64, 128, 256, 512),
        *,
        in_channels: int = 3,
        residual_root: bool = False,
    ) -> None:
        super().__init__()
        if len(levels) != 6 or len(channels) != 6:
            raise ValueError("DLA takes 6 levels and 6 channel counts")
        c = list(channels)
        self.channels = c
        self.strides = [1, 2, 4, 8, 16, 32]
        self.base_layer = nn.Sequential(
            nn.Conv2d(in_channels, c[0], 7, stride=1, padding=3, bias=False), bn(c[0]), nn.ReLU(inplace=True)
        )
        self.level0 = _conv_level(c[0], c[0], levels[0], 1)
        self.level1 = _conv_level(c[0], c[1], levels[1], 2)
        self.level2 = Tree(levels[2], c[1], c[2], 2, level_root=False, residual_root=residual_root)
        self.level3 = Tree(levels[3], c[2], c[3], 2, level_root=True, residual_root=residual_root)
        self.level4 = Tree(levels[4], c[3], c[4], 2, level_root=True, residual_root=residual_root)
        self.level5 = Tree(levels[5], c[4], c[5], 2, level_root=True, residual_root=residual_root)
        init_convs(self)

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
        self.actf = nn.Sequential(bn(out_channels), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.actf(self.conv(x))


class DeformAggregation(nn.Module):
    """Deformable 3x3 conv (DCNv2, :class:`gknet.models.dcn.DCN`) + BN + ReLU: CenterNet's and the
    release's ``DeformConv`` node, with its names (``conv`` holding ``weight``, ``bias`` and the
    offset branch ``conv_offset_mask``; ``actf.0`` the BatchNorm)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        from gknet.models.dcn import DCN

        self.actf = nn.Sequential(bn(out_channels), nn.ReLU(inplace=True))
        self.conv = DCN(
            in_channels, out_channels, kernel_size=3, stride=1, padding=1, dilation=1, deformable_groups=1
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.actf(self.conv(x))


#: An aggregation node: (in_channels, out_channels) -> module.
NodeFactory = Callable[[int, int], nn.Module]


class IDAUp(nn.Module):
    """Iterative deep aggregation upwards: layer i is projected to ``out_channels``, upsampled by
    ``up_factors[i]`` onto layer i-1's grid, added to it and refined by a node; in place on a list.

    ``channels[0]`` / ``up_factors[0]`` describe the layer everything is aggregated onto; ``node``
    builds the ``proj_i`` and ``node_i`` convolutions (plain or deformable).
    """

    def __init__(
        self,
        out_channels: int,
        channels: Sequence[int],
        up_factors: Sequence[int],
        *,
        node: NodeFactory = AggregationConv,
    ) -> None:
        super().__init__()
        for i in range(1, len(channels)):
            f = int(up_factors[i])
            setattr(self, f"proj_{i}", node(channels[i], out_channels))
            setattr(self, f"up_{i}", bilinear_upsampler(out_channels, f, grouped=True))
            setattr(self, f"node_{i}", node(out_channels, out_channels))

    def forward(self, layers: list[torch.Tensor], start: int, end: int) -> None:
        for i in range(start + 1, end):
            k = i - start
            up = getattr(self, f"up_{k}")(getattr(self, f"proj_{k}")(layers[i]))
            layers[i] = getattr(self, f"node_{k}")(up + layers[i - 1])


class DLAUp(nn.Module):
    """DLA-up: IDA steps from the deepest level towards ``first_level``; returns the aggregated map
    of each step, finest first (strides 4, 8, 16, 32 for first_level 2)."""

    def __init__(
        self,
        first_level: int,
        channels: Sequence[int],
        scales: Sequence[int],
        *,
        node: NodeFactory = AggregationConv,
    ) -> None:
        super().__init__()
        self.first_level = first_level
        chans = list(channels)
        in_ch = list(channels)
        sc = [int(s) for s in scales]
        for i in range(len(chans) - 1):
            j = len(chans) - i - 2
            setattr(self, f"ida_{i}", IDAUp(chans[j], in_ch[j:], [s // sc[j] for s in sc[j:]], node=node))
            sc[j + 1 :] = [sc[j]] * (len(sc) - j - 1)
            in_ch[j + 1 :] = [chans[j]] * (len(in_ch) - j - 1)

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

    def __init__(
        self,
        channels: Sequence[int],
        *,
        first_level: int = 2,
        last_level: int = 5,
        node: NodeFactory = AggregationConv,
    ) -> None:
        super().__init__()
        c = list(channels)
        self.first_level, self.last_level = first_level, last_level
        self.dla_up = DLAUp(
            first_level, c[first_level:], [2**i for i in range(len(c) - first_level)], node=node
        )
        self.out_channels = c[first_level]
        self.ida_up = IDAUp(
            self.out_channels,
            c[first_level:last_level],
            [2**i for i in range(last_level - first_level)],
            node=node,
        )
        init_convs(self)  # leaves the bilinear ConvTranspose2d untouched

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        return dla_seg_forward(self.dla_up, self.ida_up, features, self.last_level - self.first_level)


def dla_seg_forward(dla_up: DLAUp, ida_up: IDAUp, features: list[torch.Tensor], levels: int) -> torch.Tensor:
    """DLA-up over the backbone's levels, then IDA-up over the first ``levels`` results: the
    stride-4 feature map (B, C[2], H/4, W/4)."""
    x = dla_up(features)
    y = list(x[:levels])
    ida_up(y, 0, len(y))
    return y[-1]


class DLASegGKNet(ReleaseHeads, nn.Module):
    """GKNet with DLA-34 and the deformable DLA-up / IDA-up: the release's ``DLASeg_nonlocal``.

    ``base`` (:class:`DLA`) -> ``dla_up`` -> ``ida_up`` -> F (64 channels at stride 4);
    ``non_local(F)`` feeds the grasp-hypotheses heads, F itself the validation heads (``ct``,
    ``ct_reg``). Keys: ``base.*``, ``dla_up.ida_{0,1,2}.*``, ``ida_up.*``, ``non_local.*``
    (:class:`ReleaseNonLocalBlock`), one attribute per head (``lm.0.weight``...), as the release.
    ``forward(x)`` (B, 3, H, W), H and W multiples of 32 -> dict of raw maps at (H/4, W/4).
    """

    input_multiple = INPUT_MULTIPLE

    def __init__(
        self,
        heads: Mapping[str, int],
        *,
        width: float = 1.0,
        head_conv: int = 256,
        non_local: bool = True,
        in_channels: int = 3,
    ) -> None:
        super().__init__()
        c = dla34_channels(width)
        self.base = DLA(DLA34_LEVELS, c, in_channels=in_channels)
        self.first_level, self.last_level = 2, 5
        self.dla_up = DLAUp(2, c[2:], [2**i for i in range(len(c) - 2)], node=DeformAggregation)
        self.ida_up = IDAUp(c[2], c[2:5], [2**i for i in range(3)], node=DeformAggregation)
        # no re-initialisation of the nodes: a DCN starts as lbin/DCNv2 (zero offset branch)
        self.feature_channels = c[2]
        self.non_local: nn.Module = ReleaseNonLocalBlock(c[2]) if non_local else nn.Identity()
        self._add_heads(heads, c[2], head_conv)

    def part_modules(self) -> dict[str, list[nn.Module]]:
        """Modules by part, for :func:`gknet.models.registry.parameter_breakdown`."""
        return {
            "base": [self.base],
            "neck": [self.dla_up, self.ida_up],
            "non_local": [self.non_local],
            "heads": list(self.heads.values()),
        }

    @property
    def imagenet_classifier_params(self) -> int:
        return self.base.imagenet_classifier_params

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        check_input(x, self.input_multiple)
        feats = dla_seg_forward(self.dla_up, self.ida_up, self.base(x), self.last_level - self.first_level)
        return self._apply_heads(feats, self.non_local(feats))
