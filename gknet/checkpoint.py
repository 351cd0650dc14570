"""GKNet checkpoints: one file per save, written atomically, loadable with ``weights_only=True``.

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts (nothing pickled that
``torch.load(weights_only=True)`` refuses)::

    format            "gknet-checkpoint"
    format_version    "MAJOR.MINOR"; a reader refuses a newer MAJOR
    model             the model's state_dict
    arch              {"arch", "num_classes", "width", "head_conv", "non_local", "ct_offset"}: build_model's arguments
                      (format 1.1: the names of ``gknet.models.ARCHS``; in 1.0, ``dla34``, ``resnet18``,
                      ``resnet50``, ``vgg16`` and ``alexnet`` named the plain networks, today's
                      ``dla34-plain`` ...: :func:`load_checkpoint` reads a 1.0 file with today's names)
    config            the resolved training configuration (JSON-able dict)
    normalization     {"mean": [3], "std": [3]}: RG-D whitening computed on the training split
    input_size, num_classes, stride, preset, height   what evaluation and prediction need
    input_height      (optional) the mean h in network-input pixels, the jaw size predictions get
                      (:func:`gknet.predict.input_height`; ``height`` is in the store's pixels)
    epoch, step       epochs finished, optimizer steps taken
    optimizer, scheduler   their state_dicts (absent in a weights-only export)
    rng               {"torch": ByteTensor, "cuda": [ByteTensor...]}: the global RNG states
    metrics           the last epoch's metrics; best: {"metric", "value", "epoch"}
    preprocess        (format 1.2, optional) how the input is built when it is not gknet's own:
                      {"channels": "RGD" | "DGR" (what input indices 0, 1, 2 hold), "antialias": bool,
                      "depth_border": 0-255 (the depth channel's letterbox padding),
                      "depth": {"fixed_range", "clip", "fill"} (gkdata.rgd.DepthOptions)};
                      absent: gknet's (RGD, anti-aliased, padding 255, per-image robust depth range)
    origin            (format 1.2, optional) where imported weights came from (``gknet import-official``)

Written to ``PATH.tmp`` in the same folder, fsync'd, then renamed over ``PATH`` (and the folder
fsync'd): a crash leaves the previous checkpoint or the new one, never a torn file.
"""

from __future__ import annotations

import math
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "save_checkpoint",
    "load_checkpoint",
    "upgrade_checkpoint",
]

CHECKPOINT_FORMAT = "gknet-checkpoint"
#: 1.1: arch names are those of gknet.models (``dla34`` is the deformable network; 1.0's ``dla34`` is
#: ``dla34-plain``, see :func:`upgrade_checkpoint`).
#: 1.2: optional ``preprocess`` and ``origin`` (imported release checkpoints); 1.0 / 1.1 files read unchanged.
CHECKPOINT_VERSION = "1.2"


class CheckpointError(Exception):
    """A checkpoint that cannot be read or used (missing, torn, foreign, or from a newer gknet);
    ``kind`` says which: ``"unreadable"`` (the default), ``"not_a_file"`` (a device, a folder),
    ``"write"`` (:func:`save_checkpoint` could not write it: a full disk, a size limit)."""

    kind = "unreadable"

    def __init__(self, message: str, *, kind: str | None = None) -> None:
        super().__init__(message)
        if kind is not None:
            self.kind = kind


def save_checkpoint(path: str | os.PathLike[str], payload: dict[str, Any]) -> Path:
    """Write ``payload`` (with format and version added) atomically to ``path``
    (:func:`gkdata.outputs.atomic_path`: ``PATH.tmp``, fsync, rename, folder fsync).

    Raises:
        CheckpointError: kind ``"write"``, naming ``path`` and the OS's reason, when the file cannot
            be written (a full disk, a file size limit, a read-only folder); nothing is left
            half-written (the previous ``path``, if any, is untouched, the temporary file removed).
    """
    from gkdata.outputs import atomic_path

    path = Path(path)
    data = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, **payload}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                torch.save(data, f)
    except OSError as exc:
        raise CheckpointError(
            f"{path}: cannot write the checkpoint ({_os_reason(exc)})", kind="write"
        ) from None
    except (
        RuntimeError
    ) as exc:  # torch's zip writer: "[enforce fail at inline_container.cc] ... file write failed"
        cause = exc.__context__ if isinstance(exc.__context__, OSError) else None
        reason = (
            _os_reason(cause) if cause is not None else "the write failed: " + str(exc).splitlines()[0][:160]
        )
        raise CheckpointError(f"{path}: cannot write the checkpoint ({reason})", kind="write") from None
    return path


def _os_reason(exc: OSError) -> str:
    """The OS's words for ``exc`` (``No space left on device``), without the file name it may carry."""
    return exc.strerror or str(exc) or type(exc).__name__


#: how a file torch.load reads begins: a zip archive (torch.save since 1.6) or a pickle (protocol 2+)
_ZIP_MAGIC, _PICKLE_MAGIC = b"PK\x03\x04", b"\x80"


def _check_is_torch_file(path: Path) -> None:
    """Refuse, naming what it really is, a ``path`` that is no torch file: absent, a broken link,
    a folder, a device / FIFO / socket (``/dev/zero``), or a regular file that begins neither as a
    zip archive nor as a pickle (a zero-filled file, an image, text)."""
    link = f" (a link to {os.readlink(path)})" if path.is_symlink() else ""
    if not path.exists():
        raise CheckpointError(
            f"{path}: is a link to {os.readlink(path)}, which does not exist"
            if link
            else f"{path}: no such checkpoint file",
            kind="not_a_file",
        )
    if path.is_dir():
        raise CheckpointError(f"{path}: is a folder{link}, not a checkpoint file", kind="not_a_file")
    if not path.is_file():
        raise CheckpointError(
            f"{path}: is a device, FIFO or socket{link}, not a checkpoint file; not read", kind="not_a_file"
        )
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read the checkpoint ({exc.strerror or exc})") from None
    if not (head.startswith(_ZIP_MAGIC) or head.startswith(_PICKLE_MAGIC)):
        shown = " ".join(f"{b:02x}" for b in head) or "nothing (an empty file)"
        raise CheckpointError(
            f"{path}: not a torch checkpoint (a zip archive or a pickle); its first bytes are {shown}"
            + (" (zero-filled?)" if head and not head.strip(b"\0") else "")
        )


def _first_sentence(text: str, limit: int = 200) -> str:
    """The first line's first sentence of a library's message, at most ``limit`` characters, cut
    at a word (torch's messages run on for lines, and a cut mid-word reads as a typo)."""
    line = (text.strip().splitlines() or [""])[0]
    end = line.find(". ")
    line = line if end < 0 else line[: end + 1]
    if len(line) > limit:
        line = line[:limit].rsplit(" ", 1)[0] + " ..."
    return line


def _torchscript_archive(path: Path) -> bool:
    """Whether ``path`` is a TorchScript archive (a zip holding ``constants.pkl``), which
    ``torch.load(weights_only=True)`` refuses: its code would have to run to load it."""
    try:
        with zipfile.ZipFile(path) as z:
            return any(Path(n).name == "constants.pkl" for n in z.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def load_checkpoint(
    path: str | os.PathLike[str], *, map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Read a checkpoint with ``torch.load(weights_only=True)`` and check its format and version.

    Raises:
        CheckpointError: missing or unreadable file, not a gknet checkpoint, or a newer major
            format version than this gknet reads.
    """
    path = Path(path)
    _check_is_torch_file(path)
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torn file, pickle refused by weights_only, not a torch file
        if isinstance(exc, pickle.UnpicklingError) or _torchscript_archive(path):
            # torch's message advises weights_only=False, i.e. running the file's code: never do that
            raise CheckpointError(
                f"{path}: not a torch weights file that loads without running code "
                f"({type(exc).__name__}); not a gknet checkpoint"
            ) from None
        raise CheckpointError(
            f"{path}: cannot read the checkpoint ({type(exc).__name__}: {_first_sentence(str(exc))})"
        ) from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a gknet checkpoint (no format {CHECKPOINT_FORMAT!r})")
    version = str(data.get("format_version", ""))
    try:
        major = int(version.split(".")[0])
    except ValueError:
        raise CheckpointError(f"{path}: bad format_version {version!r}") from None
    if major > int(CHECKPOINT_VERSION.split(".")[0]):
        raise CheckpointError(
            f"{path}: checkpoint format {version} is newer than this gknet reads ({CHECKPOINT_VERSION}); "
            "upgrade gknet to use it"
        )
    for k in ("model", "arch", "normalization", "input_size", "num_classes"):
        if k not in data:
            raise CheckpointError(f"{path}: checkpoint lacks {k!r}")
    check_fields(data, path)
    return upgrade_checkpoint(data)


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_fields(data: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """Refuse (CheckpointError naming the field and value) a checkpoint whose settings cannot be
    right: class counts that disagree, an input size that is no positive multiple of 32, a
    normalisation that is not 3 finite means and 3 positive stds, a non-finite height, or weights
    holding NaN / inf."""
    arch = data["arch"]
    if not isinstance(arch, dict) or not isinstance(arch.get("arch"), str):
        raise CheckpointError(f"{path}: 'arch' must name the architecture, got {str(arch)[:80]!r}")
    n = data["num_classes"]
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= 360:
        raise CheckpointError(f"{path}: num_classes must be a whole number 1-360, got {n!r}")
    if arch.get("num_classes", n) != n:
        raise CheckpointError(
            f"{path}: num_classes {n} disagrees with the architecture's {arch.get('num_classes')!r}"
        )
    size = data["input_size"]
    if not isinstance(size, int) or isinstance(size, bool) or not 32 <= size <= 4096 or size % 32:
        raise CheckpointError(f"{path}: input_size must be a multiple of 32 from 32 to 4096, got {size!r}")
    norm = data["normalization"]
    mean, std = (norm.get("mean"), norm.get("std")) if isinstance(norm, dict) else (None, None)
    if not (
        isinstance(mean, (list, tuple))
        and isinstance(std, (list, tuple))
        and len(mean) == 3 == len(std)
        and all(_finite(v) for v in (*mean, *std))
        and all(v > 0 for v in std)
    ):
        raise CheckpointError(
            f"{path}: normalization must be 3 finite means and 3 positive stds, got {str(norm)[:120]}"
        )
    if (
        "height" in data
        and data["height"] is not None
        and not (_finite(data["height"]) and data["height"] > 0)
    ):
        raise CheckpointError(
            f"{path}: height (the evaluation's fixed grasp height) must be a finite number > 0, "
            f"got {data['height']!r}"
        )
    pre = data.get("preprocess")
    if pre is not None:
        from gknet.data import transform_options

        try:
            transform_options(pre)
        except (TypeError, ValueError, KeyError) as exc:
            raise CheckpointError(f"{path}: preprocess {str(pre)[:120]} is not usable: {exc}") from None
    model = data["model"]
    if not isinstance(model, dict):
        raise CheckpointError(f"{path}: 'model' must be a state dict, got {type(model).__name__}")
    for k, v in model.items():
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"{path}: weight {k!r} is not a tensor ({type(v).__name__})")
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise CheckpointError(f"{path}: weight {k!r} holds NaN or infinite values")


def upgrade_checkpoint(data: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint dict in today's terms (in place; returned). Format 1.0 named the plain networks
    ``dla34``, ``resnet18``, ``resnet50``, ``vgg16``, ``alexnet``: their ``arch`` (and the
    ``arch`` of the stored training config, which ``--resume`` uses) become ``dla34-plain`` ...;
    the weights keep their keys (the plain networks' layout did not change)."""
    version = str(data.get("format_version", ""))
    if version == "1.0":
        from gknet.models.registry import ARCH_RENAMES_1_0

        for holder in (data.get("arch"), data.get("config")):
            if isinstance(holder, dict) and holder.get("arch") in ARCH_RENAMES_1_0:
                holder["arch"] = ARCH_RENAMES_1_0[holder["arch"]]
    return data
