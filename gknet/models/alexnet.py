"""AlexNet's five convolutions (Krizhevsky et al. 2012; torchvision channels 64, 192, 384, 256,
256 and ``features`` indices), in two paddings.

* the release's (``alexnet``, :class:`AlexNetGKNet`, the release's ``PoseAlexNet``): torchvision's
  paddings, conv1 11x11 stride 4 padding 2 and unpadded 3x3 stride-2 max-pools. An input of side
  32 m (m >= 2) gives 8m - 1, 4m - 1, 2m - 1 and m - 1 (15 at 512); the first deconvolution
  (padding 0) makes that 2m, and the next two 4m and 8m: stride 4 again;
* the plain network's (``alexnet-plain``, :class:`AlexNet` with ``release_padding=False``): conv1
  padded by 5 and the max-pools by 1, so that every stage is an exact power-of-two reduction
  (8m, 4m, 2m, m) and :class:`gknet.models.necks.DeconvNeck` applies unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn as nn

from gknet.models.layers import fc_classifier_params, init_convs, scaled
from gknet.models.necks import DeconvGKNet

__all__ = ["AlexNet", "AlexNetGKNet"]


class AlexNet(nn.Module):
    """AlexNet's five convolutions with ReLU and three max-pools (``features``); see the module
    docstring for ``release_padding``."""

    def __init__(self, *, width: float = 1.0, in_channels: int = 3, release_padding: bool = False) -> None:
        super().__init__()
        c = [scaled(v, width) for v in (64, 192, 384, 256, 256)]
        pad1, pool_pad = (2, 0) if release_padding else (5, 1)
        self.features = nn.Sequential(
            nn.Conv2d(in_channels, c[0], 11, stride=4, padding=pad1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=pool_pad),
            nn.Conv2d(c[0], c[1], 5, padding=2),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=pool_pad),
            nn.Conv2d(c[1], c[2], 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c[2], c[3], 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c[3], c[4], 3, padding=1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=pool_pad),
        )
        self.out_channels = c[4]
        init_convs(self)

    @property
    def imagenet_classifier_params(self) -> int:
        """AlexNet's three fully connected layers on the 6x6 pooled map (4096, 4096, 1000)."""
        return fc_classifier_params(self.out_channels * 36)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return [self.features(x)]


class AlexNetGKNet(DeconvGKNet):
    """The release's AlexNet GKNet: ``features`` (torchvision paddings), three 256-channel 4x4
    deconvolutions (the first with padding 0), the non-local block, heads 256 -> ``head_conv`` (64)
    -> out. Inputs of side a multiple of 32 and at least 64."""

    input_minimum = 64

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
        trunk = AlexNet(width=width, in_channels=in_channels, release_padding=True)
        self.features = trunk.features
        self.imagenet_classifier_params = trunk.imagenet_classifier_params
        self._add_neck_and_heads(
            heads, trunk.out_channels, scaled(256, width), head_conv, non_local=non_local, first_padding=0
        )

    def backbone_modules(self) -> list[nn.Module]:
        return [self.features]

    def backbone_forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)
