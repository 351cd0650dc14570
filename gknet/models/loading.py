"""Weights from local files: the key maps of CenterNet / GKNet / ImageNet checkpoints into our
networks, :func:`load_init_weights` (never downloads, never a silent partial load: every tensor
is accounted for in a :class:`LoadReport`), and the release's key map per architecture.

The release's architectures (:data:`gknet.models.registry.RELEASE_ARCHS`) have the release's
module names, so a release state dict maps onto them key for key: :data:`RELEASE_KEY_MAPS` holds,
per architecture, the pure function release key -> our key (or None: a tensor the release stores
and we do not build). Only DLA-34 drops any: ``base.fc.*`` (the ImageNet classifier the release's
DLA keeps after loading its ImageNet weights; never used by its forward) and
``base.level3.project.*`` / ``base.level4.project.*`` (the projections of the outer level-2 trees,
whose output the release computes and discards). The others map ``module.`` away and nothing else.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn as nn

__all__ = [
    "KEY_MAPS",
    "LoadReport",
    "PartialInitError",
    "load_init_weights",
    "RELEASE_KEY_MAPS",
    "RELEASE_DROPPED_KEYS",
    "map_release_state_dict",
]

#: Key maps: ordered (regex, replacement) pairs applied to each checkpoint key with re.sub.
KEY_MAPS: dict[str, tuple[tuple[str, str], ...]] = {
    # nn.DataParallel / DDP prefix only
    "none": ((r"^module\.", ""),),
    # CenterNet DLASeg (ctdet_coco_dla_2x.pth) and GKNet's DLASeg_nonlocal checkpoints
    "gknet": (
        (r"^module\.", ""),
        (r"^(dla_up|ida_up)\.", r"neck.\1."),
        (r"^non_local\.(g|phi)\.0\.", r"non_local.\1."),
        (r"^non_local\.W_z\.0\.", "non_local.out."),
        (r"^non_local\.W_z\.1\.", "non_local.out_bn."),
        (r"^(lm_tag|rm_tag|lm_reg|rm_reg|ct_reg|lm|rm|ct)\.", r"heads.\1."),
    ),
    # an ImageNet classifier's state dict (DLA, ResNet, VGG, AlexNet with our padding): into base
    "imagenet": ((r"^module\.", ""), (r"^", "base.")),
    # the release's own checkpoints (and CenterNet's DLASeg) into the release-layout networks
    "release": ((r"^module\.", ""),),
}
KEY_MAPS["centernet"] = KEY_MAPS["gknet"]


@dataclass
class LoadReport:
    """What :func:`load_init_weights` did. ``loaded``: model keys filled from the file;
    ``skipped``: checkpoint key -> why it was not used; ``missing``: model keys left at init."""

    path: str
    loaded: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)

    def summary(self) -> str:
        return (
            f"{self.path}: loaded {len(self.loaded)} tensors, skipped {len(self.skipped)}, "
            f"{len(self.missing)} model tensors left at their initial values"
        )

    def __str__(self) -> str:
        return self.summary()


class PartialInitError(ValueError):
    """An init file that would leave model tensors at their initial values or not use some of its
    own tensors, when a complete init was asked for; ``report`` says which."""

    def __init__(self, message: str, report: LoadReport):
        super().__init__(message)
        self.report = report


def _state_dict_of(obj: object, path: str) -> Mapping[str, object]:
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model", "model_state_dict"):
            inner = obj.get(key)
            if isinstance(inner, Mapping):
                return inner
        return obj
    raise ValueError(
        f"{path}: expected a state dict (or a dict holding 'state_dict'), got {type(obj).__name__}"
    )


#: Why a checkpoint key has no counterpart here, by pattern (for the report).
_KNOWN_ABSENT = (
    (r"conv_offset_mask\.", "deformable-conv offset branch (plain 3x3 convs here)"),
    (r"^base\.level[34]\.project\.", "projection never used by the reference DLA (not built here)"),
    (r"^(base\.)?fc\.", "ImageNet classifier (not part of GKNet)"),
)


def load_init_weights(
    model: nn.Module,
    path: str | Path,
    *,
    key_map: str | Sequence[tuple[str, str]] | None = None,
    class_shift: int = 0,
    partial: bool = True,
) -> LoadReport:
    """Initialise ``model`` from a local checkpoint, tensor by tensor; never downloads.

    The file is read with ``torch.load(weights_only=True)``; a dict holding ``state_dict`` (CenterNet
    / GKNet) or ``model`` is unwrapped. Each key goes through ``key_map`` (a name in
    :data:`KEY_MAPS` or (regex, replacement) pairs, applied in order); a tensor is copied only when
    the mapped key exists in the model (parameters and buffers) with the same shape. Everything
    else is reported, not raised: a class-count change (18 vs 36 channels), the DCN offset branch,
    CenterNet's ``hm`` / ``wh`` / ``reg`` heads, the ImageNet ``fc``.

    ``partial=False``: refuse (:class:`PartialInitError`, the model untouched) unless every model
    tensor is set and every file tensor used; ``gknet train --init`` asks for that unless
    ``--init-partial`` is given.

    ``class_shift``: output channel c of the ``lm`` / ``rm`` heads takes the file's channel
    ``(c - class_shift) mod C``. GKNet's released checkpoints need ``class_shift=1``: their decoder
    reads channel j as the angle ``180 (j + 1) / C - 90`` degrees (Cornell ``10 (j + 1) - 90``, AJD
    ``5 j - 85``), ours reads class c as ``180 c / C - 90`` (CONVENTIONS).

    Raises:
        ValueError: ``path`` is a URL, or the file does not hold a state dict.
        FileNotFoundError: no such file.
    """
    p = str(path)
    _check_local(p)
    if isinstance(key_map, str) and key_map not in KEY_MAPS:
        raise ValueError(f"unknown key map {key_map!r}; choose one of {', '.join(KEY_MAPS)}")
    ckpt = read_weights(p)
    if key_map is None:
        from gknet.models.gknet import GKNet

        key_map = "gknet" if isinstance(model, GKNet) else "release"
    rules = KEY_MAPS[key_map] if isinstance(key_map, str) else tuple(key_map)
    new, report = _match(ckpt, model.state_dict(), rules, class_shift, p)
    if not partial and (report.missing or report.skipped):
        _refuse_partial(report, p)
    model.load_state_dict(new, strict=False)
    return report


def _check_local(path: str) -> None:
    if re.match(r"^[a-z][a-z0-9+.-]*://", path, re.IGNORECASE):
        raise ValueError(f"load_init_weights reads local files only (no downloads): {path}")
    if not Path(path).is_file():
        what = (
            "a folder" if Path(path).is_dir() else "a device, FIFO or socket" if Path(path).exists() else None
        )
        raise FileNotFoundError(
            f"no checkpoint file at {path}" if what is None else f"{path}: is {what}, not a checkpoint file"
        )


def read_weights(path: str) -> Mapping[str, object]:
    """The state dict of a local weights file (``torch.load(weights_only=True)``; a dict holding
    ``state_dict`` or ``model`` unwrapped), every floating tensor checked finite.

    Raises:
        ValueError: ``path`` is a URL, the file is not a torch weights file that loads without
            running code, holds no state dict, or a tensor holds NaN / inf.
        FileNotFoundError: no such file.
    """
    _check_local(path)
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a random file, a torn file, a pickle with code (weights_only refuses it)
        raise ValueError(
            f"{path}: not a torch weights file that loads without running code ({type(exc).__name__})"
        ) from None
    ckpt = _state_dict_of(raw, path)
    for key, value in ckpt.items():
        if (
            isinstance(value, torch.Tensor)
            and value.is_floating_point()
            and not bool(torch.isfinite(value).all())
        ):
            raise ValueError(
                f"{path}: tensor {key!r} holds NaN or infinite values; refusing to start from it"
            )
    return ckpt


def _match(
    ckpt: Mapping[str, object],
    target: Mapping[str, torch.Tensor],
    rules: Sequence[tuple[str, str]],
    class_shift: int,
    path: str,
) -> tuple[dict[str, torch.Tensor], LoadReport]:
    """The tensors of ``ckpt`` that land in ``target`` (keys mapped by ``rules``, same shape, the
    first file key for each model key), cast to the model's dtypes, and the report."""
    report = LoadReport(path=path)
    new: dict[str, torch.Tensor] = {}
    source: dict[str, str] = {}
    for key, value in ckpt.items():
        name = str(key)
        for pattern, repl in rules:
            name = re.sub(pattern, repl, name)
        if not isinstance(value, torch.Tensor):
            report.skipped[str(key)] = f"not a tensor ({type(value).__name__})"
        elif name not in target:
            why = next((w for pat, w in _KNOWN_ABSENT if re.search(pat, name)), None)
            report.skipped[str(key)] = f"no model tensor named {name!r}" + (f": {why}" if why else "")
        elif tuple(value.shape) != tuple(target[name].shape):
            report.skipped[str(key)] = (
                f"shape {tuple(value.shape)} in the file, {tuple(target[name].shape)} in the model ({name})"
            )
        elif name in new:
            report.skipped[str(key)] = f"maps to {name!r}, already loaded from {source[name]!r}"
        else:
            if class_shift and re.fullmatch(r"(heads\.)?(lm|rm)\.(2|\d+\.1)\.(weight|bias)", name):
                value = torch.roll(value, shifts=int(class_shift), dims=0)
            new[name] = value.to(dtype=target[name].dtype)
            source[name] = str(key)
    report.loaded = sorted(new)
    report.missing = sorted(k for k in target if k not in new)
    return new, report


def _refuse_partial(report: LoadReport, path: str) -> None:
    first = (
        f"model tensor {report.missing[0]!r} is not in the file"
        if report.missing
        else f"file tensor {next(iter(report.skipped))!r} is not used ({next(iter(report.skipped.values()))})"
    )
    raise PartialInitError(
        f"{path}: a partial init ({len(report.missing)} model tensors left at their initial values, "
        f"{len(report.skipped)} file tensors not used; first: {first}); pass --init-partial "
        "to accept it, or import a release checkpoint with gknet import-official",
        report,
    )


#: Release tensors with no counterpart here, per architecture: (regex, why).
RELEASE_DROPPED_KEYS: dict[str, tuple[tuple[str, str], ...]] = {
    "dla34": (
        (r"^base\.fc\.", "the ImageNet classifier of the release's DLA (never used by its forward)"),
        (
            r"^base\.level[34]\.project\.",
            "projection the release's DLA computes and never uses (not built here)",
        ),
    ),
    "resnet18": (),
    "resnet50": (),
    "vgg16": (),
    "alexnet": (),
    "hg52": (),
    "hg104": (),
}


def _release_map(arch: str) -> Callable[[str], str | None]:
    dropped = RELEASE_DROPPED_KEYS[arch]

    def release_key(key: str) -> str | None:
        """Release state-dict key -> ours (None: not built here)."""
        name = key[len("module.") :] if key.startswith("module.") else key
        return None if any(re.search(pattern, name) for pattern, _ in dropped) else name

    release_key.__name__ = f"release_key_{arch}"
    return release_key


#: Per release architecture: release key (``module.`` prefix allowed) -> our key, or None.
RELEASE_KEY_MAPS: dict[str, Callable[[str], str | None]] = {
    arch: _release_map(arch) for arch in RELEASE_DROPPED_KEYS
}


def map_release_state_dict(
    arch: str, state: Mapping[str, torch.Tensor]
) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """A release state dict in our keys: ``(mapped, dropped)`` with ``dropped`` release key ->
    why it has no counterpart. Raises ValueError for an arch the release does not have."""
    if arch not in RELEASE_KEY_MAPS:
        raise ValueError(f"the release has no architecture {arch!r}; it has {', '.join(RELEASE_KEY_MAPS)}")
    fn = RELEASE_KEY_MAPS[arch]
    mapped: dict[str, torch.Tensor] = {}
    dropped: dict[str, str] = {}
    for key, value in state.items():
        name = fn(str(key))
        if name is None:
            dropped[str(key)] = next(
                why
                for pattern, why in RELEASE_DROPPED_KEYS[arch]
                if re.search(pattern, str(key).removeprefix("module."))
            )
        else:
            mapped[name] = value
    return mapped, dropped
