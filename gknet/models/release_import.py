"""The GKNet release's trained checkpoints as native gknet checkpoints (``gknet import-official``).

The release (ivalab/GraspKpNet) ships ``model_{dla34,resnet18,resnet50,vgg16,alexnet,hg52,hg104}_
{ajd,cornell}.pth``: ``{'epoch', 'state_dict'}`` (or a bare state dict), keys possibly prefixed
``module.``. :func:`import_release_checkpoint` reads one with ``torch.load(weights_only=True)`` (no
code is ever unpickled), accounts for every tensor, maps the orientation channels to CONVENTIONS.md's
classes and writes a gknet checkpoint carrying the release's test-time preprocessing.

Accounting (:func:`convert_release_state_dict`): every parameter and buffer of the architecture
(``running_mean``, ``num_batches_tracked``... included) must be set from the file with its exact
shape, and every tensor of the file must land on one, except the documented never-used ones of
:data:`gknet.models.loading.RELEASE_DROPPED_KEYS` (DLA-34's ``base.fc.*`` and
``base.level{3,4}.project.*``, reported as dropped). Anything else is refused
(:class:`ReleaseImportError` naming the first offending key) before anything is written.

Orientation channels -> classes (CONVENTIONS: class ``c`` is ``c pi / C - pi / 2``, clockwise-positive
in image coordinates, y down). Read in the release's ``gknet/utils/post_process.py`` (commit
95221f2):

* AJD, ``dbmctdet_post_process`` (lines 41-49): ``quant_ori = (5.0 * classes - 85.0) / 180 * pi``
  compared with ``cont_ori = arctan((rm_y - lm_y) / (rm_x - lm_x))`` in image pixels (y down), i.e.
  channel ``j`` is ``5 j - 85`` degrees clockwise-positive like ours; ``5 c - 90 = 5 j - 85`` gives
  ``c = (j + 1) mod 36`` (channel 35, +90 degrees, is our class 0, -90 = +90 mod 180).
* Cornell, ``dbmctdet_cornell_post_process`` (lines 98-108): ``quant_ori = (10.0 * (classes + 1) -
  90.0) / 180 * pi`` compared with ``cont_ori = arctan(-(rm_y - lm_y) / (rm_x - lm_x))``, the angle
  with y UP (counter-clockwise-positive; its vertical cases are also flipped: ``rm_y > lm_y`` gives
  ``-pi / 2``). Channel ``j`` is ``-(10 (j + 1) - 90) = 80 - 10 j`` degrees in our convention;
  ``10 c - 90 = 80 - 10 j`` gives ``c = 17 - j``.

The last convolution of every ``lm`` / ``rm`` head (each stack's, for the hourglasses) has its
output channels (weight and bias) permuted so that our channel ``c`` is the release's
``release_channel(c)``; nothing else changes. tests/test_import_official.py decodes maps peaked at
release channel ``j`` with :func:`gknet.decode.decode` and checks the angle against the release's
formula above.

Test-time preprocessing of the release (``gknet/detectors/base_detector.py`` ``pre_process``,
``scripts/test.py``, ``gknet/datasets/dataset/{jac_coco,cornell}.py``), stored in the checkpoint
(``preprocess``, format 1.2) and reproduced by :mod:`gknet.data` / :mod:`gknet.predict`:

* input 512 (AJD) / 256 (Cornell); ``cv2.warpAffine`` by CenterNet's ``get_affine_transform`` about
  the image centre ``(w / 2, h / 2)`` with scale = the longer side, ``INTER_LINEAR``, constant zero
  border on all three channels, no anti-aliasing prefilter. That matrix equals
  :func:`gkdata.geometry.letterbox_matrix` (``x' = s x + (S - s w) / 2``); what differs from gknet's
  own training transform is the prefilter (off) and the depth channel's border (0, not 255).
* channel order: the release reads its RG-D PNGs with ``cv2.imread`` (BGR order) in training
  (``datasets/sample/dbmctdet*.py``) and testing (``scripts/test.py``); the files hold depth in the
  blue channel (the MATLAB preparation treats channel 3 as depth), and every live script of the
  release builds the same array by writing depth into index 0 of a BGR frame
  (``scripts/static_grasp_kt.py`` ``pre_process``, ``ros/gknet_perception/script/detect.py``
  ``preprocess``, ``scripts/bin_picking_kt.py``; ``scripts/demo.py`` writes index 2 then reverses).
  So the network sees ``[D, G, R]``: index 0 depth, 1 green, 2 red (:data:`RELEASE_CHANNELS`).
* whitening ``(v / 255 - mean) / std`` index by index with the datasets' class constants (6 digits:
  AJD mean (0.711156, 0.709059, 0.197465), std (0.060364, 0.067899, 0.087001); Cornell mean
  (0.850092, 0.805317, 0.247344), std (0.104114, 0.113242, 0.089067); ``opts.py`` copies them). Their
  order reads as R, G, D (the paper's "RG-D" means; R > G as in real Cornell frames), i.e. they were
  computed in RGB order and are applied to the BGR-order array: the release whitens its depth with
  the red statistics and its red with the depth statistics. The network was trained that way, so
  the import keeps it (the same input tensor must give the same outputs).
* depth encoding: the release does not contain the script that wrote depth into its training PNGs;
  its live scripts use two encodings (millimetres cast to uint8 in the Kinect scripts, per-frame
  min-max to [0, 255], near dark, in ``scripts/demo.py``). The import uses the latter
  (:data:`RELEASE_DEPTH`: per-image min-max, no clipping, invalid pixels 0) unless a fixed range
  is given; see the README's section on the release.
* the fixed prediction height: 20.0 (AJD ``avg_h``), 23.33 (Cornell) input pixels.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "RELEASE_DATASETS",
    "RELEASE_CHANNELS",
    "RELEASE_DEPTH",
    "ReleaseImportError",
    "release_channel",
    "release_class",
    "release_angle",
    "read_release_state_dict",
    "convert_release_state_dict",
    "import_release_checkpoint",
]

#: The release's per-dataset test settings (``jac_coco.py`` / ``cornell.py``, ``opts.py``).
RELEASE_DATASETS: dict[str, dict[str, Any]] = {
    "ajd": {
        "num_classes": 36,
        "input_size": 512,
        "height": 20.0,
        "preset": "ajd",
        "mean": [0.711156, 0.709059, 0.197465],
        "std": [0.060364, 0.067899, 0.087001],
    },
    "cornell": {
        "num_classes": 18,
        "input_size": 256,
        "height": 23.33,
        "preset": "cornell",
        "mean": [0.850092, 0.805317, 0.247344],
        "std": [0.104114, 0.113242, 0.089067],
    },
}

#: What the release's network sees at input indices 0, 1, 2.
RELEASE_CHANNELS = "DGR"

#: Depth -> 8 bits for imported checkpoints: per-image min-max (``scripts/demo.py``), invalid 0.
RELEASE_DEPTH: dict[str, Any] = {"fixed_range": None, "clip": 0.0, "fill": 0}

_LAST_CONV = re.compile(r"(lm|rm)\.(2|\d+\.1)\.(weight|bias)")


class ReleaseImportError(ValueError):
    """A release checkpoint that cannot be imported (unreadable, or its tensors do not account for
    the architecture exactly); the message names the file and the first offending key."""


def _check_dataset(dataset: str) -> dict[str, Any]:
    if dataset not in RELEASE_DATASETS:
        raise ValueError(f"dataset must be one of {', '.join(RELEASE_DATASETS)}, got {dataset!r}")
    return RELEASE_DATASETS[dataset]


def release_class(dataset: str, channel: int) -> int:
    """Our class (CONVENTIONS) of the release's orientation channel ``channel``: AJD
    ``(j + 1) mod 36``, Cornell ``17 - j`` (module docstring)."""
    n = _check_dataset(dataset)["num_classes"]
    if not 0 <= channel < n:
        raise ValueError(f"channel must be 0-{n - 1}, got {channel}")
    return (channel + 1) % n if dataset == "ajd" else n - 1 - channel


def release_channel(dataset: str, cls: int) -> int:
    """The release's channel of our class ``cls`` (inverse of :func:`release_class`)."""
    n = _check_dataset(dataset)["num_classes"]
    if not 0 <= cls < n:
        raise ValueError(f"class must be 0-{n - 1}, got {cls}")
    return (cls - 1) % n if dataset == "ajd" else n - 1 - cls


def release_angle(dataset: str, channel: int) -> float:
    """The angle (radians, CONVENTIONS: clockwise-positive, folded to [-pi/2, pi/2)) that the
    release's post-processing gives channel ``channel``: AJD ``5 j - 85`` degrees; Cornell
    ``10 (j + 1) - 90`` degrees counter-clockwise, i.e. its negative here."""
    _check_dataset(dataset)
    deg = 5.0 * channel - 85.0 if dataset == "ajd" else -(10.0 * (channel + 1) - 90.0)
    a = math.radians(deg)
    return (a + math.pi / 2) % math.pi - math.pi / 2


def read_release_state_dict(path: str | os.PathLike[str]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The state dict of a release ``.pth`` (``{'epoch', 'state_dict'}`` or bare) and its other
    entries (``epoch``...), read with ``torch.load(weights_only=True)``.

    Raises:
        ReleaseImportError: not a file, not a torch weights file that loads without running code,
            or not a dict of tensors.
    """
    p = Path(path)
    if not p.is_file():
        link = f" (a link to {os.readlink(p)})" if p.is_symlink() else ""
        raise ReleaseImportError(
            f"{p}: no such file{link}"
            if not p.exists()
            else f"{p}: is a folder{link}, not a release checkpoint"
            if p.is_dir()
            else f"{p}: is a device, FIFO or socket{link}, not a release checkpoint; not read"
        )
    try:
        # torch's own warnings (TypedStorage deprecated, quantized tensors deprecated) are no
        # concern of the user's: a quantized or odd tensor is refused below in one line of ours
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            raw = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # random bytes, a torn file, a pickle with code (weights_only refuses it)
        raise ReleaseImportError(
            f"{p}: not a torch weights file that loads without running code "
            f"({type(exc).__name__}); not a release checkpoint"
        ) from None
    if not isinstance(raw, Mapping):
        raise ReleaseImportError(
            f"{p}: expected a state dict or {{'epoch', 'state_dict'}}, got {type(raw).__name__}"
        )
    if isinstance(raw.get("state_dict"), Mapping):
        state, extra = raw["state_dict"], {k: v for k, v in raw.items() if k != "state_dict"}
    else:
        state, extra = raw, {}
    out: dict[str, torch.Tensor] = {}
    for k, v in state.items():
        if not isinstance(v, torch.Tensor):
            raise ReleaseImportError(
                f"{p}: entry {k!r} is not a tensor ({type(v).__name__}); not a release state dict"
            )
        out[str(k)] = v
    if not out:
        raise ReleaseImportError(f"{p}: holds no tensors")
    return out, extra


def _expected_state(arch: str, num_classes: int) -> dict[str, torch.Tensor]:
    """The architecture's state dict (shapes and dtypes only: built on the meta device)."""
    from gknet.models.registry import build_model

    with torch.device("meta"):
        model = build_model(arch, num_classes)
    return model.state_dict()


def _check_tensor_kind(key: str, value: torch.Tensor, want: torch.Tensor, source: str) -> None:
    """Refuse a tensor whose storage or number kind cannot stand for ``want``: a sparse (or any
    non-dense) layout, a quantized tensor, a complex one (a cast would drop the imaginary part), or
    a non-floating tensor where the network holds floating-point weights (and a floating one where
    it holds integers, e.g. ``num_batches_tracked``). The release's files hold dense float32
    weights and int64 counters, which pass."""
    kind = None
    if value.layout != torch.strided:
        kind = f"layout {str(value.layout).removeprefix('torch.')}"
    elif value.is_quantized:
        kind = f"quantized dtype {str(value.dtype).removeprefix('torch.')}"
    elif value.is_complex():
        kind = f"complex dtype {str(value.dtype).removeprefix('torch.')}"
    elif want.is_floating_point() != value.is_floating_point() or value.dtype == torch.bool:
        kind = f"dtype {str(value.dtype).removeprefix('torch.')}"
    if kind is not None:
        need = "floating-point" if want.is_floating_point() else "integer"
        raise ReleaseImportError(
            f"{source}: tensor {key!r} has {kind}; the network needs a dense {need} tensor "
            f"({str(want.dtype).removeprefix('torch.')}) there"
        )


def convert_release_state_dict(
    arch: str, dataset: str, state: Mapping[str, torch.Tensor], *, source: str = "checkpoint"
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """A release state dict -> ``(ours, report)``: every tensor accounted for, the ``lm`` / ``rm``
    last convolutions' output channels permuted to our classes.

    ``report``: ``{"tensors", "dropped": {key: why}, "permuted": [our keys]}``.

    Raises:
        ReleaseImportError: a tensor of the file that maps to no tensor of the architecture (and is
            not a documented never-used one), one of the wrong shape, a sparse, quantized or
            complex one, an integer one where the network holds floats (or the reverse), a
            non-finite one, or a parameter / buffer of the architecture the file leaves unset; the first such key is named
            (the file's keys in its order, then the architecture's).
    """
    from gknet.models.loading import RELEASE_DROPPED_KEYS, RELEASE_KEY_MAPS

    if arch not in RELEASE_KEY_MAPS:
        raise ValueError(f"the release has no architecture {arch!r}; it has {', '.join(RELEASE_KEY_MAPS)}")
    spec = _check_dataset(dataset)
    n = int(spec["num_classes"])
    expected = _expected_state(arch, n)
    key_of = RELEASE_KEY_MAPS[arch]
    ours: dict[str, torch.Tensor] = {}
    origin: dict[str, str] = {}
    dropped: dict[str, str] = {}
    for key, value in state.items():
        name = key_of(key)
        if name is None:
            bare = key.removeprefix("module.")
            dropped[key] = next(
                why for pattern, why in RELEASE_DROPPED_KEYS[arch] if re.search(pattern, bare)
            )
            continue
        if name not in expected:
            raise ReleaseImportError(
                f"{source}: tensor {key!r} has no counterpart in {arch} (an unknown extra tensor: "
                f"not a {dataset} {arch} release checkpoint?)"
            )
        if name in ours:
            raise ReleaseImportError(f"{source}: tensors {origin[name]!r} and {key!r} both map to {name!r}")
        want = expected[name]
        _check_tensor_kind(key, value, want, source)
        if tuple(value.shape) != tuple(want.shape):
            raise ReleaseImportError(
                f"{source}: tensor {key!r} has shape {tuple(value.shape)}, {arch} ({dataset}, "
                f"{n} classes) needs {tuple(want.shape)}"
            )
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ReleaseImportError(f"{source}: tensor {key!r} holds NaN or infinite values")
        ours[name] = value.detach().to(dtype=want.dtype).clone()
        origin[name] = key
    for name in expected:
        if name not in ours:
            raise ReleaseImportError(
                f"{source}: {arch} tensor {name!r} is not in the file ({len(ours)} of "
                f"{len(expected)} set); refusing a partial import"
            )
    perm = torch.tensor([release_channel(dataset, c) for c in range(n)])
    permuted = sorted(k for k in ours if _LAST_CONV.fullmatch(k) and ours[k].shape[0] == n)
    for k in permuted:
        ours[k] = ours[k].index_select(0, perm).contiguous()
    return ours, {"tensors": len(ours), "dropped": dropped, "permuted": permuted}


def _release_preprocess(depth_range: tuple[float, float] | None) -> dict[str, Any]:
    """The checkpoint's ``preprocess`` for the release's input pipeline (:data:`RELEASE_DEPTH`, or
    a fixed ``(near, far)`` depth range in metres)."""
    depth = dict(RELEASE_DEPTH)
    if depth_range is not None:
        near, far = (float(x) for x in depth_range)
        if not (math.isfinite(near) and math.isfinite(far) and near < far):
            raise ValueError(f"depth range must be near < far metres, got {depth_range}")
        depth["fixed_range"] = [near, far]
    return {
        "channels": RELEASE_CHANNELS,
        "antialias": False,
        "depth_border": 0,
        "depth": depth,
        "letterbox": "centre, scale = longer side, INTER_LINEAR, zero border (release base_detector)",
    }


def _release_payload(
    ours: dict[str, Any],
    rep: dict[str, Any],
    arch: str,
    dataset: str,
    spec: dict[str, Any],
    path: str | os.PathLike[str],
    epoch: int | None,
    norm: dict[str, list[float]],
    preprocess: dict[str, Any],
) -> dict[str, Any]:
    """The gknet checkpoint of a converted release state dict (:mod:`gknet.checkpoint`)."""
    n = int(spec["num_classes"])
    return {
        "model": ours,
        "arch": {"arch": arch, "num_classes": n, "width": None, "non_local": True},
        "config": {
            "arch": arch,
            "preset": spec["preset"],
            "num_classes": n,
            "input_size": spec["input_size"],
            "imported_from": str(path),
        },
        "normalization": norm,
        "input_size": int(spec["input_size"]),
        "num_classes": n,
        "stride": 4,
        "preset": spec["preset"],
        "height": float(spec["height"]),
        "epoch": epoch if epoch is not None else 0,
        "step": 0,
        "preprocess": preprocess,
        "origin": {
            "release": "ivalab/GraspKpNet",
            "file": os.path.basename(os.fspath(path)),
            "arch": arch,
            "dataset": dataset,
            "epoch": epoch,
            "dropped": sorted(rep["dropped"]),
        },
    }


def import_release_checkpoint(
    path: str | os.PathLike[str],
    *,
    arch: str,
    dataset: str,
    out: str | os.PathLike[str],
    depth_range: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """Read a release ``.pth``, convert it (:func:`convert_release_state_dict`) and write a gknet
    checkpoint to ``out`` (atomically; nothing is written when anything is refused).

    ``depth_range``: ``(near, far)`` metres for a fixed depth scaling instead of the per-image
    min-max of :data:`RELEASE_DEPTH`.

    Returns the report: ``{"input", "output", "arch", "dataset", "epoch", "tensors", "dropped",
    "permuted", "class_map", "input_size", "height", "normalization", "preprocess"}``.
    """
    from gknet.checkpoint import save_checkpoint

    spec = _check_dataset(dataset)
    state, extra = read_release_state_dict(path)
    ours, rep = convert_release_state_dict(arch, dataset, state, source=str(path))
    preprocess = _release_preprocess(depth_range)
    epoch = extra.get("epoch")
    epoch = int(epoch) if isinstance(epoch, int) and not isinstance(epoch, bool) else None
    n = int(spec["num_classes"])
    norm = {"mean": list(spec["mean"]), "std": list(spec["std"])}
    payload = _release_payload(ours, rep, arch, dataset, spec, path, epoch, norm, preprocess)
    save_checkpoint(out, payload)
    return {
        "input": str(path),
        "output": str(out),
        "arch": arch,
        "dataset": dataset,
        "epoch": epoch,
        "tensors": rep["tensors"],
        "dropped": rep["dropped"],
        "permuted": rep["permuted"],
        "class_map": [release_class(dataset, j) for j in range(n)],
        "input_size": int(spec["input_size"]),
        "height": float(spec["height"]),
        "normalization": norm,
        "preprocess": preprocess,
    }
