"""Rectangle-metric benchmark: our exact, vectorised polygon IoU (shapely 2 array functions)
against a per-pair rasterised IoU as GG-CNN computes it (both rectangles filled into a pixel
canvas clipped at the image border, IoU of the masks; here with cv2.fillPoly where GG-CNN uses
skimage.draw.polygon). Same decisions are asked of both: "is this prediction correct against
this image's ground truth" (angle difference < 30 degrees and IoU > 0.25).

Reports the time per decision and how many decisions differ on random pairs, split by why:
rectangles crossing the image border (the raster route clips them) or rasterisation error.

Timing: the routes are interleaved round by round (``benchtime.interleaved``: batched, per image,
rasterised; then the 20,000-pair IoU exact and rasterised), after one warm-up round; min / median /
max over ``--rounds`` rounds, speed-ups as the ratio of the medians of the same run with the
spread of the per-round ratios.

    .venv/bin/python benchmarks/bench_metric.py [--images 300] [--gts 30] [--rounds 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchtime import interleaved, load_average, round_ratios, spread  # noqa: E402

from gkdata.geometry import angle_diff, grasp_correct, grasps_to_corners, rectangle_iou, top1_accuracy  # noqa: E402

SIZE = (300, 300)  # GG-CNN evaluates at the network's 300 x 300


def raster_iou(a: np.ndarray, b: np.ndarray, shape: tuple[int, int] = SIZE) -> float:
    """IoU of two rectangles filled into a canvas of ``shape`` (h, w), pixels outside clipped."""
    ma = np.zeros(shape, np.uint8)
    mb = np.zeros(shape, np.uint8)
    cv2.fillPoly(ma, [np.round(grasps_to_corners(a[None])[0]).astype(np.int32)], 1)
    cv2.fillPoly(mb, [np.round(grasps_to_corners(b[None])[0]).astype(np.int32)], 1)
    union = np.count_nonzero(ma | mb)
    return 0.0 if union == 0 else np.count_nonzero(ma & mb) / union


def raster_correct(pred: np.ndarray, gts: np.ndarray) -> bool:
    for g in gts:
        if angle_diff(pred[4], g[4]) < math.pi / 6 and raster_iou(pred, g) > 0.25:
            return True
    return False


def inside(g: np.ndarray) -> bool:
    c = grasps_to_corners(g[None])[0]
    return bool((c >= 0).all() and (c[:, 0] < SIZE[1]).all() and (c[:, 1] < SIZE[0]).all())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=300)
    ap.add_argument("--gts", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=5, help="interleaved timed rounds (default 5)")
    ap.add_argument("--json", action="store_true", help="print one JSON document instead of Markdown")
    args = ap.parse_args()
    rng = np.random.default_rng(0)

    def rand(n: int) -> np.ndarray:
        g = np.empty((n, 5), np.float32)
        g[:, 0:2] = rng.uniform(0, 300, (n, 2))
        g[:, 2] = rng.uniform(10, 60, n)
        g[:, 3] = rng.uniform(5, 30, n)
        g[:, 4] = rng.uniform(-math.pi / 2, math.pi / 2, n)
        return g

    images = []
    for _ in range(args.images):
        gts = rand(args.gts)
        pred = gts[rng.integers(len(gts))] + np.concatenate(
            [rng.normal(0, 8, 2), rng.normal(0, 6, 2), rng.normal(0, 0.3, 1)]
        ).astype(np.float32)
        images.append((pred, gts))
    preds, truths = [p[None] for p, _ in images], [g for _, g in images]
    acc = top1_accuracy(preds, truths)
    ours = [grasp_correct(p, g) for p, g in images]
    assert abs(acc - np.mean(ours)) < 1e-12
    raster = [raster_correct(p, g) for p, g in images]
    load_before = load_average()
    n = len(images)
    t_img = interleaved(
        {
            "batched": lambda: top1_accuracy(preds, truths),
            "per_image": lambda: [grasp_correct(p, g) for p, g in images],
            "raster": lambda: [raster_correct(p, g) for p, g in images],
        },
        rounds=args.rounds,
        warmup=1,
    )
    t_img = {k: [t / n for t in v] for k, v in t_img.items()}  # ms per image
    differ = [i for i, (a, b) in enumerate(zip(ours, raster)) if a != b]
    # pairwise: how often does IoU > 0.25 disagree, and why
    pairs_a, pairs_b = rand(20000), rand(20000)
    pairs_b[:, :2] = pairs_a[:, :2] + rng.normal(0, 10, (20000, 2))
    exact = rectangle_iou(pairs_a, pairs_b)
    rast = np.array([raster_iou(a, b) for a, b in zip(pairs_a, pairs_b)])
    t_pair = interleaved(
        {
            "exact": lambda: rectangle_iou(pairs_a, pairs_b),
            "raster": lambda: [raster_iou(a, b) for a, b in zip(pairs_a, pairs_b)],
        },
        rounds=args.rounds,
        warmup=1,
    )
    t_pair = {k: [t / len(pairs_a) * 1e3 for t in v] for k, v in t_pair.items()}  # us per pair
    load = [round(load_before, 2), round(load_average(), 2)]
    dec_diff = (exact > 0.25) != (rast > 0.25)
    border = np.array([not (inside(a) and inside(b)) for a, b in zip(pairs_a, pairs_b)])
    table = [
        (
            f"top-1 accuracy over {args.images} images, per image ({args.gts} ground truths each; `top1_accuracy`, batched)",
            "ms",
            t_img["batched"],
            t_img["raster"],
        ),
        ("one image's decision on its own (`grasp_correct`)", "ms", t_img["per_image"], t_img["raster"]),
        ("one IoU (20,000 random pairs)", "us", t_pair["exact"], t_pair["raster"]),
    ]
    if args.json:
        print(
            json.dumps(
                {
                    "load_average": load,
                    "rounds": args.rounds,
                    "rows": [
                        {
                            "what": what,
                            "unit": unit,
                            "ours": spread(a),
                            "raster": spread(b),
                            "speedup_of_medians": spread(b)["median"] / spread(a)["median"],
                            "speedup_per_round": round_ratios(b, a),
                        }
                        for what, unit, a, b in table
                    ],
                    "image_decisions_differ": len(differ),
                    "top1_exact": float(np.mean(ours)),
                    "top1_raster": float(np.mean(raster)),
                    "pair_decisions_differ": int(dec_diff.sum()),
                    "pair_decisions_differ_border": int((dec_diff & border).sum()),
                },
                indent=1,
            )
        )
        return
    print(
        f"{args.rounds} interleaved rounds; 1-minute load average {load[0]} before, {load[1]} after; "
        "median (min-max)\n"
    )
    print(
        "| what | exact vectorised (ours) | rasterised per pair (GG-CNN style) | speed-up (medians) | per-round speed-up min-max |"
    )
    print("|---|---|---|---|---|")
    for what, unit, a, b in table:
        sa, sb, rr = spread(a), spread(b), round_ratios(b, a)
        fmt = ".3f" if unit == "ms" else ".1f"
        print(
            f"| {what} | {sa['median']:{fmt}} {unit} ({sa['min']:{fmt}}-{sa['max']:{fmt}}) | {sb['median']:{fmt}} {unit} "
            f"({sb['min']:{fmt}}-{sb['max']:{fmt}}) | {sb['median'] / sa['median']:.1f}x | {rr['min']:.1f}-{rr['max']:.1f}x |"
        )
    print()
    print(
        f"image decisions that differ: {len(differ)} of {len(images)} (top-1 accuracy exact {np.mean(ours):.3f}, "
        f"rasterised {np.mean(raster):.3f})"
    )
    print(
        f"pair decisions (IoU > 0.25) that differ: {int(dec_diff.sum())} of {len(dec_diff)}: "
        f"{int((dec_diff & border).sum())} with a rectangle crossing the image border (clipped by the raster route), "
        f"{int((dec_diff & ~border).sum())} inside the image (rasterisation; |exact - raster| there: "
        f"max {np.abs(exact - rast)[dec_diff & ~border].max(initial=0):.3f})"
    )
    print(
        f"mean |exact - raster| IoU: inside the image {np.abs(exact - rast)[~border].mean():.4f}, "
        f"crossing the border {np.abs(exact - rast)[border].mean():.4f}"
    )


if __name__ == "__main__":
    main()
