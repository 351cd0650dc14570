"""Modulated deformable convolution (DCNv2) in plain torch, with the semantics of lbin/DCNv2's ``DCN``.

GKNet's DLA-34 neck (CenterNet's DLA-up / IDA-up) uses 16 of these in its aggregation nodes; the
release builds them from the compiled ``dcn_v2`` extension. This module computes the same function
with ordinary torch operations, on any device, differentiably, and loads the release's tensors 1:1.

The operation, for an input ``x`` of shape (B, C, H, W), a kernel of kh x kw taps
(tap ``k = kw * i + j``), stride 1, dilation 1, zero padding ``p`` and one deformable group::

    out[b, o, y, x] = bias[o] + sum_{c, i, j} weight[o, c, i, j] * mask[b, k, y, x]
                                 * bilinear(input[b, c], y - p + i + dy[b, k, y, x],
                                                          x - p + j + dx[b, k, y, x])

- ``offset`` (B, 2K, Ho, Wo) holds the displacement of tap ``k`` in pixels: dy (rows, down
  positive) in channel ``2k``, dx (columns, right positive) in channel ``2k + 1``.
- ``mask`` (B, K, Ho, Wo) multiplies tap ``k``'s sample; :class:`DCN` makes it ``sigmoid`` of its
  offset branch, so a freshly built layer (offset branch zero) has mask 0.5, not 1.
- ``bilinear`` reads the four integer corners around the sample point; a corner outside the image
  counts 0 (so a point half a pixel outside weighs only its inside corners), and a point with
  ``y <= -1``, ``y >= H``, ``x <= -1`` or ``x >= W`` is 0 together with its gradients (the
  extension's ``h > -1 && w > -1 && h < H && w < W`` test). The gradient with respect to the
  offsets is the bilinear interpolant's, one-sided at integer coordinates as in the extension
  (the lower corner is ``floor``).

How it is computed (no loop over pixels): a sampling plan gives, for every output pixel and tap,
the flat indices of the four corners in the channels-last input and their weights (bilinear x
inside-the-image x mask). Two evaluations share that plan:

- without gradients (inference), the sampled columns (pixels, K * C) are built with one
  ``embedding_bag`` (a fused gather and weighted sum of four rows of C channels) and multiplied by
  the weight as (K * C, O), in chunks of output pixels sized to stay in cache on a CPU. At
  DLA-34's 16 node shapes (batch 1, 512 input) the layer, its offset branch included, costs about
  2.1 x (channels_last input) to 2.4 x (contiguous input) a plain 3 x 3 convolution of the same
  shape on a CPU; the product alone is about 1.3 x the convolution (``benchmarks/bench_dcn.py``);
- with gradients, the weight is applied first, ``Y = input @ weight`` as (pixels, K * O), and one
  ``embedding_bag`` with 4K rows per output pixel sums the sampled rows of ``Y``; autograd then
  gives every gradient through standard operations (on a CPU about half the backward time of the
  column form under autograd; the saved ``Y`` has K x the output's size).

Under autocast the sampling runs in float32 and the matrix product follows autocast (the result has
the autocast dtype, as a convolution's would). :func:`select_implementation` names the evaluation:
this module's ("torch", the default), or ``torchvision.ops.deform_conv2d`` where it imports (the
same function; never required).

Every image of a batch is computed on its own, by the same operations at every batch size (no
Python branch or loop count depends on the batch): a ``torch.jit.trace`` or ``torch.export`` at
one batch size computes the same function at any other, and the traced form runs with gradients
enabled as well as under ``torch.no_grad()`` (``gknet export``: batches of 1 to 32).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DCN", "IMPLEMENTATIONS", "deform_conv2d", "select_implementation"]

IMPLEMENTATIONS = ("torch", "torchvision", "auto")

# Bytes of sampled columns per chunk in the inference path. On a CPU, about 1 MiB keeps a chunk in
# the L2 / L3 cache between the gather and the matrix product (measured on a 2-core AMD EPYC:
# 64 channels at 128 x 128, 1.2 MiB chunks 12 ms, one chunk 30 ms); on an accelerator, large chunks.
_CPU_CHUNK_BYTES = 1 << 20
_DEVICE_CHUNK_BYTES = 1 << 28


@functools.cache
def _torchvision_deform_conv2d() -> Callable[..., Tensor] | None:
    try:
        from torchvision.ops import deform_conv2d as tv_deform_conv2d
    except Exception:  # ImportError, or a torchvision built against another torch
        return None
    return tv_deform_conv2d


def select_implementation(requested: str = "torch") -> str:
    """The evaluation :func:`deform_conv2d` uses for ``requested``.

    "torch" -> "torch" (this module's, always available); "torchvision" -> "torchvision", or a
    RuntimeError if ``torchvision.ops.deform_conv2d`` does not import; "auto" -> "torchvision" where
    it imports, else "torch".
    """
    if requested not in IMPLEMENTATIONS:
        raise ValueError(
            f"deformable convolution implementation must be one of {IMPLEMENTATIONS}, got {requested!r}"
        )
    if requested == "torch":
        return "torch"
    available = _torchvision_deform_conv2d() is not None
    if requested == "torchvision" and not available:
        raise RuntimeError(
            "implementation 'torchvision' asked for, but torchvision.ops.deform_conv2d does not import"
        )
    return "torchvision" if available else "torch"


def _autocast_dtype(device_type: str) -> torch.dtype | None:
    """The autocast dtype active for ``device_type``, or None when autocast is off there."""
    try:
        enabled = torch.is_autocast_enabled(device_type)
    except TypeError:  # torch < 2.4
        enabled = torch.is_autocast_cpu_enabled() if device_type == "cpu" else torch.is_autocast_enabled()
    if not enabled:
        return None
    try:
        return torch.get_autocast_dtype(device_type)
    except AttributeError:  # torch < 2.4
        return torch.get_autocast_cpu_dtype() if device_type == "cpu" else torch.get_autocast_gpu_dtype()


def _sampling_plan(
    offset: Tensor, mask: Tensor, *, in_size: tuple[int, int], kernel: tuple[int, int], padding: int
) -> tuple[Tensor, Tensor]:
    """Corner indices and weights of every sample.

    offset (B, 2K, Ho, Wo), mask (B, K, Ho, Wo) -> index (B * Ho * Wo, K, 4) int32 (int64 for
    inputs of 2**31 pixels or more) into the input zero-padded by one pixel on every side and
    flattened as (B * (H + 2) * (W + 2)) pixels, and weight (B * Ho * Wo, K, 4) in offset's dtype:
    bilinear weight x sample-inside x mask, corners ordered (y0, x0), (y0, x1), (y1, x0), (y1, x1).
    A sample inside (-1, H) x (-1, W) has its four corners inside the padded image, an outside
    corner reading the zero border; a sample outside gets weight 0 and a clamped index.
    Differentiable with respect to offset and mask.
    """
    batch, _, out_h, out_w = offset.shape
    in_h, in_w = in_size
    kh, kw = kernel
    taps = kh * kw
    dtype, device = offset.dtype, offset.device
    # (B, Ho, Wo, K) in memory order, so that every tensor below is contiguous
    dy_dx = offset.view(batch, taps, 2, out_h, out_w).permute(0, 3, 4, 1, 2).contiguous()
    dy, dx = dy_dx[..., 0], dy_dx[..., 1]
    mask = mask.permute(0, 2, 3, 1).contiguous()
    tap = torch.arange(taps, device=device)
    rows = (torch.arange(out_h, device=device, dtype=dtype) - padding).view(out_h, 1, 1) + (tap // kw).to(
        dtype
    )
    cols = (torch.arange(out_w, device=device, dtype=dtype) - padding).view(1, out_w, 1) + (tap % kw).to(
        dtype
    )
    py = rows + dy
    px = cols + dx
    y0 = py.detach().floor()
    x0 = px.detach().floor()
    ly = py - y0
    lx = px - x0
    scale = ((py > -1) & (py < in_h) & (px > -1) & (px < in_w)) * mask
    low_y = (1 - ly) * scale
    high_y = ly * scale
    low_x = 1 - lx
    # four contiguous products, then one stack: a broadcast (.., 2, 1) x (.., 1, 2) is 5 x slower
    weight = torch.stack((low_y * low_x, low_y * lx, high_y * low_x, high_y * lx), -1)
    # int32 indices halve the plan's memory traffic; embedding_bag takes either
    padded_w = in_w + 2
    per_image = (in_h + 2) * padded_w
    index_dtype = torch.int32 if batch * per_image < 2**31 else torch.int64
    top_left = (y0 + 1).clamp_(0, in_h).to(index_dtype) * padded_w + (x0 + 1).clamp_(0, in_w).to(index_dtype)
    # image b's rows start at b * per_image; added at every batch size (no branch on the batch, so a
    # trace or an export at one batch size computes the same function at any other)
    first_row = torch.arange(batch, device=device, dtype=index_dtype).view(-1, 1, 1, 1) * per_image
    corners = torch.tensor([0, 1, padded_w, padded_w + 1], device=device, dtype=index_dtype)
    index = (top_left + first_row).unsqueeze(-1) + corners
    return index.reshape(-1, taps, 4), weight.reshape(-1, taps, 4)


def _columns_then_weight(
    table: Tensor, index: Tensor, sample_weight: Tensor, weight: Tensor, bias: Tensor | None, *, batch: int
) -> Tensor:
    """Inference form: sampled columns (pixels, K * C) x weight (K * C, O), chunked over pixels.

    table (B * (H + 2) * (W + 2), C); index / sample_weight (B * Ho * Wo, K, 4) -> (B * Ho * Wo, O).
    The chunks split each image's pixels, every chunk holds that range of every image: the number of
    chunks depends on the image size only, never on the batch (a trace or an export replays this loop
    at any batch size). No ``out=`` products: the form stays callable, and traceable, with gradients
    enabled.
    """
    pixels, taps, _ = index.shape
    out_channels, channels = weight.shape[:2]
    per_image = pixels // batch
    matrix = weight.permute(2, 3, 1, 0).reshape(taps * channels, out_channels)  # row k * C + c
    budget = _CPU_CHUNK_BYTES if table.device.type == "cpu" else _DEVICE_CHUNK_BYTES
    chunk = max(16, budget // (taps * channels * table.element_size()))
    index = index.view(-1, per_image, taps, 4)
    sample_weight = sample_weight.view(-1, per_image, taps, 4)
    parts: list[Tensor] = []
    for start in range(0, per_image, chunk):
        stop = min(start + chunk, per_image)
        with torch.autocast(table.device.type, enabled=False):
            columns = F.embedding_bag(
                index[:, start:stop].reshape(-1, 4),
                table,
                mode="sum",
                per_sample_weights=sample_weight[:, start:stop].reshape(-1, 4),
            )
        product = columns.view(-1, taps * channels) @ matrix  # (B * n, O) in autocast's dtype
        parts.append(product.view(-1, stop - start, out_channels))
    out = (parts[0] if len(parts) == 1 else torch.cat(parts, 1)).view(-1, out_channels)
    return out if bias is None else out.add_(bias.to(out.dtype))


def _weight_then_sampling(
    table: Tensor, index: Tensor, sample_weight: Tensor, weight: Tensor, bias: Tensor | None
) -> Tensor:
    """Training form: Y = table @ weight (B * (H + 2) * (W + 2), K * O), then one bag of 4K rows of Y
    per pixel.

    table (B * (H + 2) * (W + 2), C); index / sample_weight (P, K, 4) -> (P, O). Differentiable in all.
    """
    pixels, taps, _ = index.shape
    out_channels, channels = weight.shape[:2]
    matrix = weight.permute(1, 2, 3, 0).reshape(channels, taps * out_channels)  # column k * O + o
    projected = (table @ matrix).view(-1, out_channels)  # row (pixel, k)
    tap = torch.arange(taps, device=index.device).view(1, taps, 1)
    with torch.autocast(table.device.type, enabled=False):
        out = F.embedding_bag(
            (index.long() * taps + tap).view(-1, taps * 4),
            projected.to(sample_weight.dtype),
            mode="sum",
            per_sample_weights=sample_weight.view(-1, taps * 4),
        )
    out = out.to(projected.dtype)
    return out if bias is None else out + bias.to(out.dtype)


def deform_conv2d(
    input: Tensor,
    offset: Tensor,
    mask: Tensor,
    weight: Tensor,
    bias: Tensor | None = None,
    *,
    padding: int = 1,
    implementation: str = "torch",
) -> Tensor:
    """Modulated deformable convolution, stride 1, dilation 1, one deformable group (see the module
    docstring for the exact formula and the border rule).

    Args:
        input: (B, C, H, W).
        offset: (B, 2K, Ho, Wo), K = kh * kw, Ho = H + 2 * padding - kh + 1 (likewise Wo): dy of tap
            ``k = kw * i + j`` in channel ``2k``, dx in ``2k + 1``, in pixels.
        mask: (B, K, Ho, Wo), the factor of each tap's sample (DCNv2 passes a sigmoid, in [0, 1]).
        weight: (O, C, kh, kw), any kernel size.
        bias: (O,) or None.
        padding: zero padding in pixels on every side (1 for a 3 x 3 kernel keeps the size).
        implementation: "torch" (default), "torchvision" or "auto", see :func:`select_implementation`.

    Returns:
        (B, O, Ho, Wo); its dtype is the input's, or the autocast dtype under autocast; in the
        input's memory format, as a convolution's (a channels_last input saves two transposing
        copies, about a third of the time at 64 channels, 128 x 128 on a CPU).
    """
    if input.dim() != 4 or weight.dim() != 4:
        raise ValueError(
            f"input must be (B, C, H, W) and weight (O, C, kh, kw), got {tuple(input.shape)} and {tuple(weight.shape)}"
        )
    batch, channels, in_h, in_w = input.shape
    out_channels, weight_channels, kh, kw = weight.shape
    if weight_channels != channels:
        raise ValueError(f"weight has {weight_channels} input channels, the input {channels}")
    out_h, out_w = in_h + 2 * padding - kh + 1, in_w + 2 * padding - kw + 1
    if out_h < 1 or out_w < 1:
        raise ValueError(
            f"a {kh} x {kw} kernel with padding {padding} leaves no output for a {in_h} x {in_w} input"
        )
    taps = kh * kw
    if tuple(offset.shape) != (batch, 2 * taps, out_h, out_w):
        raise ValueError(
            f"offset must be {(batch, 2 * taps, out_h, out_w)} (dy, dx of each of {taps} taps), got {tuple(offset.shape)}"
        )
    if tuple(mask.shape) != (batch, taps, out_h, out_w):
        raise ValueError(f"mask must be {(batch, taps, out_h, out_w)}, got {tuple(mask.shape)}")
    if bias is not None and tuple(bias.shape) != (out_channels,):
        raise ValueError(f"bias must be ({out_channels},), got {tuple(bias.shape)}")

    if select_implementation(implementation) == "torchvision":
        tv_deform_conv2d = _torchvision_deform_conv2d()
        assert tv_deform_conv2d is not None
        return tv_deform_conv2d(input, offset, weight, bias, stride=1, padding=padding, dilation=1, mask=mask)

    amp_dtype = _autocast_dtype(input.device.type)
    dtype = torch.float32 if amp_dtype is not None else input.dtype
    with torch.autocast(input.device.type, enabled=False):
        index, sample_weight = _sampling_plan(
            offset.to(dtype), mask.to(dtype), in_size=(in_h, in_w), kernel=(kh, kw), padding=padding
        )
    # channels-last rows with a zero border (a view of a permuted tensor would gather strided rows);
    # only the border is zeroed: a fresh buffer's first touch is its cost
    table = input.new_empty((batch, in_h + 2, in_w + 2, channels), dtype=dtype)
    table[:, 1:-1, 1:-1] = input.permute(0, 2, 3, 1)
    for border in (table[:, 0], table[:, -1], table[:, 1:-1, 0], table[:, 1:-1, -1]):
        border.zero_()
    table = table.view(-1, channels)
    if amp_dtype is None:
        weight = weight.to(dtype)
    needs_grad = torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in (input, offset, mask, weight, bias)
    )
    if needs_grad:
        out = _weight_then_sampling(table, index, sample_weight, weight, bias)
    else:
        out = _columns_then_weight(table, index, sample_weight, weight, bias, batch=batch)
    out = out.view(-1, out_h, out_w, out_channels).permute(0, 3, 1, 2)  # channels_last strides
    return out if _is_channels_last(input) else out.contiguous()


def _is_channels_last(x: Tensor) -> bool:
    """Whether ``x`` is laid out channels-last (and not also plainly contiguous, as when C == 1)."""
    return x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()


def _pair(value: int | tuple[int, int]) -> tuple[int, int]:
    return (value, value) if isinstance(value, int) else tuple(value)  # type: ignore[return-value]


class DCN(nn.Module):
    """lbin/DCNv2's ``DCN`` as GKNet's release uses it: a 3 x 3 modulated deformable convolution
    whose offsets and mask come from its own 3 x 3 convolution of the input.

    ``conv_offset_mask`` (in_channels -> 27) gives ``o1, o2, m = chunk(out, 3)``; the offsets are
    ``cat(o1, o2)`` (18 channels, dy / dx of tap k in channels 2k / 2k + 1) and the mask is
    ``sigmoid(m)``. Parameters, named as in the release's state dict: ``weight`` (O, C, 3, 3),
    ``bias`` (O,), ``conv_offset_mask.weight`` (27, C, 3, 3), ``conv_offset_mask.bias`` (27,).
    Initialisation as the extension's: ``weight`` uniform in +-1 / sqrt(9 C), ``bias`` 0, the offset
    branch 0 (so offsets 0 and mask 0.5 until trained). (B, C, H, W) -> (B, O, H, W).

    Only the release's setting exists (kernel 3, stride 1, padding 1, dilation 1, one deformable
    group); the arguments are kept for the release's call signature and anything else is refused.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int] = 3,
        stride: int | tuple[int, int] = 1,
        padding: int | tuple[int, int] = 1,
        dilation: int | tuple[int, int] = 1,
        deformable_groups: int = 1,
        *,
        implementation: str = "torch",
    ) -> None:
        super().__init__()
        for name, value, wanted in (
            ("kernel_size", kernel_size, (3, 3)),
            ("stride", stride, (1, 1)),
            ("padding", padding, (1, 1)),
            ("dilation", dilation, (1, 1)),
        ):
            if _pair(value) != wanted:
                raise ValueError(
                    f"DCN supports only {name}={wanted[0]} (the GKNet release's setting), got {value!r}"
                )
        if deformable_groups != 1:
            raise ValueError(
                f"DCN supports only deformable_groups=1 (the GKNet release's setting), got {deformable_groups!r}"
            )
        select_implementation(implementation)  # refuses an unknown name now rather than at forward
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = (3, 3)
        self.stride = (1, 1)
        self.padding = (1, 1)
        self.dilation = (1, 1)
        self.deformable_groups = 1
        self.implementation = implementation
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, 3, 3))
        self.bias = nn.Parameter(torch.empty(out_channels))
        self.conv_offset_mask = nn.Conv2d(in_channels, 27, kernel_size=3, stride=1, padding=1, bias=True)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.in_channels * 9)
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            self.bias.zero_()
            self.conv_offset_mask.weight.zero_()
            self.conv_offset_mask.bias.zero_()

    def offset_and_mask(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(B, C, H, W) -> offset (B, 18, H, W), mask (B, 9, H, W) in (0, 1)."""
        dy_dx_first, dy_dx_second, logits = torch.chunk(self.conv_offset_mask(x), 3, dim=1)
        return torch.cat((dy_dx_first, dy_dx_second), dim=1), torch.sigmoid(logits)

    def forward(self, x: Tensor) -> Tensor:
        offset, mask = self.offset_and_mask(x)
        return deform_conv2d(
            x, offset, mask, self.weight, self.bias, padding=1, implementation=self.implementation
        )

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size=3, padding=1, implementation={self.implementation!r}"
