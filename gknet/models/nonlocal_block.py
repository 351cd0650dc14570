"""The non-local block (embedded Gaussian, Wang et al. 2018) of GKNet, in two parameter layouts.

Both compute, for an input ``x`` of shape (B, C, H, W) with H and W even::

    z = x + BN(W_z(y)),  y_i = sum_j softmax_j(theta(x_i) . phi(x)_j) g(x)_j

with ``theta``, ``phi``, ``g`` 1x1 convolutions to ``inner = C / 2`` channels, ``phi`` and ``g``
2x2 max-pooled, no ``1/sqrt(d)`` scaling, and the final BatchNorm initialised to zero so that the
block starts as the identity. The attention goes through
``scaled_dot_product_attention(scale=1)``: exactly softmax(theta^T phi) g, without materialising
the (HW x HW/4) matrix where the backend allows.

* :class:`NonLocalBlock`: gknet's own names (``theta``, ``phi``, ``g``, ``out``, ``out_bn``), the
  layout of the plain-neck networks (``dla34-plain``, the ``*-tiny`` variants) and of their
  checkpoints;
* :class:`ReleaseNonLocalBlock`: the release's names (``theta``, ``phi.0``, ``g.0``, ``W_z.0``,
  ``W_z.1``: its ``NLBlockND(C, dimension=2)``), so that a release state dict loads by name.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["NonLocalBlock", "ReleaseNonLocalBlock", "embedded_gaussian"]


def embedded_gaussian(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``softmax(q^T k) v^T`` per batch: q (B, D, H, W), k and v (B, D, h, w) -> (B, D, H, W)."""
    b, d, h, w = q.shape
    # (B, 1, positions, D), contiguous: the CPU attention kernel is ~6x slower on strided input
    q = q.flatten(2).transpose(1, 2)[:, None].contiguous()
    k = k.flatten(2).transpose(1, 2)[:, None].contiguous()
    v = v.flatten(2).transpose(1, 2)[:, None].contiguous()
    y = F.scaled_dot_product_attention(q, k, v, scale=1.0)  # unscaled, as Wang et al.
    return y[:, 0].transpose(1, 2).reshape(b, d, h, w)


class NonLocalBlock(nn.Module):
    """Embedded-Gaussian non-local block with sub-sampling, gknet's parameter names (module
    docstring). ``out_bn`` starts at zero (gamma = beta = 0): the identity at initialisation.
    Input and output (B, C, H, W); H and W even."""

    def __init__(self, channels: int, inner_channels: int | None = None, *, sub_sample: bool = True) -> None:
        super().__init__()
        inner = inner_channels or max(1, channels // 2)
        self.inner_channels = inner
        self.sub_sample = sub_sample
        self.theta = nn.Conv2d(channels, inner, 1)
        self.phi = nn.Conv2d(channels, inner, 1)
        self.g = nn.Conv2d(channels, inner, 1)
        self.out = nn.Conv2d(inner, channels, 1)
        self.out_bn = nn.BatchNorm2d(channels)
        nn.init.zeros_(self.out_bn.weight)
        nn.init.zeros_(self.out_bn.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k, v = self.phi(x), self.g(x)
        if self.sub_sample:
            k, v = F.max_pool2d(k, 2), F.max_pool2d(v, 2)
        return x + self.out_bn(self.out(embedded_gaussian(self.theta(x), k, v)))


class ReleaseNonLocalBlock(nn.Module):
    """The same block with the release's parameter names: ``theta`` (1x1 conv), ``phi`` and ``g``
    = (1x1 conv, 2x2 max-pool), ``W_z`` = (1x1 conv, BatchNorm initialised to zero). Modules are
    registered theta, phi, g, W_z (the release registers g, W_z, theta, phi: the state-dict keys
    are the same set)."""

    def __init__(self, channels: int, inner_channels: int | None = None) -> None:
        super().__init__()
        inner = inner_channels or max(1, channels // 2)
        self.inner_channels = inner
        self.theta = nn.Conv2d(channels, inner, 1)
        self.phi = nn.Sequential(nn.Conv2d(channels, inner, 1), nn.MaxPool2d(2))
        self.g = nn.Sequential(nn.Conv2d(channels, inner, 1), nn.MaxPool2d(2))
        self.W_z = nn.Sequential(nn.Conv2d(inner, channels, 1), nn.BatchNorm2d(channels))
        nn.init.zeros_(self.W_z[1].weight)
        nn.init.zeros_(self.W_z[1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.W_z(embedded_gaussian(self.theta(x), self.phi(x), self.g(x)))
