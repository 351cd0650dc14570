"""Union-to-mask ratio benchmark: our per-rectangle rasterised coverage ratio
(``gkdata.curation.coverage_ratio``: each rectangle filled on its own with ``cv2.fillConvexPoly`` at
1/16 px, OR-ed, counted against the mask in the object's bounding box) against the shapely route
(``unary_union`` of the rectangles intersected with the mask's pixel boxes:
``gkdata.curation.coverage_ratio_exact``), and against the obvious raster peer
(:func:`raster_peer`: every rectangle filled into one canvas of the image's size with
``cv2.fillPoly``, one call per rectangle, corners rounded to pixels, then AND the mask and count),
on the same images. The peer's one-call form (all rectangles in one ``cv2.fillPoly`` call) is
timed too: OpenCV fills overlapping polygons of one call by parity, so the overlaps of the
rectangles are left empty and its ratios are wrong (reported, not used as a baseline).

Timing: the routes are interleaved round by round (``benchtime.interleaved``: ours, the peer, the
one-call peer, shapely, ...), each round all the images of a set; min / median / max ms per image
over ``--repeat`` rounds, ratios of the medians of the same run. The benchmark asserts that ours
and the per-rectangle peer agree within 0.03 of the ratio on every image (the peer fills every
pixel its rounded outline touches, ours the pixels whose centre is inside: about half a pixel row
along each outer edge, so the peer's ratio runs high of the exact one by up to ~0.025 on the real
images with partial coverage).

Images: the real Jacquard samples of ``../shared/data`` (or ``$GKDATA_SAMPLES``) when present, and
synthetic Jacquard images made by ``gkdata.synth`` at 1024 px (Jacquard's size; about 70 grasps
each, mostly repeated jaw sizes as in the real files). Reports the time per image of each route,
the speed-ups, and each route's largest disagreement with the exact ratio.

    .venv/bin/python benchmarks/bench_ratio.py [--synth 40] [--repeat 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchtime import interleaved, load_average, spread  # noqa: E402

from gkdata.curation import coverage_ratio, coverage_ratio_exact  # noqa: E402
from gkdata.geometry import grasps_to_corners  # noqa: E402
from gkdata.sysinfo import cpu_name  # noqa: E402

AGREE = 0.03  # largest |ours - peer| allowed on any image (the peer runs high, see the docstring)


def raster_peer(grasps: np.ndarray, mask: np.ndarray) -> float:
    """Covered share of the mask: every rectangle filled into one image-sized canvas with
    ``cv2.fillPoly`` (one call per rectangle: OpenCV fills the overlaps of one call's polygons by
    parity), corners rounded to pixels, AND the mask, count."""
    obj = (np.asarray(mask) > 0).view(np.uint8)
    canvas = np.zeros(obj.shape, np.uint8)
    for poly in np.round(grasps_to_corners(np.asarray(grasps, np.float32))).astype(np.int32):
        cv2.fillPoly(canvas, [poly], 1)
    return cv2.countNonZero(cv2.bitwise_and(canvas, obj)) / cv2.countNonZero(obj)


def raster_peer_one_call(grasps: np.ndarray, mask: np.ndarray) -> float:
    """As :func:`raster_peer` but all rectangles in one ``cv2.fillPoly`` call (wrong where they
    overlap: OpenCV leaves the overlaps of one call's polygons empty by parity)."""
    obj = (np.asarray(mask) > 0).view(np.uint8)
    canvas = np.zeros(obj.shape, np.uint8)
    cv2.fillPoly(
        canvas, list(np.round(grasps_to_corners(np.asarray(grasps, np.float32))).astype(np.int32)), 1
    )
    return cv2.countNonZero(cv2.bitwise_and(canvas, obj)) / cv2.countNonZero(obj)


def real_images() -> list[tuple[np.ndarray, np.ndarray]]:
    root = (
        Path(os.environ.get("GKDATA_SAMPLES", Path(__file__).resolve().parents[2] / "shared" / "data"))
        / "jacquard"
    )
    if not root.is_dir():
        return []
    from gkdata.readers import make_reader

    reader = make_reader("jacquard", str(root))
    refs, _ = reader.discover()
    return [(s.grasps, s.mask) for s in (reader.read(r) for r in refs)]


def synth_images(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.store import open_store
    from gkdata.synth import SynthOptions, synth_dataset

    with tempfile.TemporaryDirectory() as d:
        synth_dataset(SynthOptions("jacquard", n, f"{d}/src", seed=3, size=1024))
        ingest(IngestOptions("jacquard", f"{d}/src", f"{d}/j.h5"))
        s = open_store(f"{d}/j.h5")
        out = [(x.grasps, x.mask) for x in s if x.grasps is not None and len(x.grasps) and x.mask.any()]
        s.close()
    return out


ROUTES = {
    "ours": coverage_ratio,
    "peer": raster_peer,
    "peer_one_call": raster_peer_one_call,
    "shapely": coverage_ratio_exact,
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--synth", type=int, default=40, help="synthetic 1024 px images (default 40)")
    ap.add_argument("--repeat", type=int, default=5, help="interleaved timed rounds (default 5)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    args = ap.parse_args()

    sets = {
        "real Jacquard (shared/data)": real_images(),
        "synthetic Jacquard 1024 px": synth_images(args.synth),
    }
    load_before = load_average()
    rows = []
    for name, images in sets.items():
        if not images:
            continue
        values = {route: [fn(g, m) for g, m in images] for route, fn in ROUTES.items()}
        diff_peer = np.abs(np.subtract(values["ours"], values["peer"]))
        assert diff_peer.max() <= AGREE, f"{name}: ours and the raster peer differ by {diff_peer.max():.4f}"
        times = interleaved(
            {
                route: (lambda fn=fn, images=images: [fn(g, m) for g, m in images])
                for route, fn in ROUTES.items()
            },
            rounds=args.repeat,
            warmup=1,
        )
        per_image = {route: spread([t / len(images) for t in ts]) for route, ts in times.items()}
        exact = np.asarray(values["shapely"])
        rows.append(
            {
                "images": name,
                "n": len(images),
                "grasps_mean": float(np.mean([len(g) for g, _ in images])),
                "ms_per_image": per_image,
                "ours_vs_shapely": per_image["shapely"]["median"] / per_image["ours"]["median"],
                "ours_vs_peer": per_image["peer"]["median"] / per_image["ours"]["median"],
                "max_abs_diff_to_exact": {
                    route: float(np.max(np.abs(np.subtract(v, exact)))) for route, v in values.items()
                },
                "max_abs_diff_ours_peer": float(diff_peer.max()),
            }
        )
    machine = f"{cpu_name()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    load = [round(load_before, 2), round(load_average(), 2)]
    if args.json:
        print(
            json.dumps(
                {"machine": machine, "load_average": load, "rounds": args.repeat, "rows": rows}, indent=1
            )
        )
        return
    print(
        f"machine: {machine}; 1-minute load average {load[0]} before, {load[1]} after; {args.repeat} interleaved "
        "rounds, ms per image median (min-max)\n"
    )
    print(
        "| images | n | grasps/image | ours | raster peer (fillPoly per rectangle, one canvas) | peer / ours "
        "| shapely unary_union | shapely / ours | one-call fillPoly (wrong on overlaps) | "
        "max abs ratio diff to exact: ours / peer / one-call |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")

    def ms(s: dict[str, float]) -> str:
        return f"{s['median']:.2f} ({s['min']:.2f}-{s['max']:.2f})"

    for r in rows:
        t, d = r["ms_per_image"], r["max_abs_diff_to_exact"]
        print(
            f"| {r['images']} | {r['n']} | {r['grasps_mean']:.0f} | {ms(t['ours'])} | {ms(t['peer'])} | "
            f"{r['ours_vs_peer']:.1f}x | {ms(t['shapely'])} | {r['ours_vs_shapely']:.1f}x | {ms(t['peer_one_call'])} | "
            f"{d['ours']:.4f} / {d['peer']:.4f} / {d['peer_one_call']:.4f} |"
        )


if __name__ == "__main__":
    main()
