"""Hourglass-52 and Hourglass-104: the release's ``large_hourglass_nl.py`` (CornerNet's
``exkp`` with GKNet's non-local block), one stack (``hg52``) or two (``hg104``).

Layout (widths at full size; every module name and state-dict key is the release's):

* ``pre``: 7x7 conv stride 2 (3 -> 128) + BN + ReLU, then a residual block stride 2 (128 -> 256):
  stride 4.
* ``kps[s]``, one hourglass per stack: five nested levels with dims 256, 256, 384, 384, 384, 512
  and 2, 2, 2, 2, 2, 4 residual blocks. At each level ``up1`` (blocks at the level's dims) runs
  beside ``low1`` (the first block of stride 2: CornerNet's strided convolution, no max-pool),
  ``low2`` (the next level, or 4 blocks at the bottom), ``low3`` (blocks back to the level's dims)
  and a nearest-neighbour x2 upsampling; the two branches are added. Inputs must be multiples of
  128 (stride 4 x 2^5).
* ``cnvs[s]``: 3x3 conv 256 -> 256 + BN + ReLU: the stack's output features.
* between stacks: ``inter = inters[s](ReLU(inters_[s](inter) + cnvs_[s](cnv)))`` (1x1 conv + BN
  each, then a residual block).
* heads: one per stack for every head (``lm.0``, ``lm.1``...): 3x3 conv 256 -> 256 with bias, ReLU,
  1x1 conv (CornerNet's ``make_kp_layer``; ``head_conv`` does not apply).
* ``non_local``: one block, on the last stack only: the last stack's grasp-hypotheses heads read
  ``non_local(cnv)``, its ``ct`` / ``ct_reg`` read ``cnv``; the earlier stacks' heads all read
  their ``cnv`` (the release's forward).

Outputs: the last stack's dict of raw maps at (H/4, W/4). A multi-stack network in training mode
returns the list of every stack's dict instead, earliest first, so that the loss can be taken on
each stack as the release does (:func:`gknet.losses.gknet_loss` averages a list over the stacks);
``model.eval()`` gives the last stack's dict, which decoding and evaluation read (the earlier
stacks' heads are then not computed; the release computes and discards them).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn as nn

from gknet.models.heads import VALIDATION_HEADS, init_head_biases
from gknet.models.layers import check_input, scaled
from gknet.models.nonlocal_block import ReleaseNonLocalBlock

__all__ = ["HourglassGKNet", "HOURGLASS_DIMS", "HOURGLASS_BLOCKS", "HOURGLASS_INPUT_MULTIPLE"]

#: Channels of the five nested levels and the bottom.
HOURGLASS_DIMS = (256, 256, 384, 384, 384, 512)
#: Residual blocks per level.
HOURGLASS_BLOCKS = (2, 2, 2, 2, 2, 4)
#: Input sides must be multiples of this.
HOURGLASS_INPUT_MULTIPLE = 128


class Convolution(nn.Module):
    """k x k conv + BN + ReLU (``with_bn=False``: conv with bias + ReLU); names ``conv``, ``bn``."""

    def __init__(
        self, k: int, in_channels: int, out_channels: int, stride: int = 1, *, with_bn: bool = True
    ) -> None:
        super().__init__()
        self.conv = nn.Conv2d(
            in_channels, out_channels, k, stride=stride, padding=(k - 1) // 2, bias=not with_bn
        )
        self.bn: nn.Module = nn.BatchNorm2d(out_channels) if with_bn else nn.Identity()
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.bn(self.conv(x)))


class Residual(nn.Module):
    """Two 3x3 conv + BN, a (1x1 conv + BN) ``skip`` when the shape changes, ReLU of the sum."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.relu1 = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.skip: nn.Module = (
            nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )
            if stride != 1 or in_channels != out_channels
            else nn.Identity()
        )
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn2(self.conv2(self.relu1(self.bn1(self.conv1(x)))))
        return self.relu(y + self.skip(x))


def _blocks(
    in_channels: int, out_channels: int, count: int, *, stride: int = 1, out_last: bool = False
) -> nn.Sequential:
    """``count`` residual blocks; the channel change (and stride) on the first block, or with
    ``out_last`` on the last one (CornerNet's ``make_layer_revr``)."""
    if out_last:
        layers = [Residual(in_channels, in_channels) for _ in range(count - 1)] + [
            Residual(in_channels, out_channels)
        ]
    else:
        layers = [Residual(in_channels, out_channels, stride)] + [
            Residual(out_channels, out_channels) for _ in range(count - 1)
        ]
    return nn.Sequential(*layers)


class HourglassModule(nn.Module):
    """One hourglass level (module docstring): ``up1`` + upsample(``low3``(``low2``(``low1``(x))))."""

    def __init__(self, levels: int, dims: Sequence[int], blocks: Sequence[int]) -> None:
        super().__init__()
        cur, nxt = dims[0], dims[1]
        self.up1 = _blocks(cur, cur, blocks[0])
        self.low1 = _blocks(cur, nxt, blocks[0], stride=2)
        self.low2: nn.Module = (
            HourglassModule(levels - 1, dims[1:], blocks[1:]) if levels > 1 else _blocks(nxt, nxt, blocks[1])
        )
        self.low3 = _blocks(nxt, cur, blocks[0], out_last=True)
        self.up2 = nn.Upsample(scale_factor=2)  # nearest

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.up1(x) + self.up2(self.low3(self.low2(self.low1(x))))


def _kp_head(in_channels: int, mid_channels: int, out_channels: int, *, name: str) -> nn.Sequential:
    head = nn.Sequential(
        Convolution(3, in_channels, mid_channels, with_bn=False), nn.Conv2d(mid_channels, out_channels, 1)
    )
    init_head_biases(name, head[1])
    return head


class HourglassGKNet(nn.Module):
    """GKNet on a stacked hourglass (module docstring). ``stacks`` 1 (Hg-52) or 2 (Hg-104)."""

    input_multiple = HOURGLASS_INPUT_MULTIPLE

    def __init__(
        self,
        heads: Mapping[str, int],
        *,
        stacks: int = 2,
        width: float = 1.0,
        non_local: bool = True,
        in_channels: int = 3,
    ) -> None:
        super().__init__()
        if stacks < 1:
            raise ValueError(f"an hourglass needs at least one stack, got {stacks}")
        dims = [scaled(d, width) for d in HOURGLASS_DIMS]
        cur, cnv = dims[0], scaled(256, width)
        self.stacks = stacks
        self.head_names = tuple(heads)
        self.feature_channels = cnv
        self.pre = nn.Sequential(
            Convolution(7, in_channels, scaled(128, width), stride=2),
            Residual(scaled(128, width), cur, stride=2),
        )
        self.kps = nn.ModuleList([HourglassModule(5, dims, HOURGLASS_BLOCKS) for _ in range(stacks)])
        self.cnvs = nn.ModuleList([Convolution(3, cur, cnv) for _ in range(stacks)])
        self.inters = nn.ModuleList([Residual(cur, cur) for _ in range(stacks - 1)])
        self.inters_ = nn.ModuleList(
            [
                nn.Sequential(nn.Conv2d(cur, cur, 1, bias=False), nn.BatchNorm2d(cur))
                for _ in range(stacks - 1)
            ]
        )
        self.cnvs_ = nn.ModuleList(
            [
                nn.Sequential(nn.Conv2d(cnv, cur, 1, bias=False), nn.BatchNorm2d(cur))
                for _ in range(stacks - 1)
            ]
        )
        self.non_local: nn.Module = ReleaseNonLocalBlock(cnv) if non_local else nn.Identity()
        for name, channels in heads.items():
            self.add_module(
                name, nn.ModuleList([_kp_head(cnv, cur, channels, name=name) for _ in range(stacks)])
            )
        self.relu = nn.ReLU(inplace=True)

    @property
    def heads(self) -> dict[str, nn.Module]:
        """Name -> the last stack's head."""
        return {n: getattr(self, n)[-1] for n in self.head_names}

    def part_modules(self) -> dict[str, list[nn.Module]]:
        """Modules by part, for :func:`gknet.models.registry.parameter_breakdown` (no neck: the
        hourglass ends at stride 4)."""
        return {
            "base": [self.pre, self.kps, self.cnvs, self.inters, self.inters_, self.cnvs_],
            "neck": [],
            "non_local": [self.non_local],
            "heads": [getattr(self, n) for n in self.head_names],
        }

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor] | list[dict[str, torch.Tensor]]:
        check_input(x, self.input_multiple)
        all_stacks = self.training and self.stacks > 1
        inter = self.pre(x)
        outs: list[dict[str, torch.Tensor]] = []
        for s in range(self.stacks):
            cnv = self.cnvs[s](self.kps[s](inter))
            last = s == self.stacks - 1
            if last or all_stacks:  # an earlier stack's heads only matter to the training loss
                coupled = self.non_local(cnv) if last else cnv
                outs.append(
                    {
                        n: getattr(self, n)[s](cnv if n in VALIDATION_HEADS else coupled)
                        for n in self.head_names
                    }
                )
            if not last:
                inter = self.inters[s](self.relu(self.inters_[s](inter) + self.cnvs_[s](cnv)))
        return outs if all_stacks else outs[-1]
