"""Starting weights by key layout: the files ``gknet train --init`` recognises, and where each of
their tensors lands in our networks.

Known layouts (:data:`LAYOUTS`), recognised from their keys (a ``module.`` prefix and a
``{"state_dict": ...}`` wrapper allowed):

``centernet-coco-dla34``
    CenterNet's COCO detector ``ctdet_coco_dla_2x.pth`` (DLASeg: ``base.*``, ``dla_up.*``,
    ``ida_up.*`` with the DCN offset branches ``conv_offset_mask``, heads ``hm`` / ``wh`` /
    ``reg``): into ``dla34`` the backbone, DLA-up and IDA-up load key for key, offset branches
    included; into the plain DLA-34s the backbone and the necks' convolutions (no offset branches
    there). CenterNet's heads, its ImageNet ``base.fc`` and the two projections the reference DLA
    computes and never uses (``base.level3.project``, ``base.level4.project``) are not used; the
    non-local block and GKNet's heads start new.
``imagenet-dla34``
    The ImageNet DLA-34 classifier (``dla34-ba72cf86.pth``, ucbdrive/dla: ``base_layer``,
    ``level0`` ... ``level5``, ``fc``): the backbone; ``fc`` and the two unused projections not
    used; necks, non-local block and heads start new.
``torchvision-resnet18``, ``torchvision-resnet50``, ``torchvision-vgg16-bn``, ``torchvision-alexnet``
    torchvision's ImageNet classifiers (``conv1`` / ``bn1`` / ``layer1-4`` / ``fc``;
    ``features`` / ``classifier``): the backbone of the same family; the classifier not used.

A layout fits only its family (DLA-34 weights into a DLA-34, ...). Every backbone tensor the
layout promises must land (same name, same shape), or the init is refused: a file that only
looks like a layout is not loaded partially. Files of no known layout go through
:func:`gknet.models.loading.load_init_weights` (complete, or refused unless ``--init-partial``).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import torch
import torch.nn as nn

__all__ = [
    "LAYOUTS",
    "Layout",
    "InitReport",
    "InitLayoutError",
    "detect_layout",
    "init_from_layout",
    "model_part",
]


class InitLayoutError(ValueError):
    """A layout that does not fit the model, or a file that does not hold what its layout promises."""


@dataclass(frozen=True)
class Layout:
    """One known key layout.

    Attributes:
        name: the layout's name (``--init-layout``, ``init_layout`` in config.json).
        title: one line for reports.
        families: the arch families it fits (:attr:`gknet.models.registry.ArchSpec.family`).
        detect: file keys -> shapes -> whether the file is of this layout.
        unused: (regex, why) of file keys that have no counterpart in any of our networks.
    """

    name: str
    title: str
    families: tuple[str, ...]
    detect: Callable[[Mapping[str, tuple[int, ...]]], bool]
    unused: tuple[tuple[str, str], ...] = ()


def _has(shapes: Mapping[str, tuple[int, ...]], key: str, shape: tuple[int, ...] | None = None) -> bool:
    return key in shapes and (shape is None or tuple(shapes[key]) == shape)


_DLA_UNUSED = (
    (r"^(base\.)?fc\.", "the ImageNet classifier of DLA-34 (not part of GKNet)"),
    (
        r"^(base\.)?level[34]\.project\.",
        "a projection the reference DLA computes and never uses (not built here)",
    ),
)

LAYOUTS: dict[str, Layout] = {
    "centernet-coco-dla34": Layout(
        "centernet-coco-dla34",
        "CenterNet's COCO DLA-34 detector (ctdet_coco_dla_2x)",
        ("dla34",),
        lambda s: (
            _has(s, "base.base_layer.0.weight")
            and _has(s, "dla_up.ida_0.proj_1.conv.conv_offset_mask.weight")
            and _has(s, "hm.0.weight")
            and not _has(s, "lm.0.weight")
        ),
        (
            *_DLA_UNUSED,
            (r"^(hm|wh|reg)\.", "CenterNet's detection heads (GKNet's heads start new)"),
        ),
    ),
    "imagenet-dla34": Layout(
        "imagenet-dla34",
        "the ImageNet DLA-34 classifier (dla34-ba72cf86)",
        ("dla34",),
        lambda s: (
            _has(s, "base_layer.0.weight", (16, 3, 7, 7))
            and _has(s, "level5.root.conv.weight")
            and _has(s, "fc.weight")
        ),
        _DLA_UNUSED,
    ),
    "torchvision-resnet18": Layout(
        "torchvision-resnet18",
        "torchvision's ImageNet ResNet-18",
        ("resnet18",),
        lambda s: (
            _has(s, "conv1.weight", (64, 3, 7, 7))
            and _has(s, "fc.weight", (1000, 512))
            and _has(s, "layer4.1.conv2.weight")
        ),
        ((r"^fc\.", "the ImageNet classifier (not part of GKNet)"),),
    ),
    "torchvision-resnet50": Layout(
        "torchvision-resnet50",
        "torchvision's ImageNet ResNet-50",
        ("resnet50",),
        lambda s: (
            _has(s, "conv1.weight", (64, 3, 7, 7))
            and _has(s, "fc.weight", (1000, 2048))
            and _has(s, "layer1.0.conv3.weight")
        ),
        ((r"^fc\.", "the ImageNet classifier (not part of GKNet)"),),
    ),
    "torchvision-vgg16-bn": Layout(
        "torchvision-vgg16-bn",
        "torchvision's ImageNet VGG-16 with batch norm (vgg16_bn)",
        ("vgg16",),
        lambda s: (
            _has(s, "features.0.weight", (64, 3, 3, 3))
            and _has(s, "features.1.running_var")
            and _has(s, "features.40.weight")
            and _has(s, "classifier.6.weight")
        ),
        ((r"^classifier\.", "the ImageNet classifier (not part of GKNet)"),),
    ),
    "torchvision-alexnet": Layout(
        "torchvision-alexnet",
        "torchvision's ImageNet AlexNet",
        ("alexnet",),
        lambda s: (
            _has(s, "features.0.weight", (64, 3, 11, 11))
            and _has(s, "features.10.weight")
            and _has(s, "classifier.6.weight")
        ),
        ((r"^classifier\.", "the ImageNet classifier (not part of GKNet)"),),
    ),
}


def _strip(key: str) -> str:
    return key[len("module.") :] if key.startswith("module.") else key


def detect_layout(state: Mapping[str, object]) -> str | None:
    """The name of the known layout ``state`` (a state dict) has, or None."""
    shapes = {_strip(str(k)): tuple(v.shape) for k, v in state.items() if isinstance(v, torch.Tensor)}
    hits = [name for name, lay in LAYOUTS.items() if lay.detect(shapes)]
    return hits[0] if len(hits) == 1 else None


#: the top-level modules of our networks -> the part of GKNet they are (for the report)
_PARTS = (
    (r"^(base|conv1|bn1|layer[1-4]|features)\.", "backbone"),
    (r"^(neck\.)?dla_up\.", "DLA-up"),
    (r"^(neck\.)?ida_up\.", "IDA-up"),
    (r"^(neck|deconv_layers)\.", "neck"),
    (r"^non_local\.", "non-local block"),
)


def model_part(key: str) -> str:
    """The part of GKNet a model tensor belongs to: backbone, DLA-up, IDA-up, neck, non-local
    block, or ``heads``."""
    for pattern, part in _PARTS:
        if re.search(pattern, key):
            return part
    return "heads"


#: the parts of GKNet each layout sets completely (the others start new)
_PROMISED = {"centernet-coco-dla34": ("backbone", "DLA-up", "IDA-up")}


def _target_key(layout: str, key: str, release: bool) -> str:
    """A file key (``module.`` stripped) -> our key, for a release-layout or a plain network."""
    if layout == "centernet-coco-dla34":
        if release:
            return key
        return re.sub(r"^(dla_up|ida_up)\.", r"neck.\1.", key)
    if layout == "imagenet-dla34":
        return "base." + key  # both DLA-34s hold the classifier's trunk as base
    return key if release else "base." + key  # torchvision's: the release's names are its own


@dataclass
class InitReport:
    """What an init by layout did: ``loaded`` / ``new`` (model tensors set / left at their
    initial values) and ``unused`` (file key -> why), with counts per part of GKNet."""

    path: str
    layout: str
    loaded: list[str] = field(default_factory=list)
    new: list[str] = field(default_factory=list)
    unused: dict[str, str] = field(default_factory=dict)

    def loaded_parts(self) -> dict[str, int]:
        return _count(self.loaded)

    def new_parts(self) -> dict[str, int]:
        return _count(self.new)

    def lines(self) -> list[str]:
        """The report, for people: what loaded into which part, what starts new, what was not used."""
        offsets = sum(1 for k in self.loaded if "conv_offset_mask" in k)
        loaded = ", ".join(f"{part} {n}" for part, n in self.loaded_parts().items())
        out = [
            f"init weights from {self.path} ({LAYOUTS[self.layout].title}, layout {self.layout}): "
            f"loaded {len(self.loaded)} tensors: {loaded}"
            + (f" (of them {offsets} DCN offset-branch tensors)" if offsets else "")
        ]
        out.append(
            "  starts new: " + (", ".join(f"{p} {n}" for p, n in self.new_parts().items()) or "nothing")
        )
        reasons: dict[str, int] = {}
        for why in self.unused.values():
            reasons[why] = reasons.get(why, 0) + 1
        out.append(
            "  file tensors not used: " + ("; ".join(f"{n} ({why})" for why, n in reasons.items()) or "none")
        )
        return out

    def __str__(self) -> str:
        return "\n".join(self.lines())


def _count(keys: list[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for k in keys:
        part = model_part(k)
        out[part] = out.get(part, 0) + 1
    return out


def init_from_layout(
    model: nn.Module, state: Mapping[str, object], layout: str, *, family: str, release: bool, path: str = ""
) -> InitReport:
    """Load ``state`` (a state dict of ``layout``) into ``model`` (of arch ``family``; ``release``:
    the release's module names, else a plain network); the model untouched when refused.

    Raises:
        InitLayoutError: the layout does not fit the family; a file tensor the layout promises
            has no counterpart of the same shape in the model (naming the first).
    """
    lay = LAYOUTS[layout]
    if family not in lay.families:
        raise InitLayoutError(
            f"{path}: {lay.title} (layout {layout}) fits {', '.join(lay.families)}, not a {family} network"
        )
    target = model.state_dict()
    rep = InitReport(path=path, layout=layout)
    new: dict[str, torch.Tensor] = {}
    for raw_key, value in state.items():
        key = _strip(str(raw_key))
        why = next((w for pattern, w in lay.unused if re.search(pattern, key)), None)
        if why is not None:
            rep.unused[key] = why
            continue
        if not isinstance(value, torch.Tensor):
            rep.unused[key] = f"not a tensor ({type(value).__name__})"
            continue
        ours = _target_key(layout, key, release)
        if ours not in target and not release and "conv_offset_mask" in key:
            rep.unused[key] = "DCN offset branch (the plain network's convolutions have none)"
            continue
        if ours not in target or tuple(target[ours].shape) != tuple(value.shape):
            have = "no such tensor" if ours not in target else f"shape {tuple(target[ours].shape)}"
            raise InitLayoutError(
                f"{path}: {key!r} {tuple(value.shape)} of layout {layout} has no place in the {family} network "
                f"({ours!r}: {have}); not a file of this layout, or another network: refusing a partial load"
            )
        new[ours] = value.to(dtype=target[ours].dtype)
    promised = _PROMISED.get(layout, ("backbone",))
    lacking = [k for k in target if k not in new and model_part(k) in promised]
    if lacking:
        raise InitLayoutError(
            f"{path}: {len(lacking)} {'/'.join(promised)} tensors of the {family} network are not in this "
            f"{lay.title} file (first: {lacking[0]!r}); refusing a partial load"
        )
    rep.loaded = sorted(new)
    rep.new = sorted(k for k in target if k not in new)
    model.load_state_dict(new, strict=False)
    return rep
