"""The torch device a command asked for (``--device auto|cpu|cuda|cuda:N``), checked."""

from __future__ import annotations

import torch

__all__ = ["DeviceError", "resolve_device"]


class DeviceError(ValueError):
    """A ``--device`` value that is malformed or names hardware torch does not see."""


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when torch sees one, else the CPU; ``cpu``, ``cuda``, ``cuda:N`` as given.

    Raises :class:`DeviceError` for any other value, or for CUDA when torch sees none."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda") and not name.startswith("cuda:"):
        raise DeviceError(f"--device must be auto, cpu or cuda (value {name!r})")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise DeviceError("--device cuda asked for, but torch sees no CUDA device")
    return torch.device(name)
