"""Bin-picking simulation: does the paper's grasp score (gknet/pick/scoring.py) choose executable grasps
in clutter better than the detector's own top-1?

Scenes (generated, deterministic for --seed): gkdata.synth's Jacquard camera over a tilted table
(its depth 1.07 m at the top row to 0.93 m at the bottom, as the real Jacquard camera sees its
table 0.5 m nearer, plus a random tilt of up to 1.6 cm per axis across the image; a true plane:
1/z affine in the pixel. So the support plane has to be fitted; ``--support-model depth`` fits its
first-order form, a plane in depth), N objects of
gkdata.synth's procedural kinds (boxes, cylinders, L and T shapes, mugs, thin tools; drawn with its
own shape code at random poses), about a third of them dropped beside or onto an earlier one, so
some touch and some are stacked (an object rests flat on the highest point under its footprint).
Depth = table - heights + 1 mm Gaussian noise, 0.3 % random holes, and dropouts on 30 % of the
object-edge pixels (NaN), as real sensors have.

By default (``--detector standin``) candidates come from a STAND-IN DETECTOR, not GKNet (no trained network is involved), built to
look like a single-object grasp network run on clutter:
- object grasps: gkdata.synth's antipodal sampler on each object's *visible* silhouette alone
  (good grasps for that object in isolation; in clutter a finger may land on a neighbour, and an
  occluded object's "edge" may be the object on top of it);
- straddling grasps: one grasp across each pair of near objects, opening spanning both;
- table grasps: random grasps on bare table next to objects (empty gripper);
- part grasps: random centres on objects with random angles and openings (mostly not antipodal).
Each gets a noisy "network score" that does NOT see the clutter: object grasps U(0.45, 0.95),
straddling U(0.5, 0.95), part U(0.3, 0.8), table U(0.2, 0.7). The 100 best by that score are the
candidates (GKNet's top-100 in the paper's Algorithm "Bin Picking Experiment").

``--detector gknet`` (or ``both``: the same scenes, both tables) takes the candidates and their
network scores from a REAL trained GKNet instead: ``--checkpoint`` or, by default, one trained here
(gkdata.synth Jacquard format, 600 single-object images at 256 px -> ingest -> AJD -> gknet.training,
dla34-tiny, input 128, 14 epochs; a few minutes on a CPU). The scenes then get an RGB image
consistent with the depth (render_rgb: gkdata.synth's shading -- its grey Jacquard floor, one colour
per object lit by the height map's slope, soft shadows -- composited in the depth's z-order). The
network never saw clutter. Scale: synth objects have a size parameter of 0.12-0.2 of the image side,
these scenes 0.07-0.11 of 320 px; so by default GKNet runs on a 2 x 2 grid of 200 px crops (0.11-0.18
of the crop, as in training; ``--tiles 1``: the whole scene, objects ~0.6x the trained relative
size), grasps whose fingers touch an inner crop edge are dropped, the rest merged (near-duplicates
removed) and the ``--top`` (50) best by network score kept. ``--widen PX`` adds PX to every predicted
opening (training labels leave only ~2 px of clearance, narrower than a real gripper's error).

Outcome of a chosen grasp, judged on the scene's ground truth (noise-free heights, object labels,
exact rasterised rectangles; the gripper's fingers are 6 px x 12 px, maximum opening 80 px):
- collision-free: the opening is at most the maximum, and every pixel of both finger rectangles
  is inside the image and lower than the grasp height z_g, the middle of the grasped object's side (halfway between its top at the centre
  and the surface it rests on) -- where the fingers must reach to close on it;
- on an object: the centre is on an object, and every pixel between the fingers at or above z_g
  belongs to that object (the opening spans that single object);
- success: both.

Strategies: network top-1; s_g top-1 (the paper); s_c + s_o (the paper's score without the
height term, an ablation); s_g + network score; a random valid candidate (floor); oracle = some
candidate succeeds (ceiling). Ties go to the better network score (candidates are in that order). Also: score_grasps on 100 candidates against a
per-candidate Python loop that rasterises each rectangle (exact pixel shares), and the support-plane
fit's error.

    .venv/bin/python benchmarks/bench_binpick.py [--scenes 200] [--objects 5 10] [--seed 0] [--json]
        [--detector standin|gknet|both] [--checkpoint best.pt] [--top 50] [--tiles 2] [--widen 0 4]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gkdata.geometry import normalize_angle  # noqa: E402
from gkdata.synth import OBJECT_KINDS, jacquard_depth  # noqa: E402
from gkdata.synth.grasps import sample_grasps  # noqa: E402
from gkdata.synth.scenes import floor_view  # noqa: E402
from gkdata.synth.shapes import draw_shape  # noqa: E402
from gknet.pick.scoring import GripperModel, gripper_regions, score_grasps  # noqa: E402
from gknet.pick.support import fit_support_plane  # noqa: E402

SIZE = 320
FINGER_W, FINGER_D, MAX_OPEN = 6.0, 12.0, 80.0
GRIPPER = GripperModel(finger_width=FINGER_W, finger_depth=FINGER_D, max_opening=MAX_OPEN)
KINDS = ("object", "straddle", "part", "table")


# --------------------------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------------------------


def make_bin_scene(n_objects: int, rng: np.random.Generator) -> dict[str, Any]:
    h = w = SIZE
    height = np.zeros((h, w), np.float64)
    labels = np.zeros((h, w), np.int32)
    base = [0.0]  # per object label: the height of the surface it rests on (label 0: the table)
    centres: list[tuple[float, float]] = []
    objects: list[
        tuple[int, np.ndarray, np.ndarray, float]
    ] = []  # (label, X, Y, base) in placement (= z) order
    for k in range(1, n_objects + 1):
        kind = OBJECT_KINDS[int(rng.integers(len(OBJECT_KINDS)))]
        scale = SIZE * rng.uniform(0.07, 0.11)
        tile = int(math.ceil(3.4 * scale))
        mask_t, height_t = draw_shape(kind, tile, tile, rng, scale)
        if centres and rng.random() < 0.35:  # beside or onto an earlier object
            px, py = centres[int(rng.integers(len(centres)))]
            a, r = rng.uniform(-math.pi, math.pi), scale * rng.uniform(0.4, 1.6)
            cx, cy = px + r * math.cos(a), py + r * math.sin(a)
        else:
            cx, cy = rng.uniform(0.15, 0.85) * w, rng.uniform(0.15, 0.85) * h
        ox, oy = int(round(cx - tile / 2)), int(round(cy - tile / 2))
        ys, xs = np.nonzero(mask_t)
        X, Y = xs + ox, ys + oy
        keep = (X >= 0) & (X < w) & (Y >= 0) & (Y < h)
        X, Y, top = X[keep], Y[keep], height_t[ys[keep], xs[keep]]
        if len(X) < 30:
            base.append(0.0)
            continue
        b = float(height[Y, X].max())  # rests flat on the highest point below it
        height[Y, X] = b + top
        labels[Y, X] = k
        base.append(b)
        objects.append((k, X, Y, b))
        centres.append((float(X.mean()), float(Y.mean())))
    yy, xx = np.mgrid[0:h, 0:w]
    ta, tb = rng.uniform(-1e-4, 1e-4, 2)
    # the table tilted as gkdata.synth's Jacquard camera sees it (the networks train on that view:
    # 1.57 m at the top row to 1.43 m at the bottom), 0.5 m nearer (1.07 to 0.93 m), plus a small
    # random tilt of up to ~1e-4 m per px; all of it a true plane seen by the pinhole camera: its
    # inverse depth is affine in the pixel
    rows = jacquard_depth(np.zeros((h, 1), np.float32))[:, 0].astype(np.float64) - 0.5
    inv_top, inv_bottom = 1.0 / rows[0], 1.0 / rows[-1]
    inv = (
        inv_top + (inv_bottom - inv_top) * yy / max(h - 1, 1) - (ta * (xx - w / 2) + tb * (yy - h / 2))
    )  # d(1/z) = -dz / z^2, z ~ 1 m
    table = 1.0 / inv
    depth = table - height + rng.normal(0, 0.001, (h, w))
    depth[rng.random((h, w)) < 0.003] = np.nan
    edges = cv2.morphologyEx(labels.astype(np.uint16), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    depth[edges & (rng.random((h, w)) < 0.3)] = np.nan
    return {
        "depth": depth.astype(np.float32),
        "height": height,
        "labels": labels,
        "base": np.asarray(base),
        "table": (ta, tb),
        "table_depth": table,
        "objects": objects,
    }


def render_rgb(sc: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a bin scene, shaded as gkdata.synth._shade shades one object: the
    synthetic Jacquard floor (a view of gkdata.synth's floor texture under its light), one colour
    per object lit by the (composite) height map's slope, and a soft shadow of each object (its
    whole footprint shifted 6 px down-right, blurred) on whatever is lower than it (the table, or
    an object it rests on); visible colour by the label map, i.e. in the depth's z-order (later
    objects rest on earlier ones, so they are on top)."""
    height, labels = sc["height"].astype(np.float32), sc["labels"]
    h, w = labels.shape
    img = floor_view(0, w, rng)[:h].astype(np.float32)
    soft = cv2.GaussianBlur(height, (0, 0), 1.2)
    gx = cv2.Sobel(soft, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(soft, cv2.CV_32F, 0, 1, ksize=3)
    light = np.clip(1.0 - 25.0 * (gx + gy), 0.6, 1.3)
    colours = np.zeros((int(labels.max()) + 1, 3), np.float32)
    for k, _, _, _ in sc["objects"]:
        colours[k] = rng.uniform(20, 235, 3)
    img = np.where(labels[..., None] > 0, colours[labels] * light[..., None], img)
    for k, X, Y, b in sc["objects"]:
        m = np.zeros((h, w), np.float32)
        m[Y, X] = 1.0
        shadow = cv2.GaussianBlur(np.roll(np.roll(m, 6, 0), 6, 1), (0, 0), 4)
        lower = (labels != k) & (height < b + float(height[Y, X].min()) - 1e-6)
        img = img * (1 - 0.25 * shadow[..., None] * lower[..., None])
    return np.clip(img, 0, 255).astype(np.uint8)


def stand_in_candidates(
    sc: dict[str, Any], rng: np.random.Generator, top: int = 100
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(grasps (M, 5), network scores (M,), kind index (M,)), best score first, M <= top."""
    labels = sc["labels"]
    rows: list[np.ndarray] = []
    score: list[np.ndarray] = []
    kind: list[np.ndarray] = []
    ids = [k for k in np.unique(labels) if k > 0]
    cents = {}
    for k in ids:
        m = (labels == k).astype(np.uint8)
        if m.sum() < 40:
            continue
        ys, xs = np.nonzero(m)
        cents[k] = (xs.mean(), ys.mean(), m)
        good, _ = sample_grasps(m, rng, count=8, max_opening=MAX_OPEN, jaw=FINGER_D, clearance=3.0)
        if len(good):
            rows.append(good)
            score.append(rng.uniform(0.45, 0.95, len(good)))
            kind.append(np.zeros(len(good), int))
        # part grasps: random centres on the object, random angles and openings
        n = 3
        pick = rng.integers(0, len(xs), n)
        part = np.stack(
            [
                xs[pick],
                ys[pick],
                rng.uniform(15, 60, n),
                np.full(n, FINGER_D),
                rng.uniform(-math.pi / 2, math.pi / 2, n),
            ],
            1,
        )
        rows.append(part)
        score.append(rng.uniform(0.3, 0.8, n))
        kind.append(np.full(n, 2))
    keys = list(cents)
    for i in range(len(keys)):
        for j in range(i + 1, len(keys)):
            (xa, ya, ma), (xb, yb, mb) = cents[keys[i]], cents[keys[j]]
            dist = math.hypot(xb - xa, yb - ya)
            if dist > 1.3 * MAX_OPEN:
                continue
            t = math.atan2(yb - ya, xb - xa)
            u = np.array([math.cos(t), math.sin(t)])
            c = np.array([(xa + xb) / 2, (ya + yb) / 2])
            pts = np.concatenate([np.argwhere(ma)[:, ::-1], np.argwhere(mb)[:, ::-1]]) - c
            s = pts @ u
            opening = min(float(s.max() - s.min()) + 6.0, MAX_OPEN * 0.98)
            rows.append(np.array([[c[0], c[1], opening, FINGER_D, t]]))
            score.append(rng.uniform(0.5, 0.95, 1))
            kind.append(np.full(1, 1))
    free = np.argwhere(
        (labels == 0) & (cv2.dilate((labels > 0).astype(np.uint8), np.ones((41, 41), np.uint8)) > 0)
    )
    if len(free):
        n = 10
        pick = free[rng.integers(0, len(free), n)]
        tab = np.stack(
            [
                pick[:, 1],
                pick[:, 0],
                rng.uniform(20, 60, n),
                np.full(n, FINGER_D),
                rng.uniform(-math.pi / 2, math.pi / 2, n),
            ],
            1,
        )
        rows.append(tab)
        score.append(rng.uniform(0.2, 0.7, n))
        kind.append(np.full(n, 3))
    g = np.concatenate(rows).astype(np.float32)
    g[:, 4] = normalize_angle(g[:, 4])
    s = np.concatenate(score)
    kd = np.concatenate(kind)
    order = np.argsort(-s, kind="stable")[:top]
    return g[order], s[order], kd[order]


# --------------------------------------------------------------------------------------------
# a real detector: GKNet trained on gkdata.synth's single objects
# --------------------------------------------------------------------------------------------


def train_checkpoint(root: Path, images: int, epochs: int, say: Any = None) -> dict[str, Any]:
    """synth (Jacquard format, 256 px, single objects) -> ingest -> AJD -> gknet.training (dla34-tiny,
    input 128); returns {"checkpoint": best.pt, "seconds", "val_top1", ...}."""
    from gkdata.curation import CurationParams, build_ajd
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.synth import SynthOptions, synth_dataset
    from gknet.training import TrainConfig, train

    say = say or (lambda m: print(m, file=sys.stderr))
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    synth_dataset(SynthOptions("jacquard", images, str(root / "src"), seed=11, size=256))
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "j.h5")))
    rep, _ = build_ajd(root / "j.h5", root / "ajd.h5", CurationParams(size=256))
    prep = time.perf_counter() - t0
    cfg = TrainConfig(
        store=str(root / "ajd.h5"),
        out=str(root / "run"),
        arch="dla34-tiny",
        input_size=128,
        batch_size=8,
        lr=1e-3,
        epochs=epochs,
        lr_steps=[int(0.8 * epochs)],
        aug_scale=[0.8, 1.2],
        aug_shift=0.1,
        seed=0,
    )
    t1 = time.perf_counter()
    summary = train(cfg, progress=False, say=say)
    return {
        "checkpoint": str(root / "run" / "best.pt"),
        "images": images,
        "epochs": epochs,
        "ajd_kept": rep["kept"],
        "prep_seconds": round(prep, 1),
        "train_seconds": round(time.perf_counter() - t1, 1),
        "train_samples": summary.get("train_samples"),
        "val_samples": summary.get("val_samples"),
        "best": summary.get("best"),
    }


def tile_origins(size: int, tiles: int, tile: int) -> list[tuple[int, int]]:
    """Top-left corners of a tiles x tiles grid of (tile x tile) crops covering a size x size image."""
    if tiles <= 1:
        return [(0, 0)]
    starts = [int(round(i * (size - tile) / (tiles - 1))) for i in range(tiles)]
    return [(x, y) for y in starts for x in starts]


def gknet_candidates(
    model: Any,
    ck: dict[str, Any],
    sc: dict[str, Any],
    rgb: np.ndarray,
    *,
    top: int,
    tiles: int,
    tile: int,
    widen: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(grasps (M, 5), network scores (M,), kind index (M,)) from GKNet, best score first, M <= top.

    tiles = 1: the whole scene, letterboxed by predict to the checkpoint's input size. tiles > 1:
    predict on each (tile x tile) crop of a grid (objects are then as large relative to the network
    input as in training), keep a crop's grasps whose fingers lie inside it and >= 4 px from an edge
    that is not the scene's border (no grasps on objects cut by the crop), merge, drop near-duplicates
    (centre within 4 px and angle within 10 deg of a better one), keep the ``top`` best. The network
    sees depth 0.5 m farther, at gkdata.synth's Jacquard camera distance (1.43-1.57 m; RG-D scales
    depth per image anyway). ``widen``: pixels added to every predicted opening (open the gripper wider than
    the network says; 0 = as predicted). Kind (for the report): where the grasp lands on the truth -- table centre ->
    "table", an opening over more than one object -> "straddle", else "object"."""
    from gknet.predict import predict

    h, w = sc["labels"].shape
    depth = sc["depth"] + np.float32(0.5)
    rows, scores = [], []
    for ox, oy in tile_origins(w, tiles, tile) if tiles > 1 else [(0, 0)]:
        tw = tile if tiles > 1 else w
        p = predict(
            model,
            ck,
            np.ascontiguousarray(rgb[oy : oy + tw, ox : ox + tw]),
            np.ascontiguousarray(depth[oy : oy + tw, ox : ox + tw]),
            top=top,
        )
        g = np.asarray(p["grasps"], np.float32).reshape(-1, 5)
        sg = np.asarray(p["scores"], np.float64)
        if not len(g):
            continue
        if tiles > 1:
            left, right, _ = gripper_regions(g, FINGER_W, FINGER_D)
            c = np.concatenate([left, right], 1)  # (N, 8, 2)
            lo_x, hi_x = (-1e9 if ox == 0 else 4.0), (1e9 if ox + tw >= w else tw - 4.0)
            lo_y, hi_y = (-1e9 if oy == 0 else 4.0), (1e9 if oy + tw >= h else tw - 4.0)
            keep = (
                (c[..., 0] >= lo_x) & (c[..., 0] <= hi_x) & (c[..., 1] >= lo_y) & (c[..., 1] <= hi_y)
            ).all(1)
            g, sg = g[keep], sg[keep]
        g[:, 0] += ox
        g[:, 1] += oy
        rows.append(g)
        scores.append(sg)
    if not rows:
        return np.zeros((0, 5), np.float32), np.zeros(0), np.zeros(0, int)
    g = np.concatenate(rows)
    s = np.concatenate(scores)
    order = np.argsort(-s, kind="stable")
    g, s = g[order], s[order]
    kept: list[int] = []
    for i in range(len(g)):
        if len(kept) >= top:
            break
        if kept:
            k = np.asarray(kept)
            near = np.hypot(g[k, 0] - g[i, 0], g[k, 1] - g[i, 1]) < 4.0
            dt = np.abs(((g[k, 4] - g[i, 4]) + math.pi / 2) % math.pi - math.pi / 2) < math.radians(10)
            if (near & dt).any():
                continue
        kept.append(i)
    g, s = g[kept], s[kept]
    g[:, 2] += widen
    kd = np.array([_landing_kind(sc, x) for x in g], int)
    return g, s, kd


def _landing_kind(sc: dict[str, Any], g: np.ndarray) -> int:
    labels = sc["labels"]
    h, w = labels.shape
    ix, iy = int(round(float(g[0]))), int(round(float(g[1])))
    if not (0 <= ix < w and 0 <= iy < h) or labels[iy, ix] == 0:
        return KINDS.index("table")
    return KINDS.index("object") if outcome(sc, g)[1] else KINDS.index("straddle")


def collision_cause(sc: dict[str, Any], g: np.ndarray) -> str:
    """Why a grasp is not collision-free: "too wide" (opening > maximum), "outside" (a finger leaves
    the image), "own object" (a finger lands on the grasped object itself, i.e. the opening is too
    narrow or off-centre), "other object" (only on a neighbour above z_g), "table grasp" (centre on
    the table and a finger on an object)."""
    height, labels = sc["height"], sc["labels"]
    h, w = labels.shape
    if float(g[2]) > MAX_OPEN:
        return "too wide"
    ix, iy = int(round(float(g[0]))), int(round(float(g[1])))
    if not (0 <= ix < w and 0 <= iy < h):
        return "outside"
    left, right, _ = gripper_regions(g[None], FINGER_W, FINGER_D)
    corners = np.concatenate([left[0], right[0]])
    if not ((corners >= -0.5).all() and (corners[:, 0] < w - 0.5).all() and (corners[:, 1] < h - 0.5).all()):
        return "outside"
    k = int(labels[iy, ix])
    if not k:
        return "table grasp"
    z_g = 0.5 * (float(height[iy, ix]) + float(sc["base"][k]))
    fingers = _fill((h, w), left[0]) | _fill((h, w), right[0])
    hit = fingers & (height >= z_g)
    return "own object" if (labels[hit] == k).any() else "other object"


# --------------------------------------------------------------------------------------------
# ground truth
# --------------------------------------------------------------------------------------------


def _fill(shape: tuple[int, int], poly: np.ndarray) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    return m > 0


def outcome(sc: dict[str, Any], g: np.ndarray) -> tuple[bool, bool]:
    """(collision_free, on_object) of one grasp on the scene's ground truth (module docstring)."""
    height, labels = sc["height"], sc["labels"]
    h, w = labels.shape
    ix, iy = int(round(float(g[0]))), int(round(float(g[1])))
    if not (0 <= ix < w and 0 <= iy < h):
        return False, False
    k = int(labels[iy, ix])
    top = float(height[iy, ix])
    z_g = 0.5 * (top + float(sc["base"][k])) if k else 0.0
    left, right, inner = gripper_regions(g[None], FINGER_W, FINGER_D)
    corners = np.concatenate([left[0], right[0]])
    inside = bool(
        (corners[:, 0] >= -0.5).all()
        and (corners[:, 0] < w - 0.5).all()
        and (corners[:, 1] >= -0.5).all()
        and (corners[:, 1] < h - 0.5).all()
    )
    inside = inside and float(g[2]) <= MAX_OPEN  # the gripper cannot open wider
    fingers = _fill((h, w), left[0]) | _fill((h, w), right[0])
    free = (
        inside and bool((height[fingers] < z_g).all()) if k else inside and bool((height[fingers] <= 0).all())
    )
    if not k:
        return free, False
    interior = _fill((h, w), inner[0])
    high = interior & (height >= z_g)
    single = bool((labels[high] == k).all())
    return free, single


# --------------------------------------------------------------------------------------------
# timing reference
# --------------------------------------------------------------------------------------------


def loop_reference(
    depth: np.ndarray, grasps: np.ndarray, table: Any, tol: float = 0.004
) -> tuple[np.ndarray, np.ndarray]:
    """s_c and s_o one candidate at a time: rasterise each rectangle in its bounding box (exact pixel
    shares), the same centre-depth rule and support as score_grasps."""
    h, w = depth.shape
    sc = np.full(len(grasps), np.nan)
    so = np.full(len(grasps), np.nan)
    for i, g in enumerate(grasps):
        ix, iy = int(round(float(g[0]))), int(round(float(g[1])))
        if not (0 <= ix < w and 0 <= iy < h):
            continue
        dc = depth[iy, ix]
        if not np.isfinite(dc):
            patch = depth[max(iy - 1, 0) : iy + 2, max(ix - 1, 0) : ix + 2]
            if not np.isfinite(patch).any():
                continue
            dc = np.nanmedian(patch)
        left, right, inner = gripper_regions(g[None], FINGER_W, FINGER_D)
        allc = np.concatenate([left[0], right[0], inner[0]])
        x0, y0 = np.floor(allc.min(0)).astype(int) - 1
        x1, y1 = np.ceil(allc.max(0)).astype(int) + 2
        bw, bh = x1 - x0, y1 - y0
        crop = np.full((bh, bw), np.nan)
        cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        crop[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0] = depth[cy0:cy1, cx0:cx1]
        off = np.array([x0, y0], np.float32)
        fm = np.zeros((bh, bw), np.uint8)
        for poly in (left[0], right[0]):
            cv2.fillPoly(fm, [np.round((poly - off) * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
        im = np.zeros((bh, bw), np.uint8)
        cv2.fillPoly(im, [np.round((inner[0] - off) * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
        yy, xx = np.nonzero(im)
        sup = table.depth_at(xx + x0, yy + y0)
        with np.errstate(invalid="ignore"):
            sc[i] = float(np.mean(crop[fm > 0] > dc)) if fm.any() else 0.0
            so[i] = float(np.mean(crop[yy, xx] < sup - tol)) if len(yy) else 0.0
    return sc, so


# --------------------------------------------------------------------------------------------
# run
# --------------------------------------------------------------------------------------------


def run_config(
    n_objects: int, scenes: int, seed: int, detector: Any = None, support_model: str = "inverse_depth"
) -> dict[str, Any]:
    """detector: None (the stand-in) or a callable (scene, rgb) -> (grasps, network scores, kinds);
    support_model: the fitted support plane's form (gknet.pick.support.SUPPORT_MODELS)."""
    strategies = (
        "network top-1",
        "s_g top-1 (paper)",
        "s_c + s_o (no s_h)",
        "s_g + network",
        "random valid",
        "oracle (any candidate)",
    )
    res = {s: {"collision_free": 0, "on_object": 0, "success": 0} for s in strategies}
    chosen_kind = {s: np.zeros(len(KINDS), int) for s in strategies[:-1]}
    causes: dict[str, dict[str, int]] = {s: {} for s in strategies[:-1]}
    plane_err, cand_counts, cand_success = [], [], []
    for i in range(scenes):
        rng = np.random.default_rng([seed, n_objects, i])
        sc = make_bin_scene(n_objects, rng)
        if detector is None:
            g, net, kd = stand_in_candidates(sc, rng)
        else:  # the same scenes; the RGB from its own generator, so the stand-in's draws are unchanged
            g, net, kd = detector(sc, render_rgb(sc, np.random.default_rng([seed, n_objects, i, 7])))
        if not len(g):
            g, net, kd = (
                np.zeros((1, 5), np.float32) + [0, 0, 10, FINGER_D, 0],
                np.zeros(1),
                np.full(1, KINDS.index("table")),
            )
        plane = fit_support_plane(sc["depth"], model=support_model)
        plane_err.append(float(np.abs(plane.depth_map(sc["depth"].shape) - sc["table_depth"]).max()) * 1e3)
        r = score_grasps(sc["depth"], g, GRIPPER, support=plane)
        outs = [outcome(sc, x) for x in g]
        ok = np.array([a and b for a, b in outs])
        cand_counts.append(len(g))
        cand_success.append(ok.mean())
        valid = np.flatnonzero(r.valid)
        combo = np.where(r.valid, np.nan_to_num(r.total, nan=-np.inf) + net, -np.inf)
        no_h = np.where(r.valid, np.nan_to_num(r.collision + r.occupancy, nan=-np.inf), -np.inf)
        picks = {
            "network top-1": 0,
            "s_g top-1 (paper)": r.best,
            "s_c + s_o (no s_h)": int(np.argmax(no_h)) if len(valid) else None,
            "s_g + network": int(np.argmax(combo)) if len(valid) else None,
            "random valid": int(rng.choice(valid)) if len(valid) else None,
        }
        for s, j in picks.items():
            if j is None:
                continue
            free, on = outs[j]
            res[s]["collision_free"] += free
            res[s]["on_object"] += on
            res[s]["success"] += free and on
            chosen_kind[s][kd[j]] += 1
            if not free:
                cause = collision_cause(sc, g[j])
                causes[s][cause] = causes[s].get(cause, 0) + 1
        any_ok = bool(ok.any())
        res["oracle (any candidate)"]["success"] += any_ok
        res["oracle (any candidate)"]["collision_free"] += any(a for a, _ in outs)
        res["oracle (any candidate)"]["on_object"] += any(b for _, b in outs)
    rows = {}
    for s, v in res.items():
        rows[s] = {k: round(100 * c / scenes, 1) for k, c in v.items()}
        p = v["success"] / scenes
        rows[s]["success_ci95"] = round(100 * 1.96 * math.sqrt(p * (1 - p) / scenes), 1)
        if s in chosen_kind:
            rows[s]["chosen_kind"] = {KINDS[t]: int(chosen_kind[s][t]) for t in range(len(KINDS))}
            rows[s]["collision_causes"] = dict(sorted(causes[s].items()))
    return {
        "objects": n_objects,
        "scenes": scenes,
        "strategies": rows,
        "candidates_per_scene": float(np.mean(cand_counts)),
        "successful_candidate_share": round(100 * float(np.mean(cand_success)), 1),
        "plane_fit_error_mm": {
            "median": round(float(np.median(plane_err)), 3),
            "max": round(float(np.max(plane_err)), 3),
        },
    }


def timing(seed: int, repeats: int) -> dict[str, Any]:
    rng = np.random.default_rng([seed, 99])
    sc = make_bin_scene(10, rng)
    g, _, _ = stand_in_candidates(sc, rng)
    while len(g) < 100:
        g = np.concatenate([g, g])[:100]
    g = g[:100]
    plane = fit_support_plane(sc["depth"])

    def best_of(fn: Any) -> float:
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts)) * 1e3

    vec = best_of(lambda: score_grasps(sc["depth"], g, GRIPPER, support=plane))
    loop = best_of(lambda: loop_reference(sc["depth"], g, plane))
    fit = best_of(lambda: fit_support_plane(sc["depth"]))
    big = np.full((480, 640), 0.7, np.float32) + np.random.default_rng(1).normal(0, 0.001, (480, 640)).astype(
        np.float32
    )
    fit_vga = best_of(lambda: fit_support_plane(big))
    r = score_grasps(sc["depth"], g, GRIPPER, support=plane)
    ref_c, ref_o = loop_reference(sc["depth"], g, plane)
    both = np.isfinite(ref_c) & np.isfinite(r.collision)
    return {
        "candidates": int(len(g)),
        "image": f"{SIZE}x{SIZE}",
        "score_grasps_ms": round(vec, 3),
        "loop_reference_ms": round(loop, 2),
        "speedup": round(loop / vec, 1),
        "fit_support_plane_ms": round(fit, 2),
        "fit_support_plane_640x480_ms": round(fit_vga, 2),
        "mean_abs_diff_s_c": round(float(np.mean(np.abs(r.collision[both] - ref_c[both]))), 4),
        "mean_abs_diff_s_o": round(float(np.mean(np.abs(r.occupancy[both] - ref_o[both]))), 4),
        "same_best_as_loop": bool(
            r.best == int(np.nanargmax(np.where(r.valid, ref_c + ref_o + r.height, np.nan)))
        ),
    }


def machine() -> str:
    from gkdata.sysinfo import cpu_name

    cpu = cpu_name()
    return (
        f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}, OpenCV {cv2.__version__}, "
        f"{platform.system()}"
    )


def _print_table(configs: list[dict[str, Any]], detector: str) -> None:
    print(f"**Detector: {detector}**\n")
    print(
        "| objects | strategy | collision-free % | on an object % | success % (both) | chosen: object / straddle / part / table |"
    )
    print("|---|---|---|---|---|---|")
    for c in configs:
        for s, v in c["strategies"].items():
            kinds = " / ".join(str(v["chosen_kind"][k]) for k in KINDS) if "chosen_kind" in v else "-"
            print(
                f"| {c['objects']} | {s} | {v['collision_free']:.1f} | {v['on_object']:.1f} | "
                f"{v['success']:.1f} ± {v['success_ci95']:.1f} | {kinds} |"
            )
    print()
    for c in configs:
        print(
            f"- {c['objects']} objects: {c['scenes']} scenes, {c['candidates_per_scene']:.0f} candidates per scene, "
            f"{c['successful_candidate_share']:.1f} % of candidates succeed; support plane error (max |plane - table| over the image) median "
            f"{c['plane_fit_error_mm']['median']:.2f} mm, max {c['plane_fit_error_mm']['max']:.2f} mm"
            + (f"; {c['seconds']:.0f} s" if "seconds" in c else "")
        )
    for c in configs:
        for s in ("network top-1", "s_g top-1 (paper)"):
            cc = c["strategies"][s].get("collision_causes") or {}
            if cc:
                print(
                    f"- {c['objects']} objects, {s}: collisions by cause: "
                    + ", ".join(f"{k} {v}" for k, v in cc.items())
                )
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=200, help="scenes per object count (default 200)")
    ap.add_argument(
        "--objects",
        type=int,
        nargs="+",
        default=[5, 10],
        help="objects per scene (default 5 10, as the paper)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=20, help="timing repeats, median (default 20)")
    ap.add_argument(
        "--detector",
        choices=("standin", "gknet", "both"),
        default="standin",
        help="candidates from the stand-in detector (default), a trained GKNet, or both (same scenes)",
    )
    ap.add_argument(
        "--checkpoint", default=None, help="GKNet checkpoint (default: train one here, see --train-*)"
    )
    ap.add_argument(
        "--train-images",
        type=int,
        default=600,
        help="synthetic single-object images to train on (default 600)",
    )
    ap.add_argument("--train-epochs", type=int, default=14, help="training epochs (default 14)")
    ap.add_argument(
        "--workdir", default=None, help="keep the training data and run here (default: a temporary folder)"
    )
    ap.add_argument("--top", type=int, default=50, help="GKNet candidates per scene, best first (default 50)")
    ap.add_argument(
        "--tiles",
        type=int,
        default=2,
        help="GKNet on a tiles x tiles grid of crops (default 2; 1 = whole scene)",
    )
    ap.add_argument(
        "--tile", type=int, default=200, help="crop side in pixels with --tiles > 1 (default 200)"
    )
    ap.add_argument(
        "--widen",
        type=float,
        nargs="+",
        default=[0.0],
        help="pixels added to GKNet's predicted openings; several values: one GKNet table each (default 0)",
    )
    ap.add_argument(
        "--support-model",
        choices=("inverse_depth", "depth"),
        default="inverse_depth",
        help="form of the fitted support plane (gknet.pick.support.fit_support_plane; default inverse_depth, exact for "
        "these tables; depth: the first-order form)",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of Markdown")
    ap.add_argument("--json-out", default=None, help="also write that JSON object to this file")
    args = ap.parse_args()
    t0 = time.perf_counter()
    load_before = os.getloadavg()
    out: dict[str, Any] = {"machine": machine(), "seed": args.seed, "support_model": args.support_model}
    if args.detector in ("standin", "both"):
        t = time.perf_counter()
        out["configs"] = [
            run_config(n, args.scenes, args.seed, support_model=args.support_model) for n in args.objects
        ]
        out["standin_seconds"] = round(time.perf_counter() - t, 1)
    if args.detector in ("gknet", "both"):
        import tempfile

        import torch

        from gknet.predict import load_model

        g: dict[str, Any] = {
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "top": args.top,
            "tiles": args.tiles,
            "tile": args.tile if args.tiles > 1 else SIZE,
        }
        tmp = None
        if args.checkpoint:
            g["checkpoint"] = args.checkpoint
        else:
            tmp = tempfile.TemporaryDirectory() if not args.workdir else None
            root = Path(args.workdir or tmp.name)  # type: ignore[union-attr]
            tr = train_checkpoint(root, args.train_images, args.train_epochs)
            g["training"] = tr
            g["checkpoint"] = tr["checkpoint"]
        model, ck = load_model(g["checkpoint"])
        g["checkpoint_info"] = {
            "arch": ck["arch"].get("arch"),
            "input_size": int(ck["input_size"]),
            "best": ck.get("best"),
            "height": float(ck["height"]),
        }
        g["runs"] = []
        for wd in args.widen:

            def det(sc, rgb, wd=wd):
                return gknet_candidates(
                    model, ck, sc, rgb, top=args.top, tiles=args.tiles, tile=args.tile, widen=wd
                )

            cfgs = []
            for n in args.objects:
                t = time.perf_counter()
                c = run_config(n, args.scenes, args.seed, detector=det, support_model=args.support_model)
                c["seconds"] = round(time.perf_counter() - t, 1)
                cfgs.append(c)
            g["runs"].append({"widen": wd, "configs": cfgs})
        out["gknet"] = g
        if tmp is not None:
            tmp.cleanup()
    out["timing"] = timing(args.seed, args.repeats)
    out["load_average"] = [round(load_before[0], 2), round(os.getloadavg()[0], 2)]
    out["seconds"] = round(time.perf_counter() - t0, 1)
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(out, indent=2, default=float))
    if args.json:
        print(json.dumps(out, indent=2, default=float))
        return
    tm = out["timing"]
    print(
        f"Machine: {out['machine']}; 1-minute load average {out['load_average'][0]:.2f} before, "
        f"{out['load_average'][1]:.2f} after (other processes slow the timings alike)\n"
    )
    if "configs" in out:
        _print_table(out["configs"], "stand-in (antipodal + distractor grasps, random network scores)")
    if "gknet" in out:
        g = out["gknet"]
        ci = g["checkpoint_info"]
        best = ci.get("best") or {}
        head = (
            f"GKNet {ci['arch']} (input {ci['input_size']}), {g['checkpoint']}, best val top-1 "
            f"{100 * float(best.get('value') or float('nan')):.1f} % (epoch {best.get('epoch')})"
        )
        if "training" in g:
            tr = g["training"]
            head += (
                f"; trained here on {tr['images']} synthetic single-object images ({tr['train_samples']} train / "
                f"{tr['val_samples']} val after AJD), {tr['epochs']} epochs: data {tr['prep_seconds']:.0f} s + training "
                f"{tr['train_seconds']:.0f} s"
            )
        grid = (
            f"{g['tiles']}x{g['tiles']} crops of {g['tile']} px"
            if g["tiles"] > 1
            else f"the whole {SIZE} px scene"
        )
        for run in g["runs"]:
            wtxt = f", openings widened by {run['widen']:g} px" if run["widen"] else ", openings as predicted"
            _print_table(run["configs"], f"{head}; top {g['top']} grasps per scene from {grid}{wtxt}")
    print(
        f"score_grasps, {tm['candidates']} candidates on {tm['image']}: {tm['score_grasps_ms']:.2f} ms; per-candidate loop "
        f"(exact rasterisation): {tm['loop_reference_ms']:.1f} ms ({tm['speedup']:.0f}x); mean |diff| s_c {tm['mean_abs_diff_s_c']:.3f}, "
        f"s_o {tm['mean_abs_diff_s_o']:.3f}; same best: {tm['same_best_as_loop']}"
    )
    print(
        f"fit_support_plane: {tm['fit_support_plane_ms']:.1f} ms at {tm['image']}, {tm['fit_support_plane_640x480_ms']:.1f} ms at 640x480"
    )
    print(f"\n({out['seconds']:.0f} s)")


if __name__ == "__main__":
    main()
