"""VGG-16 with BatchNorm (Simonyan and Zisserman 2015; torchvision ``vgg16_bn`` ``features``).

* :class:`VGG16`: the thirteen convolutions to stride 32, ``features`` as torchvision indexes it;
  ``base`` of ``vgg16-plain``;
* :class:`VGGGKNet`: the release's ``PoseVGGNet`` (``vggnet_nl.py``, ``batch_norm=True``), ``vgg16``:
  ``features`` then the release's deconvolution layers, non-local block and heads
  (:class:`gknet.models.necks.DeconvGKNet`); keys equal the release's.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn as nn

from gknet.models.layers import bn, fc_classifier_params, init_convs, scaled
from gknet.models.necks import DeconvGKNet

__all__ = ["VGG16", "VGGGKNet", "VGG16_LAYOUT"]

#: Output channels of each 3x3 conv (+ BN + ReLU); "M" a 2x2 max-pool.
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
                out = scaled(int(v), width)
                layers += [nn.Conv2d(c, out, 3, padding=1), bn(out), nn.ReLU(inplace=True)]
                c = out
        self.features = nn.Sequential(*layers)
        self.out_channels = c
        init_convs(self)

    @property
    def imagenet_classifier_params(self) -> int:
        """VGG's three fully connected layers on the 7x7 pooled map (4096, 4096, 1000)."""
        return fc_classifier_params(self.out_channels * 49)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return [self.features(x)]


class VGGGKNet(DeconvGKNet):
    """The release's VGG-16 GKNet: ``features`` (stride 32, 512 channels), three 256-channel 4x4
    deconvolutions, the non-local block, heads 256 -> ``head_conv`` (64) -> out."""

    def __init__(
        self,
        heads: Mapping[str, int],
        *,
        width: float = 1.0,
        head_conv: int = 64,
        non_local: bool = True,
        in_channels: int = 3,
    ) -> None:
        super().__init__()
        trunk = VGG16(width=width, in_channels=in_channels)
        self.features = trunk.features
        self.imagenet_classifier_params = trunk.imagenet_classifier_params
        self._add_neck_and_heads(
            heads, trunk.out_channels, scaled(256, width), head_conv, non_local=non_local
        )

    def backbone_modules(self) -> list[nn.Module]:
        return [self.features]

    def backbone_forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)
