"""DCNv2 benchmark (CPU): :mod:`gknet.models.dcn` against a brute-force reference and against a
plain convolution of the same shape.

    .venv/bin/python benchmarks/bench_dcn.py [--repeats 5] [--warmup 1] [--threads N] [--json]

1. Against the brute-force reference (written below: Python loops over output pixels and taps, a
   bilinear sample of the channel vector per tap, differentiable through autograd), at one small
   shape only (batch 1, 8 -> 8 channels, 8 x 8; the reference is far too slow for DLA-34's shapes,
   and nothing is extrapolated): forward + backward time of each, and the largest differences of
   the output and of every gradient (float64).
2. DLA-34's 16 DCN nodes at a 512 x 512 input, batch 1 (CenterNet's DLA-up and IDA-up as GKNet's
   release builds them; input channels -> output channels at the feature map's side, and how many
   nodes have that shape): the ``DCN`` layer (its offset / mask convolution included) against
   ``nn.Conv2d(C, O, 3, padding=1)``, forward in inference mode (also with a channels_last input,
   as a network converted with ``.to(memory_format=torch.channels_last)`` passes) and forward +
   backward (sum of the output), per shape and summed over the 16 nodes. Medians of ``--repeats``
   after ``--warmup``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gkdata.sysinfo import cpu_name  # noqa: E402
from gknet.models.dcn import DCN, deform_conv2d  # noqa: E402

# (in channels, out channels, feature side at a 512 input, nodes, where): DLA-up's ida_0 (16 -> 32),
# ida_1 (32 -> 64), ida_2 (64 -> 128), then the final IDA-up to stride 4.
NODE_SHAPES = (
    (512, 256, 16, 1, "ida_0 proj"),
    (256, 256, 32, 1, "ida_0 node"),
    (256, 128, 32, 2, "ida_1 proj"),
    (128, 128, 64, 2, "ida_1 node"),
    (128, 64, 64, 4, "ida_2 proj x3, ida_up proj_1"),
    (64, 64, 128, 5, "ida_2 node x3, ida_up node x2"),
    (256, 64, 32, 1, "ida_up proj_2"),
)
REFERENCE_SHAPE = (1, 8, 8, 8, 8)  # batch, in channels, out channels, height, width


def brute_force(
    x: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
) -> torch.Tensor:
    """DCNv2 by loops: per output pixel and tap, the four corners of the sample point (a corner
    outside the image counts 0, a point at or beyond one pixel outside is 0)."""
    batch, _, height, width = x.shape
    rows = []
    for b in range(batch):
        pixels = []
        for y in range(height):
            for xx in range(width):
                acc = bias
                for i in range(3):
                    for j in range(3):
                        k = 3 * i + j
                        sy = y - 1 + i + offset[b, 2 * k, y, xx]
                        sx = xx - 1 + j + offset[b, 2 * k + 1, y, xx]
                        fy, fx = float(sy.detach()), float(sx.detach())
                        if not (-1 < fy < height and -1 < fx < width):
                            continue
                        y0, x0 = math.floor(fy), math.floor(fx)
                        ly, lx = sy - y0, sx - x0
                        sample = 0
                        for yy, wy in ((y0, 1 - ly), (y0 + 1, ly)):
                            for xc, wx in ((x0, 1 - lx), (x0 + 1, lx)):
                                if 0 <= yy < height and 0 <= xc < width:
                                    sample = sample + wy * wx * x[b, :, yy, xc]
                        acc = acc + mask[b, k, y, xx] * (weight[:, :, i, j] @ sample)
                pixels.append(acc)
        rows.append(torch.stack(pixels, -1).view(-1, height, width))
    return torch.stack(rows)


def median_ms(fn: Callable[[], object], *, repeats: int, warmup: int) -> tuple[float, float]:
    """(median, min) wall time of ``fn`` in ms."""
    times = []
    for i in range(warmup + repeats):
        t0 = time.perf_counter()
        fn()
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), min(times)


def reference_row(*, repeats: int) -> dict[str, object]:
    batch, channels, out_channels, height, width = REFERENCE_SHAPE
    g = torch.Generator().manual_seed(0)
    tensors = [
        torch.randn(batch, channels, height, width, generator=g, dtype=torch.float64),
        (torch.rand(batch, 18, height, width, generator=g, dtype=torch.float64) * 2 - 1) * 2,
        torch.rand(batch, 9, height, width, generator=g, dtype=torch.float64),
        torch.randn(out_channels, channels, 3, 3, generator=g, dtype=torch.float64),
        torch.randn(out_channels, generator=g, dtype=torch.float64),
    ]

    def forward_backward(fn: Callable[..., torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        leaves = [t.clone().requires_grad_(True) for t in tensors]
        out = fn(*leaves)
        out.square().sum().backward()
        return out.detach(), [leaf.grad for leaf in leaves]

    ours_out, ours_grads = forward_backward(deform_conv2d)
    ref_out, ref_grads = forward_backward(brute_force)
    ours_ms = median_ms(lambda: forward_backward(deform_conv2d), repeats=repeats, warmup=1)
    ref_ms = median_ms(lambda: forward_backward(brute_force), repeats=max(1, repeats // 2), warmup=0)
    names = ("input", "offset", "mask", "weight", "bias")
    return {
        "shape": REFERENCE_SHAPE,
        "ours_ms": ours_ms[0],
        "reference_ms": ref_ms[0],
        "max_diff_output": (ours_out - ref_out).abs().max().item(),
        "max_diff_grads": {n: (a - b).abs().max().item() for n, a, b in zip(names, ours_grads, ref_grads)},
    }


def node_row(channels: int, out_channels: int, side: int, *, repeats: int, warmup: int) -> dict[str, float]:
    torch.manual_seed(0)
    dcn = DCN(channels, out_channels)
    with torch.no_grad():  # a trained-looking offset branch: offsets of a pixel or so, masks in (0, 1)
        dcn.conv_offset_mask.weight.normal_(0, 1 / math.sqrt(channels * 9))
    conv = nn.Conv2d(channels, out_channels, 3, padding=1)
    x = torch.randn(1, channels, side, side)

    def inference(layer: nn.Module) -> Callable[[], object]:
        def run() -> object:
            with torch.inference_mode():
                return layer(x)

        return run

    def training(layer: nn.Module) -> Callable[[], object]:
        leaf = x.clone().requires_grad_(True)

        def run() -> None:
            layer.zero_grad(set_to_none=True)
            leaf.grad = None
            layer(leaf).sum().backward()

        return run

    row: dict[str, float] = {}
    for name, layer in (("dcn", dcn), ("conv", conv)):
        row[f"{name}_fwd_ms"], row[f"{name}_fwd_min_ms"] = median_ms(
            inference(layer), repeats=repeats, warmup=warmup
        )
        row[f"{name}_fwdbwd_ms"], _ = median_ms(training(layer), repeats=repeats, warmup=warmup)
    x = x.contiguous(memory_format=torch.channels_last)  # the input a channels_last network passes
    row["dcn_fwd_cl_ms"], _ = median_ms(inference(dcn), repeats=repeats, warmup=warmup)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per measurement (default 5)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed runs before them (default 1)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--json", action="store_true", help="print one JSON document instead of Markdown")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    reference = reference_row(repeats=args.repeats)
    nodes = []
    for channels, out_channels, side, count, where in NODE_SHAPES:
        row = node_row(channels, out_channels, side, repeats=args.repeats, warmup=args.warmup)
        nodes.append(
            {"in": channels, "out": out_channels, "side": side, "count": count, "where": where, **row}
        )
    totals = {
        key: sum(n["count"] * n[key] for n in nodes)
        for key in ("dcn_fwd_ms", "conv_fwd_ms", "dcn_fwd_cl_ms", "dcn_fwdbwd_ms", "conv_fwdbwd_ms")
    }
    env = {
        "cpu": cpu_name(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "repeats": args.repeats,
        "warmup": args.warmup,
    }
    if args.json:
        print(json.dumps({"env": env, "reference": reference, "nodes": nodes, "totals": totals}, indent=2))
        return
    print(
        f"{env['cpu']}, torch {env['torch']}, {env['threads']} threads, batch 1, median of {args.repeats} "
        f"after {args.warmup} warm-up\n"
    )
    b, c, o, h, w = reference["shape"]
    grads = ", ".join(f"{k} {v:.1e}" for k, v in reference["max_diff_grads"].items())
    print(
        f"Against the brute-force reference, float64, {b} x {c} -> {o} channels, {h} x {w} (this shape only):\n"
    )
    print("| forward + backward | ms | ratio |")
    print("|---|---|---|")
    print(f"| brute-force reference (loops over pixels and taps) | {reference['reference_ms']:.0f} | 1 |")
    print(
        f"| gknet.models.dcn.deform_conv2d | {reference['ours_ms']:.2f} | "
        f"1/{reference['reference_ms'] / reference['ours_ms']:.0f} |"
    )
    print(f"\nLargest differences: output {reference['max_diff_output']:.1e}; gradients {grads}.\n")
    print("DLA-34's 16 DCN nodes at a 512 input, float32 (DCN includes its offset / mask convolution):\n")
    print(
        "| in -> out | side | nodes | where | conv fwd ms | DCN fwd ms (min) | ratio | DCN fwd ms, channels_last in | ratio "
        "| conv fwd+bwd ms | DCN fwd+bwd ms | ratio |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in nodes:
        print(
            f"| {n['in']} -> {n['out']} | {n['side']} | {n['count']} | {n['where']} | {n['conv_fwd_ms']:.1f} | "
            f"{n['dcn_fwd_ms']:.1f} ({n['dcn_fwd_min_ms']:.1f}) | {n['dcn_fwd_ms'] / n['conv_fwd_ms']:.2f} | "
            f"{n['dcn_fwd_cl_ms']:.1f} | {n['dcn_fwd_cl_ms'] / n['conv_fwd_ms']:.2f} | "
            f"{n['conv_fwdbwd_ms']:.1f} | {n['dcn_fwdbwd_ms']:.1f} | {n['dcn_fwdbwd_ms'] / n['conv_fwdbwd_ms']:.2f} |"
        )
    t = totals
    print(
        f"| all 16 nodes | | 16 | | {t['conv_fwd_ms']:.1f} | {t['dcn_fwd_ms']:.1f} | {t['dcn_fwd_ms'] / t['conv_fwd_ms']:.2f} | "
        f"{t['dcn_fwd_cl_ms']:.1f} | {t['dcn_fwd_cl_ms'] / t['conv_fwd_ms']:.2f} | {t['conv_fwdbwd_ms']:.1f} | "
        f"{t['dcn_fwdbwd_ms']:.1f} | {t['dcn_fwdbwd_ms'] / t['conv_fwdbwd_ms']:.2f} |"
    )


if __name__ == "__main__":
    main()
