"""GKNet's output heads: declared once (:func:`gknet_heads`), built as CenterNet / the release
builds them, and applied with the validation branch bypassing the non-local block.

Every head is a 3x3 conv (in -> ``head_conv``, with bias), ReLU, 1x1 conv (-> the head's channels,
with bias). ``head_conv`` is 256 for DLA-34 and 64 for ResNet / VGG / AlexNet (the release's
``--head_conv -1``); the Hourglass heads are CornerNet's ``make_kp_layer`` (3x3 conv 256 -> 256
with bias and ReLU, 1x1 conv), one per stack, whatever ``head_conv`` says.

Initial biases: the heatmap heads (``lm``, ``rm``, ``ct``) end with bias -2.19 (sigmoid 0.1, the
focal-loss prior), the others with 0. The release differs and it does not matter once weights are
loaded: its DLA sets -2.19 on every head (an always-true ``if "tl" or ...``), its ResNet draws the
last conv N(0, 0.001) with bias 0, its VGG / AlexNet / Hourglass leave torch's default init.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn as nn

__all__ = [
    "HEATMAP_HEADS",
    "VALIDATION_HEADS",
    "HEATMAP_BIAS",
    "gknet_heads",
    "make_head",
    "init_head_biases",
    "ReleaseHeads",
]

#: Heads that are heatmaps (focal loss, bias prior).
HEATMAP_HEADS = ("lm", "rm", "ct")
#: Heads of the validation branch: they read the features before the non-local block.
VALIDATION_HEADS = ("ct", "ct_reg")
#: Initial bias of the heatmap heads: sigmoid(-2.19) = 0.1.
HEATMAP_BIAS = -2.19


def gknet_heads(num_classes: int, *, ct_offset: bool = False) -> dict[str, int]:
    """The heads, declared once: name -> output channels. ``ct_offset`` adds ``ct_reg`` (2), the
    centre offset every release network has (trained, never read by the decoder)."""
    if num_classes < 1:
        raise ValueError(f"num_classes must be >= 1, got {num_classes}")
    heads = {
        "lm": num_classes,
        "rm": num_classes,
        "lm_tag": 1,
        "rm_tag": 1,
        "lm_reg": 2,
        "rm_reg": 2,
        "ct": 1,
    }
    if ct_offset:
        heads["ct_reg"] = 2
    return heads


def init_head_biases(name: str, last: nn.Conv2d) -> None:
    """Bias of a head's last conv: -2.19 for heatmaps, 0 otherwise."""
    with torch.no_grad():
        last.bias.fill_(HEATMAP_BIAS if name in HEATMAP_HEADS else 0.0)


def make_head(in_channels: int, head_conv: int, out_channels: int, *, name: str) -> nn.Sequential:
    """3x3 conv + ReLU + 1x1 conv; keys ``0.weight``, ``0.bias``, ``2.weight``, ``2.bias``."""
    head = nn.Sequential(
        nn.Conv2d(in_channels, head_conv, 3, padding=1, bias=True),
        nn.ReLU(inplace=True),
        nn.Conv2d(head_conv, out_channels, 1, bias=True),
    )
    with torch.no_grad():
        head[0].bias.zero_()
    init_head_biases(name, head[2])
    return head


class ReleaseHeads:
    """Mixin of the release-layout networks: each head is a direct attribute named after it (the
    release's ``self.__setattr__(head, fc)``), so its keys are ``lm.0.weight`` ... as there."""

    head_names: tuple[str, ...]

    def _add_heads(self, heads: Mapping[str, int], in_channels: int, head_conv: int) -> None:
        self.head_names = tuple(heads)
        for name, channels in heads.items():
            self.add_module(name, make_head(in_channels, head_conv, channels, name=name))  # type: ignore[attr-defined]

    @property
    def heads(self) -> dict[str, nn.Module]:
        """Name -> head module."""
        return {n: getattr(self, n) for n in self.head_names}

    def _apply_heads(self, features: torch.Tensor, coupled: torch.Tensor) -> dict[str, torch.Tensor]:
        return {n: getattr(self, n)(features if n in VALIDATION_HEADS else coupled) for n in self.head_names}
