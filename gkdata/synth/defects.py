"""Planted annotation defects with known truth: the paper's four image-level failures, in a share
of the Jacquard images (``apply_defect``), and single wrong, repeated or missing grasps
(:func:`plant_grasp_defects`, ``gkdata synth --grasp-defects``)."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from gkdata.geometry import normalize_angle


def apply_defect(kind: str, g: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Apply one of the paper's four annotation failures to grasps ``g``."""
    if len(g) == 0:
        return g
    mo = cv2.moments(mask, binaryImage=True)  # integer sums: the exact mean of the pixels' x and y
    centroid = np.array([mo["m10"] / mo["m00"], mo["m01"] / mo["m00"]])
    if kind == "one_sided":  # dense on one side, missing on the other
        a = rng.uniform(-math.pi, math.pi)
        side = (g[:, :2] - centroid) @ np.array([math.cos(a), math.sin(a)])
        return g[side > 0]
    if kind == "sparse":  # a few grasps on an object with continuous grasp regions
        return g[rng.permutation(len(g))[: max(1, min(3, len(g) // 8))]]
    if kind == "orientation_dependent":  # only one narrow band of orientations
        t0 = float(g[rng.integers(len(g)), 4])
        keep = np.abs(((g[:, 4] - t0 + math.pi / 2) % math.pi) - math.pi / 2) < math.radians(12)
        return g[keep]
    if (
        kind == "implausible"
    ):  # physically implausible grasps mixed in: across empty table, jaws on the object
        n = max(3, len(g) // 3)
        bad = g[rng.integers(len(g), size=n)].copy()
        bad[:, 0:2] += rng.normal(0, 1, (n, 2)) * g[:, 2:3].mean() * 1.5
        bad[:, 2] *= rng.uniform(0.2, 0.5, n)
        return np.concatenate([g, bad.astype(np.float32)])
    raise ValueError(kind)


# --------------------------------------------------------------------------------------------
# per-grasp defects (gkdata synth --grasp-defects): single wrong, repeated or missing grasps
# --------------------------------------------------------------------------------------------

#: the per-grasp defects (:func:`plant_grasp_defects`); the check-grasps rule each is made to trip
#: is :data:`gkdata.curation.grasp_checks_store.PLANTED_KIND_RULES`
GRASP_DEFECTS = ("off_object", "turned", "shrunk", "duplicate", "near_duplicate", "degenerate", "missing")


def _format_line(x: float, y: float, w: float, jaw: float, theta: float) -> tuple[str, np.ndarray]:
    """One Jacquard grasp line and the grasp exactly as the reader gives it back (float32,
    normalised angle), as :func:`gkdata.synth.jacquard._jacquard_lines` writes them."""
    t = (theta + math.pi / 2) % math.pi - math.pi / 2
    deg, xs, ys, ws, js = f"{math.degrees(t):.4f}", f"{x:.5f}", f"{y:.5f}", f"{w:.1f}", f"{jaw:.4f}"
    row = np.array([float(xs), float(ys), float(ws), float(js), math.radians(float(deg))], np.float64)
    out = row.astype(np.float32)
    out[4:] = normalize_angle(out[4:])  # as the reader folds it: in float32
    return f"{xs};{ys};{deg};{ws};{js}", out


def _corners(x: float, y: float, w: float, h: float, t: float) -> np.ndarray:
    u = np.array([math.cos(t), math.sin(t)])
    v = np.array([-math.sin(t), math.cos(t)])
    c = np.array([x, y])
    return np.array(
        [
            c - w / 2 * u - h / 2 * v,
            c + w / 2 * u - h / 2 * v,
            c + w / 2 * u + h / 2 * v,
            c - w / 2 * u + h / 2 * v,
        ]
    )


def _inside(corners: np.ndarray, shape: tuple[int, int], margin: float) -> bool:
    h, w = shape
    return bool(
        (corners[:, 0] >= margin).all()
        and (corners[:, 0] <= w - 1 - margin).all()
        and (corners[:, 1] >= margin).all()
        and (corners[:, 1] <= h - 1 - margin).all()
    )


def _polygon_share(mask: np.ndarray, poly: np.ndarray) -> float:
    """Share of the pixels of a filled polygon (rasterised by OpenCV) on the mask."""
    x0, y0 = np.floor(poly.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(poly.max(axis=0)).astype(int) + 2
    canvas = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillPoly(canvas, [np.rint((poly - [x0, y0]) * 16).astype(np.int32)], 1, shift=4)
    ys, xs = np.nonzero(canvas)
    if len(xs) == 0:
        return 0.0
    xs, ys = xs + x0, ys + y0
    h, w = mask.shape
    ok = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    return float((mask[ys[ok], xs[ok]] > 0).sum() / len(xs))


def _chord(mask: np.ndarray, x: float, y: float, t: float) -> float:
    """Length of the object's run through (x, y) along the angle t, walking 0.5 px steps (0 off it)."""
    h, w = mask.shape

    def on(px: float, py: float) -> bool:
        ix, iy = int(round(px)), int(round(py))
        return 0 <= ix < w and 0 <= iy < h and mask[iy, ix] > 0

    if not on(x, y):
        return 0.0
    total = 0.0
    for sign in (-1.0, 1.0):
        s = 0.0
        while on(x + sign * (s + 0.5) * math.cos(t), y + sign * (s + 0.5) * math.sin(t)):
            s += 0.5
        total += s
    return total


def _plant_one(
    kind: str, row: np.ndarray, mask: np.ndarray, outside: np.ndarray, rng: np.random.Generator
) -> tuple[float, float, float, float, float] | None:
    """The changed grasp (x, y, w, h, theta) for ``kind``, or None when this grasp cannot carry
    it unambiguously (then it stays as it was). Each kind's condition is checked here on the mask,
    by rasterising or walking it (not by the checker's sampling): a moved grasp's middle half is
    at least 2 px off the object; a turned grasp has one finger band (``max(3, 0.15 w)`` px outside
    an end, the jaw long) at least 75 % on the object; a shrunk opening is 40-80 % of the object's
    run through the centre; a degenerate one has an opening under 1.5 px or a corner 3-10 px
    outside the image."""
    x, y, w, h, t = (float(v) for v in row)
    shape = mask.shape
    if kind == "off_object":
        for _ in range(30):
            a = rng.uniform(-math.pi, math.pi)
            d = rng.uniform(0.6, 2.5) * max(w, 8.0)
            nx, ny = x + d * math.cos(a), y + d * math.sin(a)
            ix, iy = int(round(nx)), int(round(ny))
            if not (0 <= ix < shape[1] and 0 <= iy < shape[0]):
                continue
            if outside[iy, ix] >= w / 4 + 2 and _inside(_corners(nx, ny, w, h, t), shape, 2):
                return nx, ny, w, h, t
        return None
    if kind == "turned":
        t2 = t + math.pi / 2
        u = np.array([math.cos(t2), math.sin(t2)])
        band = max(3.0, 0.15 * w)
        if not _inside(_corners(x, y, w + 2 * band, h, t2), shape, 2):
            return None
        best = 0.0
        for sign in (-1.0, 1.0):
            mid = np.array([x, y]) + sign * (w / 2 + band / 2) * u
            best = max(best, _polygon_share(mask, _corners(mid[0], mid[1], band, h, t2)))
        return (x, y, w, h, t2) if best >= 0.75 else None
    if kind == "shrunk":
        chord = _chord(mask, x, y, t)
        w2 = chord * rng.uniform(0.4, 0.8)
        return (x, y, w2, h, t) if w2 >= 4.0 else None
    if kind == "degenerate":
        if rng.random() < 0.5:
            return x, y, rng.uniform(0.3, 1.5), h, t
        c = _corners(x, y, w, h, t)
        margins = np.array(
            [c[:, 0].min(), shape[1] - 1 - c[:, 0].max(), c[:, 1].min(), shape[0] - 1 - c[:, 1].max()]
        )
        side = int(np.argmin(margins))
        shift = margins[side] + rng.uniform(3, 10)
        dx, dy = ((-shift, 0), (shift, 0), (0, -shift), (0, shift))[side]
        return x + dx, y + dy, w, h, t
    if kind == "near_duplicate":
        r, a = rng.uniform(0.5, 2.0), rng.uniform(-math.pi, math.pi)
        dt = math.radians(rng.uniform(0.5, 3.0)) * (1 if rng.random() < 0.5 else -1)
        return x + r * math.cos(a), y + r * math.sin(a), w * (1 + rng.uniform(-0.05, 0.05)), h, t + dt
    raise ValueError(kind)


#: how far apart (centre px, degrees, relative opening) the clean grasps of an image with
#: per-grasp defects are kept: 1.25 times ``gkdata check-grasps``'s near_duplicate tolerance
#: (3 px, 5 degrees, 10 %), so that a planted near duplicate (within 2 px, 3 degrees, 5 %) is
#: the only near repeat of the image
THIN_APART = (3.75, 6.25, 0.125)


def _thinned(rows: np.ndarray) -> np.ndarray:
    """(N,) bool: the lines kept when the generator's own near repeats are thinned out. The
    sampler can place two candidates on one chord at nearly one angle (one grasp, drawn twice);
    with per-grasp defects on, a grasp (with its jaw-size variants: the same x, y, theta,
    opening) is dropped when an earlier kept one is within :data:`THIN_APART` of it."""
    keep = np.ones(len(rows), bool)
    kept: list[np.ndarray] = []
    dist, ang, rel = THIN_APART
    for i, r in enumerate(rows.astype(np.float64)):
        for k in kept:
            if (r[0], r[1], r[2], r[4]) == (k[0], k[1], k[2], k[4]):
                break  # a jaw-size variant of a kept grasp: kept with it
            dt = abs(((r[4] - k[4] + math.pi / 2) % math.pi) - math.pi / 2)
            if (
                math.hypot(r[0] - k[0], r[1] - k[1]) <= dist
                and dt <= math.radians(ang)
                and abs(r[2] - k[2]) <= rel * max(r[2], k[2])
            ):
                keep[i] = False
                break
        if keep[i]:
            kept.append(r)
    return keep


def plant_grasp_defects(
    lines: list[str], rows: np.ndarray, mask: np.ndarray, *, key: str, rate: float, rng: np.random.Generator
) -> tuple[list[str], np.ndarray, dict[str, Any]]:
    """Per-grasp defects in one Jacquard image's grasp lines (``rows``: the (N, 5) float32 grasps
    the lines give back).

    The generator's own near repeats are thinned out first (:func:`_thinned`; their count is
    recorded as ``thinned_lines``). Each line is then drawn with probability ``rate`` to carry one of :data:`GRASP_DEFECTS`, uniformly:
    ``off_object`` (moved off the object), ``turned`` (90 degrees: the fingers on the object),
    ``shrunk`` (the opening below the object's width), ``degenerate``, ``duplicate`` (the line
    repeated exactly) and ``near_duplicate`` (repeated within 2 px, 3 degrees and 5 % of the
    opening; both copies placed after the original, where a second click lands), ``missing`` (the
    line removed). A grasp that cannot carry its kind unambiguously (:func:`_plant_one`) stays as
    it was and is not recorded.

    Returns the new lines, their grasps, and the manifest's record: ``grasp_defects`` (one entry
    per planted line: ``kind``, ``line`` its index in the new file, ``id`` its content id
    (:func:`gkdata.grasp_ids.grasp_ids`), ``of`` the original's line for the two
    duplicate kinds) and ``missing_grasps`` (``id`` in the original list and ``grasp`` the removed
    values (cx, cy, w, h, theta)).
    """
    from gkdata.grasp_ids import grasp_ids

    keep = _thinned(rows)
    thinned = int(len(rows) - keep.sum())
    lines = [ln for ln, k in zip(lines, keep) if k]
    rows = rows[keep]
    n = len(rows)
    draw = rng.random(n) < rate
    kinds = rng.integers(0, len(GRASP_DEFECTS), n)
    outside = cv2.distanceTransform((mask == 0).astype(np.uint8), cv2.DIST_L2, 5)
    old_ids = grasp_ids(key, rows)
    items: list[tuple[float, str, np.ndarray, str | None, int | None]] = []  # order, line, row, kind, of
    missing = []
    for i in range(n):
        kind = GRASP_DEFECTS[int(kinds[i])] if draw[i] else None
        if kind is None:
            items.append((i, lines[i], rows[i], None, None))
            continue
        if kind == "missing":
            missing.append({"id": old_ids[i], "grasp": [float(v) for v in rows[i]]})
            continue
        jaw = float(lines[i].rsplit(";", 1)[1])
        if kind in ("duplicate", "near_duplicate"):
            items.append((i, lines[i], rows[i], None, None))
            after = i + float(rng.uniform(0.25, max(0.5, n - 1 - i + 0.75)))
            if kind == "duplicate":
                items.append((after, lines[i], rows[i].copy(), kind, i))
                continue
            x, y, w, _, t = _plant_one(kind, rows[i], mask, outside, rng)  # type: ignore[misc]
            text, row = _format_line(x, y, w, jaw, t)
            items.append((after, text, row, kind, i))
            continue
        new = _plant_one(kind, rows[i], mask, outside, rng)
        if new is None:
            items.append((i, lines[i], rows[i], None, None))
            continue
        x, y, w, _, t = new
        text, row = _format_line(x, y, w, jaw, t)
        items.append((i, text, row, kind, None))
    items.sort(key=lambda it: it[0])
    out_lines = [it[1] for it in items]
    out_rows = np.asarray([it[2] for it in items], np.float32).reshape(-1, 5)
    ids = grasp_ids(key, out_rows)
    where = {}
    for j, it in enumerate(items):
        if it[3] is None and it[0] == int(it[0]):
            where.setdefault(int(it[0]), j)
    planted = [
        {"kind": it[3], "line": j, "id": ids[j], **({"of": where[it[4]]} if it[4] is not None else {})}
        for j, it in enumerate(items)
        if it[3] is not None
    ]
    return (
        out_lines,
        out_rows,
        {"grasp_defects": planted, "missing_grasps": missing, "thinned_lines": thinned},
    )
