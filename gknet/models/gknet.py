"""The plain networks' GKNet: any backbone (``base``) + any neck + non-local block + heads.

This is the generic composition of the plain-conv networks (``dla34-plain``, ``resnet18-plain``,
``resnet50-plain``, ``vgg16-plain``, ``alexnet-plain``, ``dla34-tiny``, ``resnet18-tiny``), whose
state-dict layout (``base.*``, ``neck.*``, ``non_local.{theta,phi,g,out,out_bn}``, ``heads.<name>.*``)
is that of every gknet checkpoint of format 1.0. The release's architectures have their own
classes with the release's names (:mod:`gknet.models.dla`, ``resnet``, ``vgg``, ``alexnet``,
``hourglass``).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn as nn

from gknet.models.heads import VALIDATION_HEADS, make_head
from gknet.models.layers import INPUT_MULTIPLE, check_input
from gknet.models.nonlocal_block import NonLocalBlock

__all__ = ["GKNet"]


class GKNet(nn.Module):
    """Backbone (``base``) -> neck -> features F; ``non_local(F)`` feeds the grasp-hypotheses heads,
    ``F`` itself feeds the validation heads. ``forward(x)``: (B, 3, H, W), H and W multiples of 32
    -> dict of raw maps at (H/4, W/4) (:mod:`gknet.models`).

    Args:
        base: feature extractor returning a list of maps (the neck consumes it).
        neck: module taking that list to (B, F, H/4, W/4); must expose ``out_channels``.
        heads: name -> output channels (:func:`gknet.models.heads.gknet_heads`).
        head_conv: channels of each head's 3x3 conv.
        non_local: insert the non-local block (``False``: identity, for ablation).
    """

    input_multiple = INPUT_MULTIPLE

    def __init__(
        self,
        base: nn.Module,
        neck: nn.Module,
        heads: Mapping[str, int],
        *,
        head_conv: int,
        non_local: bool = True,
    ) -> None:
        super().__init__()
        self.base = base
        self.neck = neck
        f = int(neck.out_channels)
        self.feature_channels = f
        self.non_local: nn.Module = NonLocalBlock(f) if non_local else nn.Identity()
        self.head_names = tuple(heads)
        self.heads = nn.ModuleDict({n: make_head(f, head_conv, c, name=n) for n, c in heads.items()})

    def part_modules(self) -> dict[str, list[nn.Module]]:
        """Modules by part, for :func:`gknet.models.registry.parameter_breakdown`."""
        return {
            "base": [self.base],
            "neck": [self.neck],
            "non_local": [self.non_local],
            "heads": [self.heads],
        }

    @property
    def imagenet_classifier_params(self) -> int:
        return int(getattr(self.base, "imagenet_classifier_params", 0))

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        check_input(x, self.input_multiple)
        feats = self.neck(self.base(x))
        coupled = self.non_local(feats)
        return {n: head(feats if n in VALIDATION_HEADS else coupled) for n, head in self.heads.items()}
