"""Necks that bring a stride-32 backbone to stride 4, and the release's deconvolution networks.

* :class:`DeconvNeck`: the neck of the plain networks (``resnet18-plain`` ... ``resnet18-tiny``):
  CenterNet's ResNet neck with plain convs, per stage a 3x3 conv + BN + ReLU then a
  bilinear-initialised 4x4 stride-2 ``ConvTranspose2d`` + BN + ReLU, 256 / 128 / 64 channels.
* :func:`release_deconv_layers` and :class:`DeconvGKNet`: the release's ``msra_resnet_nl.py``,
  ``vggnet_nl.py`` and ``alexnet_nl.py``: three ``ConvTranspose2d`` (kernel 4, stride 2, padding 1,
  no bias) of 256 channels, each with BN + ReLU, no deformable conv (keys ``deconv_layers.{0,1,3,
  4,6,7}``); the non-local block on that 256-channel map; heads 256 -> ``head_conv`` (64) -> out.
  AlexNet's first deconvolution has padding 0 (its stride-32 map is one pixel short: 15 at 512).
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence

import torch
import torch.nn as nn

from gknet.models.heads import ReleaseHeads
from gknet.models.layers import INPUT_MULTIPLE, bilinear_upsampler, bn, check_input, init_convs
from gknet.models.nonlocal_block import ReleaseNonLocalBlock

__all__ = ["DeconvNeck", "DeconvGKNet", "release_deconv_layers"]


class DeconvNeck(nn.Module):
    """The plain-network neck (``*-plain``, ``resnet18-tiny``), CenterNet's ResNet neck with plain convs: per stage 3x3 conv + BN + ReLU, then a bilinear-
    initialised 4x4 stride-2 ConvTranspose2d + BN + ReLU; three stages take stride 32 to 4."""

    def __init__(self, in_channels: int, channels: Sequence[int] = (256, 128, 64)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for out in channels:
            layers += [nn.Conv2d(c, out, 3, padding=1, bias=False), bn(out), nn.ReLU(inplace=True)]
            init_convs(layers[-3])
            layers += [bilinear_upsampler(out, 2, grouped=False), bn(out), nn.ReLU(inplace=True)]
            c = out
        self.layers = nn.Sequential(*layers)
        self.out_channels = c
        for m in self.layers:
            if isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        return self.layers(features[-1])


def release_deconv_layers(
    in_channels: int, channels: int = 256, *, first_padding: int = 1, init_std: float | None = None
) -> nn.Sequential:
    """Three (ConvTranspose2d 4x4 stride 2, no bias; BN; ReLU) stages of ``channels`` each.

    ``first_padding``: padding of the first deconvolution (1; AlexNet's 0). ``init_std``: draw the
    deconvolution weights N(0, init_std) as the release's ResNet does (None: torch's default, as
    its VGG and AlexNet)."""
    layers: list[nn.Module] = []
    c = in_channels
    for i in range(3):
        up = nn.ConvTranspose2d(
            c, channels, 4, stride=2, padding=first_padding if i == 0 else 1, output_padding=0, bias=False
        )
        if init_std is not None:
            nn.init.normal_(up.weight, std=init_std)
        layers += [up, bn(channels), nn.ReLU(inplace=True)]
        c = channels
    return nn.Sequential(*layers)


class DeconvGKNet(ReleaseHeads, nn.Module, metaclass=abc.ABCMeta):
    """Base of the release's ResNet / VGG / AlexNet GKNets: a subclass builds its backbone modules
    as direct attributes (the release's names) and defines :meth:`backbone_forward` and
    :meth:`backbone_modules`; this class adds ``deconv_layers``, ``non_local`` and the heads.

    ``forward(x)``: (B, 3, H, W), H and W multiples of 32 (AlexNet: at least 64) -> dict of raw
    maps at (H/4, W/4); ``ct`` and ``ct_reg`` read the deconvolution map, the others its non-local
    transform.
    """

    input_multiple = INPUT_MULTIPLE
    input_minimum = INPUT_MULTIPLE

    def _add_neck_and_heads(
        self,
        heads: Mapping[str, int],
        backbone_channels: int,
        channels: int,
        head_conv: int,
        *,
        non_local: bool,
        first_padding: int = 1,
        init_std: float | None = None,
    ) -> None:
        self.deconv_layers = release_deconv_layers(
            backbone_channels, channels, first_padding=first_padding, init_std=init_std
        )
        self.feature_channels = channels
        self.non_local: nn.Module = ReleaseNonLocalBlock(channels) if non_local else nn.Identity()
        self._add_heads(heads, channels, head_conv)

    @abc.abstractmethod
    def backbone_forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> the stride-32 map."""

    @abc.abstractmethod
    def backbone_modules(self) -> list[nn.Module]:
        """The backbone's modules (for the parameter breakdown)."""

    def part_modules(self) -> dict[str, list[nn.Module]]:
        """Modules by part, for :func:`gknet.models.registry.parameter_breakdown`."""
        return {
            "base": self.backbone_modules(),
            "neck": [self.deconv_layers],
            "non_local": [self.non_local],
            "heads": list(self.heads.values()),
        }

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        check_input(x, self.input_multiple, minimum=self.input_minimum)
        feats = self.deconv_layers(self.backbone_forward(x))
        return self._apply_heads(feats, self.non_local(feats))
