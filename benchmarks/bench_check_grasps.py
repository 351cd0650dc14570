"""`gkdata check-grasps` benchmark: each rule's precision and recall on planted per-grasp defects,
and its speed at Jacquard's 1024 px on one core against the obvious first implementation
(shapely, one grasp at a time).

1. A synthetic Jacquard set (``--images`` at ``--size`` px, ``gkdata synth --grasp-defects RATE``,
   no image-level defects) is written and ingested; every rule runs at its default threshold and
   is measured against the manifest's truth (:func:`gkdata.curation.grasp_checks_store.
   measure_planted`: recall over the kinds made to trip the rule, precision over everything it
   flags, a planted grasp of another kind counting as a real defect found).
2. Timing, pinned to one CPU (``os.sched_setaffinity``), reading from the store included:
   ``check_store`` (vectorised numpy: points sampled on the mask, all grasps of an image at
   once) against ``baseline_store``: the mask traced into shapely polygons once per image
   (``cv2.findContours``), then per grasp shapely geometry: the middle half of the closing
   segment intersected with the object (off_object), the two finger footprints' intersection
   areas (jaw_on_object), the closing line's pieces on the object (cannot_close), the corners
   (degenerate), and a Python double loop over earlier grasps (near_duplicate). Interleaved
   rounds (``benchtime.interleaved``); images/s from the median round of the process's CPU
   time (on a shared machine the wall time measures the load; both are printed). The two agree on most
   flags (printed: the share of grasps whose flag is the same under both, per rule), the
   differences being the sampling of 9 / 21 / 65 points against exact geometry.

    .venv/bin/python benchmarks/bench_check_grasps.py [--images 150] [--size 1024] [--rate 0.1]
        [--rounds 3] [--baseline-images 30] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchtime import interleaved, load_average, spread  # noqa: E402

from gkdata.curation.grasp_checks_store import check_store, measure_planted  # noqa: E402
from gkdata.grasp_checks import RULE_NAMES, CheckSettings  # noqa: E402
from gkdata.ingest import IngestOptions, ingest  # noqa: E402
from gkdata.store import open_store  # noqa: E402
from gkdata.synth import SynthOptions, synth_dataset  # noqa: E402


def _mask_geometry(mask: np.ndarray):  # noqa: ANN202 - a shapely geometry
    """The mask's pixels as shapely polygons (pixel squares' outlines, holes kept)."""
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    contours, hier = cv2.findContours((mask > 0).astype(np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    polys = []
    if hier is not None:
        for i, c in enumerate(contours):
            if hier[0][i][3] != -1 or len(c) < 3:
                continue
            holes = []
            j = hier[0][i][2]
            while j != -1:
                if len(contours[j]) >= 3:
                    holes.append(contours[j][:, 0, :].astype(float))
                j = hier[0][j][0]
            p = Polygon(c[:, 0, :].astype(float), holes).buffer(0.5, join_style=2)  # to the pixels' edges
            polys.append(p)
    return unary_union(polys)


def baseline_image(grasps: np.ndarray, mask: np.ndarray, s: CheckSettings) -> dict[str, np.ndarray]:
    """The five rules one grasp at a time with shapely (the module docstring's baseline)."""
    from shapely.geometry import LineString, Polygon
    from shapely.prepared import prep

    obj = _mask_geometry(mask)
    pobj = prep(obj)
    H, W = mask.shape
    n = len(grasps)
    flags = {r: np.zeros(n, bool) for r in RULE_NAMES}
    for i, (cx, cy, w, h, t) in enumerate(grasps.astype(float)):
        u = np.array([math.cos(t), math.sin(t)])
        v = np.array([-math.sin(t), math.cos(t)])
        c = np.array([cx, cy])
        mid = LineString([c - w / 4 * u, c + w / 4 * u])
        on_mid = obj.intersection(mid).length / max(mid.length, 1e-9) if pobj.intersects(mid) else 0.0
        flags["off_object"][i] = on_mid < s.off_min
        finger = max(2.0, s.finger_share * w)
        gap = max(s.jaw_gap_px, s.jaw_gap_share * w)
        worst = 0.0
        for sign in (-1, 1):
            a = c + sign * (w / 2 + gap) * u
            b = c + sign * (w / 2 + gap + finger) * u
            fp = Polygon([a - h / 2 * v, b - h / 2 * v, b + h / 2 * v, a + h / 2 * v])
            if pobj.intersects(fp):
                worst = max(worst, obj.intersection(fp).area / max(fp.area, 1e-9))
        flags["jaw_on_object"][i] = worst > s.jaw_max
        line = LineString([c - w * u, c + w * u])
        pieces = obj.intersection(line) if pobj.intersects(line) else None
        parts = [] if pieces is None or pieces.is_empty else getattr(pieces, "geoms", [pieces])
        # each piece as its interval along the axis (collinear intersects() is unreliable in floats)
        spans = [sorted(float(np.dot(np.asarray(q) - c, u)) for q in p.coords) for p in parts if p.length > 0]
        meet = [(a[0], a[-1]) for a in spans if a[-1] >= -w / 2 and a[0] <= w / 2]
        ratio = (max(b for _, b in meet) - min(a for a, _ in meet)) / max(w, 1e-9) if meet else 0.0
        flags["cannot_close"][i] = ratio < s.close_min or ratio > s.close_max
        corners = [c + su * w / 2 * u + sv * h / 2 * v for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        inside = min(min(p[0], W - 1 - p[0], p[1], H - 1 - p[1]) for p in corners)
        flags["degenerate"][i] = min(w - s.min_opening, h - s.min_jaw, inside) < 0
    # near duplicates: each grasp against every earlier one (jaw-size variants are one grasp)
    rows = grasps.astype(float).tolist()
    first: dict[tuple[float, ...], int] = {}
    for i, r in enumerate(rows):
        first.setdefault((r[0], r[1], r[2], r[4]), i)
    for i, r in enumerate(rows):
        if rows.index(r) < i:  # an exact repeat
            flags["near_duplicate"][i] = True
            continue
        me = first[(r[0], r[1], r[2], r[4])]
        for j in range(me):
            q = rows[j]
            if first[(q[0], q[1], q[2], q[4])] != j:
                continue
            dt = abs(((r[4] - q[4] + math.pi / 2) % math.pi) - math.pi / 2)
            dw = abs(r[2] - q[2]) / max(r[2], q[2], 1e-9)
            if (
                math.hypot(r[0] - q[0], r[1] - q[1]) <= s.dup_distance
                and dt <= math.radians(s.dup_angle)
                and dw <= s.dup_opening
            ):
                flags["near_duplicate"][i] = True
                break
    return flags


def baseline_store(store, s: CheckSettings, keys: list[str]) -> dict[str, list[np.ndarray]]:  # noqa: ANN001
    out: dict[str, list[np.ndarray]] = {r: [] for r in RULE_NAMES}
    for k in keys:
        d = store.read(k, ("mask", "grasps"))
        for r, f in baseline_image(d["grasps"], d["mask"], s).items():
            out[r].append(f)
    return out


#: which way a rule's score goes for a bad grasp: -1 low is bad, +1 high is bad
_BAD_SIDE = {"off_object": -1, "jaw_on_object": 1, "cannot_close": 1, "degenerate": -1, "near_duplicate": -1}


def score_margins(manifest: dict, c) -> dict[str, dict[str, float]]:  # noqa: ANN001
    """How far apart the clean grasps and each rule's planted targets score: the clean grasps'
    1st / 99th percentile on the bad side and the targets' worst-placed score (their
    least defective one), beside the threshold (cannot_close: its upper side, the shrunk
    openings)."""
    from gkdata.curation.grasp_checks_store import PLANTED_KIND_RULES

    kind_of = {(i["key"], d["id"]): d["kind"] for i in manifest["images"] for d in i.get("grasp_defects", [])}
    key_of = np.repeat(np.arange(len(c.keys)), np.diff(c.offsets))
    kinds = [kind_of.get((c.keys[k], gid)) for k, gid in zip(key_of.tolist(), c.ids)]
    clean = np.array([k is None for k in kinds])
    out = {}
    for r in c.rules:
        target = np.array([k is not None and PLANTED_KIND_RULES[k] == r for k in kinds])
        sc = c.scores[r].astype(np.float64)
        side = _BAD_SIDE[r]
        cs, ts = sc[clean & np.isfinite(sc)], sc[target & np.isfinite(sc)]
        if side > 0:
            out[r] = {
                "clean_p99": float(np.percentile(cs, 99)) if len(cs) else None,
                "target_least": float(ts.min()) if len(ts) else None,
            }
        else:
            out[r] = {
                "clean_p1": float(np.percentile(cs, 1)) if len(cs) else None,
                "target_least": float(ts.max()) if len(ts) else None,
            }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=150)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--rate", type=float, default=0.1, help="share of grasp lines planted (default 0.1)")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--baseline-images", type=int, default=30, help="images timed for the shapely baseline")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    cv2.setNumThreads(1)
    s = CheckSettings()
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "src"
        m = synth_dataset(
            SynthOptions(
                "jacquard",
                args.images,
                str(src),
                seed=args.seed,
                size=args.size,
                defect_fraction=0.0,
                grasp_defect_rate=args.rate,
                compression="none",
            )
        )
        store_path = Path(tmp) / "bench.h5"
        ingest(IngestOptions("jacquard", str(src), str(store_path)))
        store = open_store(store_path)
        c = check_store(store, s)
        pr = measure_planted(m, c)
        planted = sum(len(i["grasp_defects"]) for i in m["images"])
        kinds: dict[str, int] = {}
        for i in m["images"]:
            for d in i["grasp_defects"]:
                kinds[d["kind"]] = kinds.get(d["kind"], 0) + 1
        margins = score_margins(m, c)
        # agreement with the shapely baseline on the baseline's images
        bkeys = store.keys[: args.baseline_images]
        base = baseline_store(store, s, bkeys)
        nb = int(c.offsets[len(bkeys)])
        agree = {r: float((np.concatenate(base[r]) == c.flags[r][:nb]).mean()) for r in RULE_NAMES}
        load0 = load_average()
        cpu: dict[str, list[float]] = {"vectorised": [], "shapely": []}

        def timed(name: str, fn):  # noqa: ANN001, ANN202 - the CPU time of each round too
            def run() -> None:
                t0 = time.process_time()
                fn()
                cpu[name].append((time.process_time() - t0) * 1e3)

            return run

        times = interleaved(
            {
                "vectorised": timed("vectorised", lambda: check_store(store, s)),
                "shapely": timed("shapely", lambda: baseline_store(store, s, bkeys)),
            },
            rounds=args.rounds,
        )
        cpu = {k: v[1:] for k, v in cpu.items()}  # the warm-up round out
        # on a shared machine the wall time measures the load; the process's CPU time (one
        # thread pinned to one core) is what one free core would take
        ours = len(store.keys) / (spread(cpu["vectorised"])["median"] / 1e3)
        theirs = len(bkeys) / (spread(cpu["shapely"])["median"] / 1e3)
        ours_wall = len(store.keys) / (spread(times["vectorised"])["median"] / 1e3)
        theirs_wall = len(bkeys) / (spread(times["shapely"])["median"] / 1e3)
        doc = {
            "images": args.images,
            "size": args.size,
            "grasps": len(c.ids),
            "grasps_per_image": len(c.ids) / len(c.keys),
            "planted": planted,
            "planted_by_kind": kinds,
            "missing": sum(len(i["missing_grasps"]) for i in m["images"]),
            "thinned_lines": sum(i["thinned_lines"] for i in m["images"]),
            "precision_recall": pr,
            "agreement_with_shapely": agree,
            "score_margins": margins,
            "images_per_second": {"vectorised": ours, "shapely": theirs, "ratio": ours / theirs},
            "images_per_second_wall": {"vectorised": ours_wall, "shapely": theirs_wall},
            "ms_per_round": {k: spread(v) for k, v in times.items()},
            "cpu_ms_per_round": {k: spread(v) for k, v in cpu.items()},
            "load_average": [load0, load_average()],
            "cpu": "one core (sched_setaffinity)",
        }
        store.close()
    if args.json:
        print(json.dumps(doc, indent=1))
        return
    print(
        f"{args.images} images at {args.size} px, {doc['grasps']} grasps ({doc['grasps_per_image']:.0f} per image), "
        f"{planted} planted defects {kinds}, {doc['missing']} removed, {doc['thinned_lines']} near repeats thinned\n"
    )
    print("| rule | planted | found | flagged | precision | recall | agreement with shapely |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r, v in pr.items():
        p = "-" if v["precision"] is None else f"{v['precision']:.3f}"
        rc = "-" if v["recall"] is None else f"{v['recall']:.3f}"
        print(f"| {r} | {v['planted']} | {v['found']} | {v['flagged']} | {p} | {rc} | {agree[r]:.3f} |")
    print("\n| rule | clean grasps (1st / 99th percentile, bad side) | least defective target |")
    print("|---|---:|---:|")
    for r, v in margins.items():
        clean_v = v.get("clean_p99", v.get("clean_p1"))
        fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
        print(f"| {r} | {fmt(clean_v)} | {fmt(v['target_least'])} |")
    ips = doc["images_per_second"]
    print(
        f"\nspeed, one core (CPU time): vectorised {ips['vectorised']:.0f} images/s, shapely per grasp "
        f"{ips['shapely']:.1f} images/s ({ips['ratio']:.0f}x); wall: {doc['images_per_second_wall']['vectorised']:.0f} "
        f"and {doc['images_per_second_wall']['shapely']:.1f} images/s; load average {load0:.1f} -> {load_average():.1f}"
    )


if __name__ == "__main__":
    main()
