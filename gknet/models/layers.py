"""Small building blocks shared by the backbones and necks: widths, BatchNorm, initialisation,
bilinear transposed convolutions, the input-size check."""

from __future__ import annotations

import torch
import torch.nn as nn

__all__ = [
    "STRIDE",
    "INPUT_MULTIPLE",
    "fc_classifier_params",
    "scaled",
    "bn",
    "init_convs",
    "bilinear_kernel",
    "bilinear_upsampler",
    "check_input",
]

#: Output stride of every architecture.
STRIDE = 4
#: Input sides must be multiples of this for the backbones that reduce by 32 (Hourglass: 128).
INPUT_MULTIPLE = 32


def fc_classifier_params(in_features: int) -> int:
    """Parameters of the AlexNet / VGG ImageNet classifier: three fully connected layers
    ``in_features -> 4096 -> 4096 -> 1000`` with biases (counted as the paper's backbone table counts)."""
    return (in_features * 4096 + 4096) + (4096 * 4096 + 4096) + (4096 * 1000 + 1000)


def scaled(channels: int, width: float) -> int:
    """Channels at a width multiplier (at least 4, rounded to an even number so C/2 is exact)."""
    if width == 1.0:
        return channels
    return max(4, 2 * int(round(channels * width / 2)))


def bn(channels: int) -> nn.BatchNorm2d:
    """BatchNorm2d with momentum 0.1 (the DLA / CenterNet ``BN_MOMENTUM``, also torch's default)."""
    return nn.BatchNorm2d(channels, momentum=0.1)


def init_convs(module: nn.Module) -> None:
    """He-normal (fan-out) convolutions and unit BatchNorm, as DLA and ResNet initialise; leaves
    transposed convolutions (bilinear) alone."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def bilinear_kernel(size: int) -> torch.Tensor:
    """(size, size) kernel of a transposed convolution that upsamples bilinearly by ``size // 2``."""
    factor = (size + 1) // 2
    centre = factor - 1 if size % 2 == 1 else factor - 0.5
    r = torch.arange(size, dtype=torch.float64)
    k1 = 1 - torch.abs(r - centre) / factor
    return (k1[:, None] * k1[None, :]).float()


def bilinear_upsampler(channels: int, factor: int, *, grouped: bool) -> nn.ConvTranspose2d:
    """ConvTranspose2d (kernel 2f, stride f, padding f//2, no bias) doing bilinear x f at init.

    grouped: one filter per channel (CenterNet's IDA-up); otherwise a full (C -> C) layer whose
    diagonal is bilinear and off-diagonal zero (the plain ResNet neck, made an exact upsampler).
    """
    up = nn.ConvTranspose2d(
        channels,
        channels,
        2 * factor,
        stride=factor,
        padding=factor // 2,
        output_padding=0,
        groups=channels if grouped else 1,
        bias=False,
    )
    k = bilinear_kernel(2 * factor)
    with torch.no_grad():
        if grouped:
            up.weight.copy_(k.expand_as(up.weight))
        else:
            up.weight.zero_()
            idx = torch.arange(channels)
            up.weight[idx, idx] = k
    return up


def check_input(x: torch.Tensor, multiple: int, *, minimum: int | None = None) -> None:
    """Raise ValueError unless ``x`` is (B, C, H, W) with H and W positive multiples of ``multiple``
    (and at least ``minimum``)."""
    if x.dim() != 4:
        raise ValueError(f"GKNet takes a (B, 3, H, W) batch, got a tensor of shape {tuple(x.shape)}")
    h, w = x.shape[-2:]
    low = max(multiple, minimum or 0)
    if h % multiple or w % multiple or h < low or w < low:
        near = f"{max(low, round(h / multiple) * multiple)}x{max(low, round(w / multiple) * multiple)}"
        raise ValueError(
            f"input height and width must be positive multiples of {multiple}"
            + (f" and at least {low}" if low > multiple else "")
            + f", got {h}x{w} (e.g. {near})"
        )
