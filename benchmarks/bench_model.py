"""GKNet model benchmark (CPU): forward time of the DLA-34 GKNet at 256 px (Cornell, 18 classes)
and 512 px (AJD, 36 classes), batch 1, after warm-up, median of N; the share of end-to-end time
(forward + :func:`gknet.decode.decode` with the dataset's preset, measured per run) spent decoding; and the parameter
count of every registry arch next to the paper's figures.

    .venv/bin/python benchmarks/bench_model.py [--repeats 10] [--warmup 2] [--archs dla34 dla34-tiny] [--json]

Parameter columns: ``base`` = the backbone as built here; ``base + ImageNet head`` = the ImageNet
classifier network (backbone + its classifier), the convention of the paper's backbone table;
``GKNet total`` = backbone + neck + non-local + heads (C = 18).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gknet.decode import PRESETS, decode  # noqa: E402
from gknet.models import ARCHS, build_model, parameter_breakdown  # noqa: E402

CASES = ((256, "cornell", 23.33), (512, "ajd", 20.0))  # input side, decode preset, evaluation h


def time_arch(arch: str, size: int, preset: str, h: float, *, repeats: int, warmup: int) -> dict[str, float]:
    """Each repeat times the forward pass and the decoding of its output back to back, so that the
    decode share is measured per run (robust to a noisy, shared CPU); medians over the repeats."""
    params = PRESETS[preset]
    torch.manual_seed(0)
    model = build_model(arch, params.num_classes).eval()
    x = torch.randn(1, 3, size, size)
    fwd, dec, e2e, share = [], [], [], []
    with torch.inference_mode():
        for i in range(warmup + repeats):
            t0 = time.perf_counter()
            out = model(x)
            t1 = time.perf_counter()
            decode(out, params, h=h)
            t2 = time.perf_counter()
            if i >= warmup:
                fwd.append((t1 - t0) * 1e3)
                dec.append((t2 - t1) * 1e3)
                e2e.append((t2 - t0) * 1e3)
                share.append((t2 - t1) / (t2 - t0))
    med = statistics.median
    return {
        "arch": arch,
        "size": size,
        "preset": preset,
        "forward_ms": med(fwd),
        "decode_ms": med(dec),
        "end_to_end_ms": med(e2e),
        "end_to_end_min_ms": min(e2e),
        "decode_share": med(share),
        "fps": 1e3 / med(e2e),
    }


def param_rows() -> list[dict[str, object]]:
    rows = []
    for arch, spec in ARCHS.items():
        with torch.device("meta"):  # counts only
            parts = parameter_breakdown(build_model(arch, 18))
        paper = spec.paper_params
        rows.append(
            {
                "arch": arch,
                "width": spec.width,
                "base": parts["base"],
                "base_imagenet": parts["base_imagenet"],
                "paper": paper,
                "neck": parts["neck"],
                "total": parts["total"],
            }
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument(
        "--archs",
        nargs="+",
        default=["dla34", "dla34-tiny"],
        choices=list(ARCHS),
        help="architectures to time (dla34: the deformable network; benchmarks/bench_archs.py compares it "
        "with dla34-plain)",
    )
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--json", action="store_true", help="print one JSON document instead of Markdown")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    timings = [
        time_arch(a, s, p, h, repeats=args.repeats, warmup=args.warmup)
        for a in args.archs
        for s, p, h in CASES
    ]
    params = param_rows()
    env = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "device": "cpu",
        "repeats": args.repeats,
        "warmup": args.warmup,
    }
    if args.json:
        print(json.dumps({"env": env, "timings": timings, "parameters": params}, indent=2))
        return
    print(
        f"CPU, torch {env['torch']}, {env['threads']} threads, batch 1, median of {args.repeats} after {args.warmup} warm-up\n"
    )
    print("| arch | input | classes | forward ms | decode ms | end-to-end ms (min) | decode share | fps |")
    print("|---|---|---|---|---|---|---|---|")
    for t in timings:
        print(
            f"| {t['arch']} | {t['size']} | {PRESETS[t['preset']].num_classes} | {t['forward_ms']:.1f} | {t['decode_ms']:.1f} | "
            f"{t['end_to_end_ms']:.1f} ({t['end_to_end_min_ms']:.1f}) | {100 * t['decode_share']:.1f}% | {t['fps']:.2f} |"
        )
    print(
        "\nPaper: DLA-34 15.74M is GKNet's own row; 25.56M is the table's figure for other works' ResNet-50.\n"
    )
    print("| arch | width | base | base + ImageNet head | paper | neck | GKNet total (C = 18) |")
    print("|---|---|---|---|---|---|---|")
    for r in params:
        paper = f"{r['paper'] / 1e6:.2f}M" if r["paper"] else "-"
        imagenet = f"{r['base_imagenet'] / 1e6:.2f}M" if r["width"] == 1.0 else "-"
        print(
            f"| {r['arch']} | {r['width']} | {r['base'] / 1e6:.2f}M | {imagenet} | {paper} | "
            f"{r['neck'] / 1e6:.2f}M | {r['total'] / 1e6:.2f}M |"
        )


if __name__ == "__main__":
    main()
