"""The architecture registry: names -> networks, :func:`build_model`, parameter counts.

Release architectures (the networks of the paper's tables, state-dict keys equal to the GKNet
release's own, so a release checkpoint loads by name; :mod:`gknet.models.loading` lists the few
keys that differ): ``dla34`` (DLA-34 with the 16 deformable DLA-up / IDA-up nodes), ``resnet18``,
``resnet50``, ``vgg16``, ``alexnet`` (each with the release's deconvolution neck), ``hg52`` and
``hg104`` (the release's hourglass, one and two stacks). Every one has the centre-offset head
``ct_reg`` by default, as the release.

Plain networks, for CPU work and for the checkpoints gknet wrote before these existed (format
1.0, whose arch names meant them): ``dla34-plain`` (DLA-up / IDA-up with plain 3x3 convolutions),
``resnet18-plain``, ``resnet50-plain``, ``vgg16-plain``, ``alexnet-plain`` (CenterNet's plain
ResNet-style neck, 256 / 128 / 64 channels; AlexNet padded to exact power-of-two strides),
``dla34-tiny`` and ``resnet18-tiny`` (the plain ones at 0.25 width, head conv 32: ``dla34-tiny``
1.20M parameters, ``resnet18-tiny`` 0.92M; one Adam step of ``dla34-tiny`` on a batch of 8 at
128 px takes ~0.13 s on 2 cores). The tiny variants keep the plain necks: at 0.25 width the
release's fixed 256-channel deconvolutions would hold most of the network.

Parameter counts (:func:`parameter_breakdown`) follow the paper's convention for its backbone
table: the ImageNet classifier network (backbone + its classifier), which is how the paper's
15.74M for DLA-34 and 25.56M for ResNet-50 arise (:data:`PAPER_BACKBONE_PARAMS`). The hourglass
has no ImageNet classifier; its backbone count is the network without neck, non-local block and
heads.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
import torch.nn as nn

from gknet.models.alexnet import AlexNet, AlexNetGKNet
from gknet.models.dla import DLA, DLA34_LEVELS, DLANeck, DLASegGKNet, dla34_channels
from gknet.models.gknet import GKNet
from gknet.models.heads import gknet_heads
from gknet.models.hourglass import HourglassGKNet
from gknet.models.layers import scaled
from gknet.models.necks import DeconvNeck
from gknet.models.resnet import RESNET_LAYERS, Bottleneck, ResidualBlock, ResNet, ResNetGKNet
from gknet.models.vgg import VGG16, VGGGKNet

__all__ = [
    "ARCHS",
    "ArchSpec",
    "PAPER_BACKBONE_PARAMS",
    "RELEASE_ARCHS",
    "ARCH_RENAMES_1_0",
    "build_model",
    "count_parameters",
    "parameter_breakdown",
    "arch_table",
]

#: Parameter counts the paper reports ("Backbone Network Comparison" table), in parameters.
#: The convention is the ImageNet classifier network: DLA-34 15.74M (GKNet's own row); ResNet-50
#: 25.56M is the figure the same table gives for the ResNet-50 backbones of other works. The paper
#: gives no count for ResNet-18, VGG-16, AlexNet or the hourglasses (None).
PAPER_BACKBONE_PARAMS: dict[str, float | None] = {
    "dla34": 15.74e6,
    "resnet18": None,
    "resnet50": 25.56e6,
    "vgg16": None,
    "alexnet": None,
    "hg52": None,
    "hg104": None,
}

#: Builder: (heads, width, head_conv, non_local, in_channels) -> network.
Builder = Callable[[Mapping[str, int], float, int, bool, int], nn.Module]


@dataclass(frozen=True)
class ArchSpec:
    """One registry entry.

    Attributes:
        name: the registry key.
        build: ``build(heads, width, head_conv, non_local, in_channels) -> nn.Module``.
        head_conv: default channels of the heads' 3x3 conv (256 DLA, 64 others; the hourglass
            heads are 256 whatever it says).
        width: default channel multiplier.
        family: the paper's backbone this is a variant of (``dla34``, ``resnet18`` ...).
        release: the release's layout and keys (True) or a plain network (False).
        ct_offset: build the ``ct_reg`` head by default.
        input_multiple: input sides must be multiples of this.
        description: one line for ``gknet archs``.
    """

    name: str
    build: Builder
    head_conv: int
    width: float = 1.0
    family: str = ""
    release: bool = False
    ct_offset: bool = False
    input_multiple: int = 32
    description: str = ""

    @property
    def paper_params(self) -> float | None:
        """The paper's backbone count for this family (full width only), else None."""
        return PAPER_BACKBONE_PARAMS.get(self.family) if self.width == 1.0 else None


def _plain_dla34(
    heads: Mapping[str, int], width: float, head_conv: int, non_local: bool, in_channels: int
) -> nn.Module:
    c = dla34_channels(width)
    return GKNet(
        DLA(DLA34_LEVELS, c, in_channels=in_channels),
        DLANeck(c),
        heads,
        head_conv=head_conv,
        non_local=non_local,
    )


def _plain(make_base: Callable[[float, int], nn.Module]) -> Builder:
    def build(
        heads: Mapping[str, int], width: float, head_conv: int, non_local: bool, in_channels: int
    ) -> nn.Module:
        base = make_base(width, in_channels)
        neck = DeconvNeck(base.out_channels, [scaled(c, width) for c in (256, 128, 64)])
        return GKNet(base, neck, heads, head_conv=head_conv, non_local=non_local)

    return build


def _plain_resnet(depth: int) -> Callable[[float, int], nn.Module]:
    block = ResidualBlock if depth < 50 else Bottleneck
    return lambda w, c: ResNet(block, RESNET_LAYERS[depth], width=w, in_channels=c)


def _release_dla34(
    heads: Mapping[str, int], width: float, head_conv: int, non_local: bool, in_channels: int
) -> nn.Module:
    return DLASegGKNet(heads, width=width, head_conv=head_conv, non_local=non_local, in_channels=in_channels)


def _release_resnet(depth: int) -> Builder:
    return lambda h, w, hc, nl, c: ResNetGKNet(depth, h, width=w, head_conv=hc, non_local=nl, in_channels=c)


def _release_vgg16(
    heads: Mapping[str, int], width: float, head_conv: int, non_local: bool, in_channels: int
) -> nn.Module:
    return VGGGKNet(heads, width=width, head_conv=head_conv, non_local=non_local, in_channels=in_channels)


def _release_alexnet(
    heads: Mapping[str, int], width: float, head_conv: int, non_local: bool, in_channels: int
) -> nn.Module:
    return AlexNetGKNet(heads, width=width, head_conv=head_conv, non_local=non_local, in_channels=in_channels)


def _release_hourglass(stacks: int) -> Builder:
    return lambda h, w, hc, nl, c: HourglassGKNet(h, stacks=stacks, width=w, non_local=nl, in_channels=c)


def _release(
    name: str, build: Builder, head_conv: int, description: str, *, input_multiple: int = 32
) -> ArchSpec:
    return ArchSpec(name, build, head_conv, 1.0, name, True, True, input_multiple, description)


ARCHS: dict[str, ArchSpec] = {
    "dla34": _release(
        "dla34", _release_dla34, 256, "DLA-34 + DLA-up / IDA-up with 16 DCNv2 nodes: the paper's GKNet"
    ),
    "resnet18": _release(
        "resnet18", _release_resnet(18), 64, "ResNet-18 + the release's three 256-channel deconvolutions"
    ),
    "resnet50": _release(
        "resnet50", _release_resnet(50), 64, "ResNet-50 + the release's three 256-channel deconvolutions"
    ),
    "vgg16": _release(
        "vgg16", _release_vgg16, 64, "VGG-16 (BN) + the release's three 256-channel deconvolutions"
    ),
    "alexnet": _release(
        "alexnet", _release_alexnet, 64, "AlexNet + the release's three 256-channel deconvolutions"
    ),
    "hg52": _release(
        "hg52",
        _release_hourglass(1),
        256,
        "Hourglass-52: the release's hourglass, one stack",
        input_multiple=128,
    ),
    "hg104": _release(
        "hg104",
        _release_hourglass(2),
        256,
        "Hourglass-104: the release's hourglass, two stacks",
        input_multiple=128,
    ),
    "dla34-plain": ArchSpec(
        "dla34-plain",
        _plain_dla34,
        256,
        1.0,
        "dla34",
        description="DLA-34 + DLA-up / IDA-up with plain 3x3 nodes (CPU work; gknet 1.0's 'dla34')",
    ),
    "resnet18-plain": ArchSpec(
        "resnet18-plain",
        _plain(_plain_resnet(18)),
        64,
        1.0,
        "resnet18",
        description="ResNet-18 + plain 3-stage deconv neck (gknet 1.0's 'resnet18')",
    ),
    "resnet50-plain": ArchSpec(
        "resnet50-plain",
        _plain(_plain_resnet(50)),
        64,
        1.0,
        "resnet50",
        description="ResNet-50 + plain 3-stage deconv neck (gknet 1.0's 'resnet50')",
    ),
    "vgg16-plain": ArchSpec(
        "vgg16-plain",
        _plain(lambda w, c: VGG16(width=w, in_channels=c)),
        64,
        1.0,
        "vgg16",
        description="VGG-16 (BN) + plain 3-stage deconv neck (gknet 1.0's 'vgg16')",
    ),
    "alexnet-plain": ArchSpec(
        "alexnet-plain",
        _plain(lambda w, c: AlexNet(width=w, in_channels=c)),
        64,
        1.0,
        "alexnet",
        description="AlexNet (power-of-two paddings) + plain 3-stage deconv neck (gknet 1.0's 'alexnet')",
    ),
    "dla34-tiny": ArchSpec(
        "dla34-tiny", _plain_dla34, 32, 0.25, "dla34", description="dla34-plain at 0.25 width (CPU training)"
    ),
    "resnet18-tiny": ArchSpec(
        "resnet18-tiny",
        _plain(_plain_resnet(18)),
        32,
        0.25,
        "resnet18",
        description="resnet18-plain at 0.25 width (CPU training)",
    ),
}

#: The seven architectures of the release (and of the paper's backbone tables).
RELEASE_ARCHS = tuple(name for name, spec in ARCHS.items() if spec.release)

#: What the arch names of a format-1.0 gknet checkpoint mean today (the plain networks).
ARCH_RENAMES_1_0 = {
    "dla34": "dla34-plain",
    "resnet18": "resnet18-plain",
    "resnet50": "resnet50-plain",
    "vgg16": "vgg16-plain",
    "alexnet": "alexnet-plain",
}


def build_model(
    arch: str,
    num_classes: int,
    *,
    width: float | None = None,
    head_conv: int | None = None,
    non_local: bool = True,
    ct_offset: bool | None = None,
    in_channels: int = 3,
) -> nn.Module:
    """A GKNet from the registry. ``forward(x)``: (B, 3, H, W) -> dict of raw maps at (H/4, W/4)
    (a multi-stack hourglass in training mode: a list of them, :mod:`gknet.models.hourglass`).

    Args:
        arch: a key of :data:`ARCHS`.
        num_classes: orientation classes C (18 Cornell, 36 Jacquard / AJD).
        width: channel multiplier (default: the arch's; 1.0 for the paper's and the release's
            checkpoints).
        head_conv: channels of the heads' 3x3 conv (default: the arch's: 256 DLA, 64 others).
        non_local: insert the non-local block before the grasp-hypotheses heads.
        ct_offset: build the ``ct_reg`` (2) head (default: the arch's: True for the release's
            architectures, False for the plain ones); the loss trains it, the decoder ignores it.
        in_channels: input channels (3: RG-D).
    """
    if arch not in ARCHS:
        raise ValueError(f"unknown arch {arch!r}; choose one of {', '.join(ARCHS)}")
    spec = ARCHS[arch]
    w = spec.width if width is None else float(width)
    if not 0 < w <= 4:
        raise ValueError(f"width must be in (0, 4], got {w}")
    heads = gknet_heads(num_classes, ct_offset=spec.ct_offset if ct_offset is None else bool(ct_offset))
    return spec.build(
        heads, w, spec.head_conv if head_conv is None else int(head_conv), bool(non_local), int(in_channels)
    )


def count_parameters(model: nn.Module, *, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters; buffers (BN running statistics) are not parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def parameter_breakdown(model: nn.Module) -> dict[str, int]:
    """Parameters by part: ``base``, ``neck``, ``non_local``, ``heads``, ``total``, and
    ``base_imagenet``: the base plus the ImageNet classifier that network carries (the paper's
    convention for its backbone table; compare with :data:`PAPER_BACKBONE_PARAMS`)."""
    parts = {
        name: sum(count_parameters(m) for m in modules) for name, modules in model.part_modules().items()
    }
    parts["total"] = count_parameters(model)
    parts["base_imagenet"] = parts["base"] + int(getattr(model, "imagenet_classifier_params", 0))
    return parts


def arch_table(class_counts: Mapping[str, int] | None = None) -> list[dict[str, object]]:
    """One row per architecture (what ``gknet archs`` prints): name, family, release layout,
    width, input multiple, description, the backbone count as the paper counts it
    (``backbone``: with the ImageNet classifier where the backbone has one), ``backbone_alone``,
    the paper's figure, and the whole network's count for each dataset of ``class_counts``
    (default AJD 36 and Cornell 18 classes: ``total_ajd``, ``total_cornell``)."""
    counts = dict(class_counts or {"ajd": 36, "cornell": 18})
    rows: list[dict[str, object]] = []
    for name, spec in ARCHS.items():
        row: dict[str, object] = {
            "arch": name,
            "family": spec.family,
            "release": spec.release,
            "width": spec.width,
            "input_multiple": spec.input_multiple,
            "description": spec.description,
        }
        for dataset, classes in counts.items():
            with torch.device("meta"):  # shapes only: no memory, no initialisation
                parts = parameter_breakdown(build_model(name, classes))
            row[f"total_{dataset}"] = parts["total"]
            row.setdefault("backbone", parts["base_imagenet"])
            row.setdefault("backbone_alone", parts["base"])
        row["paper_backbone"] = spec.paper_params
        rows.append(row)
    return rows
