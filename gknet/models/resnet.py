"""ResNet-18 / ResNet-50 (He et al. 2016; torchvision's v1.5 layout and module names).

* :class:`ResNet`: the feature extractor to stride 32 (``conv1``, ``bn1``, ``maxpool``,
  ``layer1`` .. ``layer4``); inside the plain networks (``resnet18-plain``, ``resnet50-plain``,
  ``resnet18-tiny``) it is ``base`` and :class:`gknet.models.necks.DeconvNeck` follows;
* :class:`ResNetGKNet`: the release's ``PoseResNet_NL`` (``msra_resnet_nl.py``), ``resnet18`` and
  ``resnet50``: the same modules as direct attributes, then the release's deconvolution layers,
  non-local block and heads (:class:`gknet.models.necks.DeconvGKNet`); keys equal the release's.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from gknet.models.layers import bn, init_convs, scaled
from gknet.models.necks import DeconvGKNet

__all__ = ["ResidualBlock", "Bottleneck", "ResNet", "ResNetGKNet", "RESNET_LAYERS"]

#: Blocks per stage.
RESNET_LAYERS = {18: (2, 2, 2, 2), 50: (3, 4, 6, 3)}


class ResidualBlock(nn.Module):
    """ResNet basic block (expansion 1) with an optional 1x1 downsample on the shortcut."""

    expansion = 1

    def __init__(self, in_channels: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = bn(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = bn(planes)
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
        self.bn1 = bn(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = bn(planes)
        self.conv3 = nn.Conv2d(planes, out, 1, bias=False)
        self.bn3 = bn(out)
        self.downsample = _shortcut(in_channels, out, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        return F.relu(self.bn3(self.conv3(out)) + identity)


def _shortcut(in_channels: int, out_channels: int, stride: int) -> nn.Sequential | None:
    if stride == 1 and in_channels == out_channels:
        return None
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), bn(out_channels))


class ResNet(nn.Module):
    """ResNet feature extractor (torchvision module names); ``forward`` -> [stride-32 map]."""

    def __init__(
        self,
        block: type[ResidualBlock] | type[Bottleneck],
        layers: Sequence[int],
        *,
        width: float = 1.0,
        in_channels: int = 3,
    ) -> None:
        super().__init__()
        c0 = scaled(64, width)
        self.conv1 = nn.Conv2d(in_channels, c0, 7, stride=2, padding=3, bias=False)
        self.bn1 = bn(c0)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        c = c0
        for i, n in enumerate(layers):
            planes = scaled(64 * 2**i, width)
            blocks = []
            for j in range(n):
                blocks.append(block(c, planes, 2 if (j == 0 and i > 0) else 1))
                c = planes * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
        self.out_channels = c
        init_convs(self)

    @property
    def imagenet_classifier_params(self) -> int:
        """The 1000-way ``fc`` of the ImageNet ResNet."""
        return self.out_channels * 1000 + 1000

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return [x]


class ResNetGKNet(DeconvGKNet):
    """The release's ResNet GKNet (``depth`` 18 or 50): ResNet to stride 32, three 256-channel 4x4
    deconvolutions (N(0, 0.001) at init, as the release), the non-local block, heads 256 ->
    ``head_conv`` (64) -> out."""

    def __init__(
        self,
        depth: int,
        heads: Mapping[str, int],
        *,
        width: float = 1.0,
        head_conv: int = 64,
        non_local: bool = True,
        in_channels: int = 3,
    ) -> None:
        super().__init__()
        if depth not in RESNET_LAYERS:
            raise ValueError(f"ResNet depth must be one of {sorted(RESNET_LAYERS)}, got {depth}")
        block = ResidualBlock if depth < 50 else Bottleneck
        trunk = ResNet(block, RESNET_LAYERS[depth], width=width, in_channels=in_channels)
        for (
            name,
            module,
        ) in trunk.named_children():  # conv1, bn1, maxpool, layer1..4 at the top, as the release
            self.add_module(name, module)
        self.imagenet_classifier_params = trunk.imagenet_classifier_params
        self._add_neck_and_heads(
            heads, trunk.out_channels, scaled(256, width), head_conv, non_local=non_local, init_std=0.001
        )

    def backbone_modules(self) -> list[nn.Module]:
        return [self.conv1, self.bn1, self.layer1, self.layer2, self.layer3, self.layer4]

    def backbone_forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))
