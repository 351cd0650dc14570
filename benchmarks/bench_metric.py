"""Rectangle-metric benchmark: our exact, vectorised polygon IoU (shapely 2 array functions)
against a per-pair rasterised IoU as GG-CNN computes it (both rectangles filled into a pixel
canvas clipped at the image border, IoU of the masks; here with cv2.fillPoly where GG-CNN uses
skimage.draw.polygon). Same decisions are asked of both: "is this prediction correct against
this image's ground truth" (angle difference < 30 degrees and IoU > 0.25).

Reports the time per decision and how many decisions differ on random pairs, split by why:
rectangles crossing the image border (the raster route clips them) or rasterisation error.

    .venv/bin/python benchmarks/bench_metric.py [--images 300] [--gts 30]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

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
    top1_accuracy([p[None] for p, _ in images[:10]], [g for _, g in images[:10]])  # warm-up (imports, caches)
    raster_correct(*images[0])
    t = time.perf_counter()
    acc = top1_accuracy([p[None] for p, _ in images], [g for _, g in images])
    t_batch = (time.perf_counter() - t) / len(images) * 1e3
    t = time.perf_counter()
    ours = [grasp_correct(p, g) for p, g in images]
    t_ours = (time.perf_counter() - t) / len(images) * 1e3
    assert abs(acc - np.mean(ours)) < 1e-12
    t = time.perf_counter()
    raster = [raster_correct(p, g) for p, g in images]
    t_raster = (time.perf_counter() - t) / len(images) * 1e3
    differ = [i for i, (a, b) in enumerate(zip(ours, raster)) if a != b]
    # pairwise: how often does IoU > 0.25 disagree, and why
    pairs_a, pairs_b = rand(20000), rand(20000)
    pairs_b[:, :2] = pairs_a[:, :2] + rng.normal(0, 10, (20000, 2))
    t = time.perf_counter()
    exact = rectangle_iou(pairs_a, pairs_b)
    t_pairs_ours = (time.perf_counter() - t) / len(pairs_a) * 1e6
    t = time.perf_counter()
    rast = np.array([raster_iou(a, b) for a, b in zip(pairs_a, pairs_b)])
    t_pairs_raster = (time.perf_counter() - t) / len(pairs_a) * 1e6
    dec_diff = (exact > 0.25) != (rast > 0.25)
    border = np.array([not (inside(a) and inside(b)) for a, b in zip(pairs_a, pairs_b)])
    print("| what | exact vectorised (ours) | rasterised per pair (GG-CNN style) | speed-up |")
    print("|---|---|---|---|")
    print(
        f"| top-1 accuracy over {args.images} images, per image ({args.gts} ground truths each; `top1_accuracy`, batched) "
        f"| {t_batch:.3f} ms | {t_raster:.3f} ms | {t_raster / t_batch:.1f}x |"
    )
    print(
        f"| one image's decision on its own (`grasp_correct`) | {t_ours:.3f} ms | {t_raster:.3f} ms | {t_raster / t_ours:.1f}x |"
    )
    print(
        f"| one IoU (20,000 random pairs) | {t_pairs_ours:.2f} us | {t_pairs_raster:.2f} us | {t_pairs_raster / t_pairs_ours:.1f}x |"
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
