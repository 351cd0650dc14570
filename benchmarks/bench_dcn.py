"""DCNv2 benchmark (CPU): :mod:`gknet.models.dcn` against the obvious plain-torch peer, a
brute-force reference, and a plain convolution of the same shape.

    .venv/bin/python benchmarks/bench_dcn.py [--repeats 5] [--warmup 1] [--threads N] [--json]

The routes (all written in this file except ours):

- ours: ``gknet.models.dcn.deform_conv2d`` (a sampling plan gathered with ``embedding_bag``);
- the grid_sample peer (:func:`grid_sample_dcn`): what one writes in plain torch without thinking
  hard: every tap's sample points (base grid + offset) in one grid, one ``F.grid_sample``
  (bilinear, zero padding, ``align_corners=True`` so that integer coordinates are pixel centres),
  the mask multiplied in, and one matrix product with the weight. Differentiable through autograd;
- the brute-force reference (:func:`brute_force`): Python loops over output pixels and taps, as the
  tests' reference, at one small shape only (it is far too slow for DLA-34's shapes);
- ``nn.Conv2d(C, O, 3, padding=1)``: what a DCN node costs against a plain node.

torchvision's ``deform_conv2d`` is not a route: the torchvision wheels that pip installs beside
torch 2.13.0+cpu are built for another torch and fail to import (gknet.models.dcn falls back to
its own code; see ``select_implementation``). Whether it imports here is printed.

1. Small shape (batch 1, 8 -> 8 channels, 8 x 8, float64), forward + backward (sum of squares of
   the output): ours, the peer and the brute force; largest differences of the output and of every
   gradient against the brute force.
2. DLA-34's 16 DCN nodes at a 512 x 512 input, batch 1, float32 (CenterNet's DLA-up and IDA-up as
   GKNet's release builds them; in channels -> out channels at the feature map's side, and how many
   nodes have that shape): the ``DCN`` layer (its offset / mask convolution included), the same
   layer's parameters through the grid_sample peer, and the plain convolution; forward in inference
   mode (ours also with a channels_last input) and forward + backward (sum of the output). The
   benchmark asserts that the peer's output and its input / weight / offset-branch gradients are
   allclose to ours at every shape before timing.

Timing: the routes of a shape are interleaved round by round (``benchtime.interleaved``), after
``--warmup`` untimed rounds; each route's min / median / max over ``--repeats`` rounds is
reported, and ratios are taken within the run (median against median; the 16-node totals per
round, so their spread is the spread of whole-network sums).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchtime import interleaved, load_average, spread  # noqa: E402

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
ROUTES_FWD = ("conv", "ours", "ours_channels_last", "peer")
ROUTES_FWDBWD = ("conv", "ours", "peer")


def torchvision_status() -> str:
    """Whether ``torchvision.ops.deform_conv2d`` imports here, in words."""
    try:
        from torchvision.ops import deform_conv2d as _tv  # noqa: F401
    except Exception as exc:  # ImportError, or a wheel built against another torch (RuntimeError, OSError)
        return f"does not import ({type(exc).__name__}: {str(exc).splitlines()[0][:120] if str(exc) else ''})"
    return "imports"


def grid_sample_dcn(
    x: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None
) -> torch.Tensor:
    """DCNv2 (3 x 3, stride 1, padding 1, one deformable group) by bilinear sampling of every tap
    with one ``grid_sample`` and one matrix product.

    x (B, C, H, W); offset (B, 18, H, W), dy of tap k = 3 i + j in channel 2k, dx in 2k + 1, pixels;
    mask (B, 9, H, W); weight (O, C, 3, 3); bias (O,) or None -> (B, O, H, W). A corner outside the
    image counts 0 (``padding_mode="zeros"``); ``align_corners=True`` puts pixel centres at the
    integer coordinates the offsets are measured in.
    """
    batch, channels, height, width = x.shape
    out_channels = weight.shape[0]
    taps = torch.arange(9, device=x.device)
    ty = (taps // 3 - 1).to(x.dtype).view(1, 9, 1, 1)
    tx = (taps % 3 - 1).to(x.dtype).view(1, 9, 1, 1)
    ys = torch.arange(height, device=x.device, dtype=x.dtype).view(1, 1, height, 1)
    xs = torch.arange(width, device=x.device, dtype=x.dtype).view(1, 1, 1, width)
    sy = ys + ty + offset[:, 0::2]  # (B, 9, H, W) sample rows
    sx = xs + tx + offset[:, 1::2]
    grid = torch.stack((2 * sx / (width - 1) - 1, 2 * sy / (height - 1) - 1), dim=-1)
    sampled = F.grid_sample(
        x, grid.view(batch, 9 * height, width, 2), mode="bilinear", padding_mode="zeros", align_corners=True
    )  # (B, C, 9 H, W)
    columns = (
        sampled.view(batch, channels, 9, height * width) * mask.view(batch, 1, 9, height * width)
    ).view(batch, channels * 9, height * width)
    out = (
        weight.reshape(out_channels, channels * 9) @ columns
    )  # (B, O, H W); weight (o, c, i, j) -> c * 9 + k
    if bias is not None:
        out = out + bias.view(1, out_channels, 1)
    return out.view(batch, out_channels, height, width)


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


def reference_row(*, repeats: int, warmup: int) -> dict[str, object]:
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

    names = ("input", "offset", "mask", "weight", "bias")
    ref_out, ref_grads = forward_backward(brute_force)
    diffs = {}
    for route, fn in (("ours", deform_conv2d), ("peer", grid_sample_dcn)):
        out, grads = forward_backward(fn)
        diffs[route] = {
            "output": (out - ref_out).abs().max().item(),
            **{n: (a - b).abs().max().item() for n, a, b in zip(names, grads, ref_grads)},
        }
    # the brute force takes ~0.5 s a run: fewer rounds of it, interleaved with the others
    times = interleaved(
        {
            "brute_force": lambda: forward_backward(brute_force),
            "ours": lambda: forward_backward(deform_conv2d),
            "peer": lambda: forward_backward(grid_sample_dcn),
        },
        rounds=max(3, repeats // 2),
        warmup=warmup,
    )
    return {"shape": REFERENCE_SHAPE, "ms": {k: spread(v) for k, v in times.items()}, "max_diff": diffs}


def check_peer(dcn: DCN, x: torch.Tensor) -> dict[str, float]:
    """The peer against ours on ``dcn``'s parameters: asserts allclose output and gradients
    (input, weight, offset branch's weight) of ``out.square().sum()``; returns the largest
    differences relative to the largest value."""

    def run(fn: Callable[..., torch.Tensor]) -> list[torch.Tensor]:
        dcn.zero_grad(set_to_none=True)
        leaf = x.clone().requires_grad_(True)
        offset, mask = dcn.offset_and_mask(leaf)
        out = fn(leaf, offset, mask, dcn.weight, dcn.bias)
        out.square().sum().backward()
        return [out.detach(), leaf.grad, dcn.weight.grad, dcn.conv_offset_mask.weight.grad]

    ours = run(lambda *a: deform_conv2d(*a, padding=1))
    peer = run(grid_sample_dcn)
    rel = {}
    for name, a, b in zip(("output", "grad_input", "grad_weight", "grad_offset_branch"), ours, peer):
        scale = a.abs().max().item()
        rel[name] = (a - b).abs().max().item() / scale
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-4 * scale), (name, rel[name])
    return rel


def node_row(
    channels: int, out_channels: int, side: int, *, repeats: int, warmup: int
) -> tuple[dict[str, float], dict[str, list[float]], dict[str, list[float]]]:
    torch.manual_seed(0)
    dcn = DCN(channels, out_channels)
    with torch.no_grad():  # a trained-looking offset branch: offsets of a pixel or so, masks in (0, 1)
        dcn.conv_offset_mask.weight.normal_(0, 1 / math.sqrt(channels * 9))
    conv = nn.Conv2d(channels, out_channels, 3, padding=1)
    x = torch.randn(1, channels, side, side)
    x_cl = x.contiguous(memory_format=torch.channels_last)  # the input a channels_last network passes
    agreement = check_peer(dcn, x)

    def peer_layer(inp: torch.Tensor) -> torch.Tensor:
        offset, mask = dcn.offset_and_mask(inp)
        return grid_sample_dcn(inp, offset, mask, dcn.weight, dcn.bias)

    def inference(layer: Callable[[torch.Tensor], torch.Tensor], inp: torch.Tensor) -> Callable[[], object]:
        def run() -> object:
            with torch.inference_mode():
                return layer(inp)

        return run

    def training(layer: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[], object]:
        leaf = x.clone().requires_grad_(True)

        def run() -> None:
            dcn.zero_grad(set_to_none=True)
            conv.zero_grad(set_to_none=True)
            leaf.grad = None
            layer(leaf).sum().backward()

        return run

    fwd = interleaved(
        {
            "conv": inference(conv, x),
            "ours": inference(dcn, x),
            "ours_channels_last": inference(dcn, x_cl),
            "peer": inference(peer_layer, x),
        },
        rounds=repeats,
        warmup=warmup,
    )
    fwdbwd = interleaved(
        {"conv": training(conv), "ours": training(dcn), "peer": training(peer_layer)},
        rounds=repeats,
        warmup=warmup,
    )
    return agreement, fwd, fwdbwd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="interleaved timed rounds (default 5)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed rounds before them (default 1)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--json", action="store_true", help="print one JSON document instead of Markdown")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load_before = load_average()
    reference = reference_row(repeats=args.repeats, warmup=args.warmup)
    nodes = []
    totals_fwd = {r: [0.0] * args.repeats for r in ROUTES_FWD}
    totals_fwdbwd = {r: [0.0] * args.repeats for r in ROUTES_FWDBWD}
    for channels, out_channels, side, count, where in NODE_SHAPES:
        agreement, fwd, fwdbwd = node_row(
            channels, out_channels, side, repeats=args.repeats, warmup=args.warmup
        )
        for totals, times in ((totals_fwd, fwd), (totals_fwdbwd, fwdbwd)):
            for route, values in times.items():
                totals[route] = [t + count * v for t, v in zip(totals[route], values)]
        nodes.append(
            {
                "in": channels,
                "out": out_channels,
                "side": side,
                "count": count,
                "where": where,
                "peer_vs_ours_relative_diff": agreement,
                "fwd_ms": {k: spread(v) for k, v in fwd.items()},
                "fwdbwd_ms": {k: spread(v) for k, v in fwdbwd.items()},
            }
        )
    totals = {
        "fwd_ms": {k: spread(v) for k, v in totals_fwd.items()},
        "fwdbwd_ms": {k: spread(v) for k, v in totals_fwdbwd.items()},
        "fwd_peer_over_ours_per_round": spread(
            [p / o for p, o in zip(totals_fwd["peer"], totals_fwd["ours"])]
        ),
        "fwdbwd_peer_over_ours_per_round": spread(
            [p / o for p, o in zip(totals_fwdbwd["peer"], totals_fwdbwd["ours"])]
        ),
    }
    env = {
        "cpu": cpu_name(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "repeats": args.repeats,
        "warmup": args.warmup,
        "load_average": [round(load_before, 2), round(load_average(), 2)],
        "torchvision_deform_conv2d": torchvision_status(),
    }
    if args.json:
        print(json.dumps({"env": env, "reference": reference, "nodes": nodes, "totals": totals}, indent=2))
        return
    print(
        f"{env['cpu']}, torch {env['torch']}, {env['threads']} threads, batch 1; {args.repeats} interleaved rounds "
        f"after {args.warmup} warm-up; 1-minute load average {env['load_average'][0]} before, "
        f"{env['load_average'][1]} after"
    )
    print(f"torchvision.ops.deform_conv2d: {env['torchvision_deform_conv2d']}\n")

    def ms(s: dict[str, float], fmt: str = ".1f") -> str:
        return f"{s['median']:{fmt}} ({s['min']:{fmt}}-{s['max']:{fmt}})"

    b, c, o, h, w = reference["shape"]
    rm = reference["ms"]
    print(
        f"Small shape, float64, {b} x {c} -> {o} channels, {h} x {w}, forward + backward, ms median (min-max):\n"
    )
    print(
        "| route | ms | brute force / route (medians) | largest difference to the brute force (output; gradients) |"
    )
    print("|---|---|---|---|")
    print(f"| brute-force reference (loops over pixels and taps) | {ms(rm['brute_force'], '.0f')} | 1 | - |")
    for route, label in (("peer", "grid_sample peer"), ("ours", "gknet.models.dcn.deform_conv2d")):
        d = reference["max_diff"][route]
        grads = ", ".join(f"{k} {v:.1e}" for k, v in d.items() if k != "output")
        print(
            f"| {label} | {ms(rm[route], '.2f')} | {rm['brute_force']['median'] / rm[route]['median']:.0f}x | "
            f"{d['output']:.1e}; {grads} |"
        )
    print(
        "\nDLA-34's 16 DCN nodes at a 512 input, float32 (DCN and peer include the offset / mask convolution), "
        "ms median (min-max):\n"
    )
    print(
        "| in -> out | side | nodes | conv fwd | ours fwd | ours fwd, channels_last in | grid_sample peer fwd | "
        "peer / ours fwd | conv fwd+bwd | ours fwd+bwd | peer fwd+bwd | peer / ours fwd+bwd | peer vs ours (rel. diff) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in nodes:
        f, fb = n["fwd_ms"], n["fwdbwd_ms"]
        agree = max(n["peer_vs_ours_relative_diff"].values())
        print(
            f"| {n['in']} -> {n['out']} | {n['side']} | {n['count']} | {ms(f['conv'])} | {ms(f['ours'])} | "
            f"{ms(f['ours_channels_last'])} | {ms(f['peer'])} | {f['peer']['median'] / f['ours']['median']:.2f} | "
            f"{ms(fb['conv'])} | {ms(fb['ours'])} | {ms(fb['peer'])} | "
            f"{fb['peer']['median'] / fb['ours']['median']:.2f} | {agree:.1e} |"
        )
    f, fb = totals["fwd_ms"], totals["fwdbwd_ms"]
    print(
        f"| **all 16 nodes** | | 16 | {ms(f['conv'])} | {ms(f['ours'])} | {ms(f['ours_channels_last'])} | "
        f"{ms(f['peer'])} | {f['peer']['median'] / f['ours']['median']:.2f} | {ms(fb['conv'])} | {ms(fb['ours'])} | "
        f"{ms(fb['peer'])} | {fb['peer']['median'] / fb['ours']['median']:.2f} | |"
    )
    pf, pfb = totals["fwd_peer_over_ours_per_round"], totals["fwdbwd_peer_over_ours_per_round"]
    print(
        f"\nPeer / ours over all 16 nodes, per round: forward {pf['min']:.2f}-{pf['max']:.2f} (median {pf['median']:.2f}), "
        f"forward + backward {pfb['min']:.2f}-{pfb['max']:.2f} (median {pfb['median']:.2f}); ours / conv forward "
        f"{f['ours']['median'] / f['conv']['median']:.2f}, forward + backward {fb['ours']['median'] / fb['conv']['median']:.2f} "
        "(medians)."
    )


if __name__ == "__main__":
    main()
