"""Synthetic grasp datasets written in the real on-disk formats (Cornell, Jacquard).

Scenes are procedural objects seen from above on a table plane: boxes, cylinders, L and T shapes,
mugs with handles and thin tools, several views (poses) per object. Each scene has a height map
(metres above the table) from which the depth, the mask and the shading of the RGB image all
follow, so they agree with each other. The depth is the table and object seen through each
dataset's real camera, tilted as in every real sample (``jacquard_depth``, ``cornell_points``).

Grasps are analytic and physically meaningful. A candidate (centre, angle) is kept when:
- the line through it along the opening axis crosses the object in one contiguous segment;
- the surface normals at both contact points lie within a friction cone around that axis
  (antipodal);
- both jaw rectangles, just outside the contacts, are free of the object;
- the opening (the segment plus a clearance on each side) is within the gripper's maximum.
Jacquard images carry many grasps, with jaw-size repeats like the real files; Cornell frames a
few positives and negatives (candidates that fail a test).

A chosen fraction of Jacquard images is deliberately defective in the paper's four ways (section
"Jacquard Dataset"): one-sided, implausible, sparse, orientation-dependent. Each is recorded in
``manifest.json``, so the AJD filter and the review queue have real work and a known answer.

Everything is deterministic for a seed. This module never imports the readers; the round-trip
tests do.
"""

from __future__ import annotations

import functools
import math
import os
import secrets
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gkdata.geometry import grasps_to_corners, normalize_angle
from gkdata.outputs import dumps

__all__ = [
    "SynthOptions",
    "SynthImage",
    "make_scene",
    "jacquard_depth",
    "cornell_points",
    "synth_dataset",
    "DEFECTS",
    "OBJECT_KINDS",
    "COMPRESSIONS",
]

DEFECTS = ("one_sided", "implausible", "sparse", "orientation_dependent")
OBJECT_KINDS = ("box", "cylinder", "l_shape", "t_shape", "mug", "tool")
MANIFEST_VERSION = "1.0"


@dataclass(frozen=True)
class SynthOptions:
    """What to generate.

    Args:
        fmt: ``cornell`` or ``jacquard``.
        n: number of images.
        out: output folder (created; must be empty or absent).
        seed: random seed; the same seed gives the same files.
        size: Jacquard image size in pixels (Cornell is always 640 x 480, the format's size).
        views: views (poses) per object.
        defect_fraction: Jacquard share of images planted with one of the four defects.
        max_opening: gripper's maximum opening, as a fraction of the image width.
        compression: ``format`` writes PNGs deflated and depth TIFFs LZW-compressed, as the real
            files are; ``none`` writes stored PNGs and uncompressed TIFFs (valid files of the same
            formats, the readers take them unchanged; Jacquard: ~7x the disk, under half the time to write).
    """

    fmt: str
    n: int
    out: str
    seed: int = 0
    size: int = 1024
    views: int = 5
    defect_fraction: float = 0.3
    max_opening: float = 0.2
    compression: str = "format"


@dataclass
class SynthImage:
    """One generated image and its ground truth (what the readers must give back)."""

    key: str
    object_id: str
    kind: str
    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    grasps: np.ndarray
    neg_grasps: np.ndarray
    defect: str | None = None
    stereo_depth: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)


# -- shapes --------------------------------------------------------------------------------------


def _poly(points: list[tuple[float, float]], cx: float, cy: float, angle: float, scale: float) -> np.ndarray:
    p = np.asarray(points, np.float64) * scale
    c, s = math.cos(angle), math.sin(angle)
    rot = p @ np.array([[c, s], [-s, c]])
    return rot + [cx, cy]


def _draw_shape(
    kind: str, h: int, w: int, rng: np.random.Generator, scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """(mask uint8 0/1, height map float32 metres) of one object at a random pose."""
    cx = rng.uniform(0.38, 0.62) * w
    cy = rng.uniform(0.38, 0.62) * h
    angle = rng.uniform(-math.pi, math.pi)
    mask = np.zeros((h, w), np.uint8)
    height = np.zeros((h, w), np.float32)
    top = float(rng.uniform(0.03, 0.12))
    shift = 4  # sub-pixel vertices (1/16 px)

    def fill(poly: np.ndarray, value: int = 1) -> None:
        cv2.fillPoly(
            mask, [np.round(poly * (1 << shift)).astype(np.int32)], value, lineType=cv2.LINE_8, shift=shift
        )

    if kind == "box":
        a, b = rng.uniform(0.6, 1.0), rng.uniform(0.3, 0.6)
        fill(_poly([(-a, -b), (a, -b), (a, b), (-a, b)], cx, cy, angle, scale))
        height[mask > 0] = top
    elif kind == "cylinder":
        r = rng.uniform(0.3, 0.45) * scale
        cv2.circle(mask, (int(round(cx * 16)), int(round(cy * 16))), int(round(r * 16)), 1, -1, shift=4)
        height[mask > 0] = top
    elif kind == "l_shape":
        t = rng.uniform(0.25, 0.4)
        fill(
            _poly(
                [
                    (-0.8, -0.8),
                    (0.8, -0.8),
                    (0.8, -0.8 + t * 2),
                    (-0.8 + t * 2, -0.8 + t * 2),
                    (-0.8 + t * 2, 0.8),
                    (-0.8, 0.8),
                ],
                cx,
                cy,
                angle,
                scale,
            )
        )
        height[mask > 0] = top
    elif kind == "t_shape":
        t = rng.uniform(0.2, 0.35)
        fill(
            _poly(
                [
                    (-0.9, -0.8),
                    (0.9, -0.8),
                    (0.9, -0.8 + 2 * t),
                    (t, -0.8 + 2 * t),
                    (t, 0.9),
                    (-t, 0.9),
                    (-t, -0.8 + 2 * t),
                    (-0.9, -0.8 + 2 * t),
                ],
                cx,
                cy,
                angle,
                scale,
            )
        )
        height[mask > 0] = top
    elif kind == "mug":
        r = rng.uniform(0.3, 0.42) * scale
        hx = cx + math.cos(angle) * r * 1.15
        hy = cy + math.sin(angle) * r * 1.15
        cv2.ellipse(
            mask,
            (int(round(hx * 16)), int(round(hy * 16))),
            (int(r * 0.45 * 16), int(r * 0.28 * 16)),
            math.degrees(angle),
            0,
            360,
            1,
            max(2, int(r * 0.12)) * 16 // 16,
            shift=4,
        )
        handle = mask.copy()
        cv2.circle(mask, (int(round(cx * 16)), int(round(cy * 16))), int(round(r * 16)), 1, -1, shift=4)
        body = (mask > 0) & ~(handle > 0)
        height[mask > 0] = top * 0.8
        height[body] = top
    elif kind == "tool":
        a, b = rng.uniform(0.8, 1.1), rng.uniform(0.06, 0.12)
        fill(
            _poly(
                [
                    (-a, -b),
                    (a * 0.3, -b),
                    (a * 0.3, -b * 2.2),
                    (a, -b * 2.2),
                    (a, b * 2.2),
                    (a * 0.3, b * 2.2),
                    (a * 0.3, b),
                    (-a, b),
                ],
                cx,
                cy,
                angle,
                scale,
            )
        )
        height[mask > 0] = min(top, 0.03)
    else:
        raise ValueError(f"unknown object kind {kind!r}")
    return mask, height


# -- grasps --------------------------------------------------------------------------------------


def _pixel(coord: np.ndarray, size: int) -> np.ndarray:
    """Nearest pixel index of ``coord``, clamped into [0, size - 1] (np.clip costs ~40 us a call)."""
    i = np.rint(coord).astype(np.int64)
    np.maximum(i, 0, out=i)
    np.minimum(i, size - 1, out=i)
    return i


def _run_length(on: np.ndarray) -> np.ndarray:
    """Per row, the number of leading True values (the whole row's length if all are)."""
    n = np.argmin(on, axis=1)
    n[on.all(axis=1)] = on.shape[1]
    return n


def _any_on_outside(
    on: np.ndarray, mid: int, shift: np.ndarray, reach: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """Per row of ``on`` (m, S): is any sample k with |k - mid - shift| <= reach, k < lo or k > hi,
    True? The window is an interval: its ends are found from the rounded bounds and checked with
    the same float comparison, then the True samples are counted by prefix sums (the same answer
    as testing every sample, without the (m, S) window arrays)."""
    m, n = on.shape

    def within(k: np.ndarray) -> np.ndarray:
        return np.abs((k - mid).astype(np.float64) - shift) <= reach

    k0 = np.ceil(mid + shift - reach).astype(np.int64)  # off by at most one from rounding
    k0 = np.where(within(k0 - 1), k0 - 1, k0)
    k0 = np.where(within(k0), k0, k0 + 1)
    k1 = np.floor(mid + shift + reach).astype(np.int64)
    k1 = np.where(within(k1 + 1), k1 + 1, k1)
    k1 = np.where(within(k1), k1, k1 - 1)
    k0, k1 = np.maximum(k0, 0), np.minimum(k1, n - 1)
    prefix = np.zeros((m, n + 1), np.int32)
    np.cumsum(on, axis=1, out=prefix[:, 1:])
    rows = np.arange(m)

    def count(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # True samples in [a, b] (0 if b < a)
        a_, b_ = np.clip(a, 0, n), np.clip(b + 1, 0, n)
        return np.where(b >= a, prefix[rows, b_] - prefix[rows, a_], 0)

    return (count(k0, np.minimum(lo - 1, k1)) > 0) | (count(np.maximum(hi + 1, k0), k1) > 0)


@functools.lru_cache(maxsize=8)
def _jaw_samples(jaw: float) -> tuple[np.ndarray, np.ndarray]:
    """The 5 x 3 sample offsets of a jaw rectangle (along the jaw, across it), flattened; read-only."""
    a, b = np.meshgrid(np.linspace(-jaw / 2, jaw / 2, 5), np.array([-1.0, 0.0, 1.0]), indexing="ij")
    a, b = a.reshape(-1), b.reshape(-1)
    a.flags.writeable = b.flags.writeable = False
    return a, b


def _sample_grasps(
    mask: np.ndarray,
    rng: np.random.Generator,
    *,
    count: int,
    max_opening: float,
    jaw: float,
    clearance: float,
    friction_deg: float = 25.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Antipodal grasps on ``mask`` (vectorised over candidates); returns (good (N, 5), bad (M, 5)),
    ``bad`` being candidates that fail one test (negatives for Cornell)."""
    h, w = mask.shape
    nz = cv2.findNonZero(mask)  # row-major like np.nonzero, ~5x faster
    if nz is None:
        return np.zeros((0, 5), np.float32), np.zeros((0, 5), np.float32)
    nz = nz.reshape(-1, 2)
    xs, ys = nz[:, 0], nz[:, 1]
    m = count * 6
    pick = rng.integers(0, len(xs), m)
    c = np.stack([xs[pick], ys[pick]], 1).astype(np.float64) + rng.uniform(-0.4, 0.4, (m, 2))
    theta = rng.uniform(-math.pi / 2, math.pi / 2, m)
    u = np.stack([np.cos(theta), np.sin(theta)], 1)
    v = np.stack([-np.sin(theta), np.cos(theta)], 1)
    half = max_opening / 2 + jaw
    steps = np.arange(-half, half + 0.5, 0.5)  # (S,)
    # x and y as separate (m, S) arrays: numpy's inner loops then run over S, not over a trailing
    # axis of 2 (the (m, S, 2) form took 3x as long for the same values)
    ptx = c[:, 0:1] + steps[None, :] * u[:, 0:1]
    pty = c[:, 1:2] + steps[None, :] * u[:, 1:2]
    flat = mask.reshape(-1)
    inside_img = (ptx >= 0) & (ptx <= w - 1) & (pty >= 0) & (pty <= h - 1)
    # the samples' flat pixel indices, rounded in float64 (exact): inside the image no clamp is
    # needed, and the samples outside it are not looked up (index 0, then masked off)
    fidx = np.rint(pty)
    fidx *= w
    fidx += np.rint(ptx)
    fidx *= inside_img
    on = flat[fidx.astype(np.intp)] > 0
    on &= inside_img  # (m, S)
    mid = len(steps) // 2
    # contiguous run through the centre sample: samples on the object going left (incl. centre)
    # and going right, up to the first one off it
    left_off, right_off = _run_length(on[:, mid::-1]), _run_length(on[:, mid:])
    dl = (left_off - 0.5) * 0.5  # distance from centre to the left contact, px
    dr = (right_off - 0.5) * 0.5
    seg = dl + dr
    # the rest of the line within the opening must be off the object (one segment only): no
    # sample on it in the window |k - mid - shift| <= reach, left of the run's first off sample
    # (lo) or right of its last (hi)
    lo = mid - left_off
    hi = mid + right_off
    extra = _any_on_outside(on, mid, ((dr - dl) / 2) / 0.5, (seg / 2 + clearance + jaw) / 0.5, lo, hi)
    opening = seg + 2 * clearance
    gc = c + ((dr - dl) / 2)[:, None] * u
    # antipodal: normals at the contacts (gradient of the blurred mask) within the friction cone;
    # the gradient is computed in the object's bounding box (it is zero farther out)
    pad = 8
    y0, y1 = max(0, int(ys.min()) - pad), min(h, int(ys.max()) + pad + 1)
    x0, x1 = max(0, int(xs.min()) - pad), min(w, int(xs.max()) + pad + 1)
    soft = cv2.GaussianBlur(mask[y0:y1, x0:x1].astype(np.float32), (0, 0), 1.5)
    gx = cv2.Sobel(soft, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(soft, cv2.CV_32F, 0, 1, ksize=3)
    cos_ok = math.cos(math.radians(friction_deg))
    ok_normals = np.ones(m, bool)
    for sign, d in ((-1, dl), (1, dr)):
        sd = sign * d
        qx = _pixel(c[:, 0] + sd * u[:, 0] - x0, x1 - x0)  # the contact point on this side
        qy = _pixel(c[:, 1] + sd * u[:, 1] - y0, y1 - y0)
        nx, ny = gx[qy, qx].astype(np.float64), gy[qy, qx].astype(np.float64)
        norm = np.sqrt(nx * nx + ny * ny)
        scale = np.maximum(norm, 1e-9)
        # outward normal = -gradient / |gradient| (the mask gradient points inward), dotted with u
        ok_normals &= (norm > 1e-6) & (((-nx / scale) * u[:, 0] + (-ny / scale) * u[:, 1]) * sign > cos_ok)
    # jaw rectangles (jaw x 2 px thick, just outside the contacts) must be free: 2 x 5 x 3 samples each
    a, b = _jaw_samples(jaw)
    jaw_free = np.ones(m, bool)
    for sign in (-1, 1):
        centre = gc + (sign * (opening / 2))[:, None] * u  # (m, 2)
        qx = centre[:, 0:1] + a[None, :] * v[:, 0:1] + b[None, :] * u[:, 0:1]  # (m, 15)
        qy = centre[:, 1:2] + a[None, :] * v[:, 1:2] + b[None, :] * u[:, 1:2]
        jaw_free &= ~(flat[_pixel(qy, h) * w + _pixel(qx, w)] > 0).any(axis=1)
    inside = (gc[:, 0] > jaw) & (gc[:, 0] < w - 1 - jaw) & (gc[:, 1] > jaw) & (gc[:, 1] < h - 1 - jaw)
    fits = (opening <= max_opening) & (seg > 2)
    good = fits & ~extra & ok_normals & jaw_free & inside
    g = np.stack([gc[:, 0], gc[:, 1], opening, np.full(m, jaw), theta], 1).astype(np.float32)
    g[:, 4] = normalize_angle(g[:, 4])
    bad = ~good & inside & (seg > 2)
    return g[good][:count], g[bad][: max(1, count // 2)]


# -- camera noise (Cornell) ----------------------------------------------------------------------

# The real Cornell frames come from a camera: the high-frequency residual (image minus a 5 x 5,
# sigma 1.5 Gaussian blur) in their flat areas has a standard deviation of about 1.5 / 1.9 / 3.0
# grey levels in R / G / B (tests/test_synth.py measures it on the real samples). Without it the
# synthetic frames' PNGs were 17 KB against ~390 KB and decoded 5x faster than the real ones.
CAMERA_NOISE_RGB = (1.6, 2.0, 3.2)  #: sigma of the added white noise per channel, grey levels


def _camera_noise(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``rgb`` with the sensor noise of the real Cornell frames (a new uint8 array)."""
    noisy = rng.standard_normal(rgb.shape, dtype=np.float32)
    noisy *= np.asarray(CAMERA_NOISE_RGB, np.float32)
    noisy += rgb
    np.clip(noisy, 0, 255, out=noisy)
    return np.rint(noisy, out=noisy).astype(np.uint8)


# -- one scene -----------------------------------------------------------------------------------

# The tables, as the real samples show them (tests/test_synth.py measures both):
# - Jacquard: the same grey concrete floor in every real image, RGB ~(183.5, 183.5, 183.0),
#   achromatic, under the same light: a sigma-24 px blur of a 1024 px image is a smooth field,
#   ~175 + 22 x + 6 y - 9 y^2 - 8 x y (x, y in [0, 1]; std 5.8-6.6 levels), around which the
#   floor is mottled (std ~2 at that scale), finely textured (the band between sigma 3 and 24:
#   0.85-1.2) and grainy (the residual of a sigma-1 blur: 0.70-0.79). One floor texture per
#   dataset (seed and size), 1.5 times the image size (9 MB at 1024 px); each image shows a part
#   of it at a random offset, under the fixed light.
# - Cornell: the white board under the lab's lights, median RGB 220-236, 206-222, 204-223 over
#   the 17 real frames, brighter to the right and to the bottom (the row and column means rise by
#   ~15 and ~20 levels over the board). One board per background frame; each frame shows its
#   mapped background's board with the object on it, as the real frames and backgrounds do
#   (backgroundMapping.txt), and its own camera noise.
JACQUARD_LIGHT = (174.9, 21.7, 6.5, -0.6, -9.1, -8.1)  #: 1, x, y, x^2, y^2, x y (fitted, mean of the samples)
_FLOORS: dict[tuple[int, int], np.ndarray] = {}
_LIGHTS: dict[int, np.ndarray] = {}
_BOARDS: dict[int, np.ndarray] = {}


def _noise_field(
    rng: np.random.Generator, cells: tuple[int, int], size: tuple[int, int], std: float
) -> np.ndarray:
    """A smooth random field: ``cells`` (rows, cols) of white noise, cubic-upsampled to ``size``
    (h, w), scaled to ``std``."""
    f = cv2.resize(
        rng.standard_normal(cells, dtype=np.float32), (size[1], size[0]), interpolation=cv2.INTER_CUBIC
    )
    f *= np.float32(std / max(float(f.std()), 1e-6))
    return f


def _floor(seed: int, size: int) -> np.ndarray:
    """The dataset's Jacquard floor texture: (1.5 size, 1.5 size) float32 grey levels around 0,
    built once per process."""
    key = (seed, size)
    if key not in _FLOORS:
        rng = np.random.default_rng([seed, 0xF1])
        n = size + size // 2
        # mottling and texture: 10 and 48 cells per image side (~100 and ~21 px at 1024 px)
        g = _noise_field(rng, (max(4, n * 10 // size),) * 2, (n, n), 2.6)
        g += _noise_field(rng, (max(8, n * 48 // size),) * 2, (n, n), 0.8)
        g += rng.standard_normal((n, n), dtype=np.float32) * np.float32(0.78)
        _FLOORS.clear()  # one dataset at a time: keep one floor
        _FLOORS[key] = g
    return _FLOORS[key]


def _light(size: int) -> np.ndarray:
    """JACQUARD_LIGHT over a (size, size) image, float32."""
    if size not in _LIGHTS:
        t = (np.arange(size, dtype=np.float32) + 0.5) / size
        x, y = t[None, :], t[:, None]
        c = JACQUARD_LIGHT
        _LIGHTS.clear()
        _LIGHTS[size] = (c[0] + c[1] * x + c[2] * y + c[3] * x * x + c[4] * y * y + c[5] * x * y).astype(
            np.float32
        )
    return _LIGHTS[size]


def _floor_view(seed: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """A (size, size, 3) uint8 RGB view of the dataset's floor at an offset drawn from ``rng``,
    under the fixed light."""
    y, x = rng.integers(0, size // 2 + 1, 2)
    g = cv2.add(_floor(seed, size)[y : y + size, x : x + size], _light(size))
    grey = cv2.convertScaleAbs(g)  # rounded and saturated to uint8 (the floor is > 0)
    blue = cv2.convertScaleAbs(g, beta=-0.4)  # blue a shade lower, as the real floor's
    return cv2.merge([grey, grey, blue])


def _board(b: int) -> np.ndarray:
    """Cornell background ``b``'s white board, (480, 640, 3) uint8 without camera noise."""
    if b not in _BOARDS:
        rng = np.random.default_rng([b, 7])
        h, w = 480, 640
        v, u = np.mgrid[0:h, 0:w].astype(np.float32)
        light = (u / w - 0.5) * np.float32(rng.uniform(35, 50)) + (v / h - 0.5) * np.float32(
            rng.uniform(15, 30)
        )
        light += _noise_field(rng, (6, 8), (h, w), 3.0)
        base = np.array([221.5, 208.5, 207.0], np.float32) + rng.normal(0, 1.5, 3).astype(np.float32)  # RGB
        _BOARDS[b] = np.clip(np.rint(base + light[..., None]), 0, 255).astype(np.uint8)
    return _BOARDS[b]


def _shade(mask: np.ndarray, height: np.ndarray, rng: np.random.Generator, table: np.ndarray) -> np.ndarray:
    """RGB of a scene, drawn on the ``table`` image (the caller's own array; returned): the object
    in its colour lit from the upper left by the slope of its height map, and a soft shadow beside
    it. The per-pixel work beyond the table is done in the object's
    bounding box (plus the blur and shadow margins)."""
    h, w = mask.shape
    img = table
    colour = np.array(rng.uniform(20, 235, 3), np.float32)
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows):
        cols = np.flatnonzero(mask.any(axis=0))
        pad = 20  # > 3 sigma of the shadow blur, + its 6 px offset
        y0, y1 = max(0, rows[0] - pad), min(h, rows[-1] + pad + 1)
        x0, x1 = max(0, cols[0] - pad), min(w, cols[-1] + pad + 1)
        m2 = mask[y0:y1, x0:x1] > 0
        sub = img[y0:y1, x0:x1].astype(np.float32)
        bh, bw = m2.shape
        # light from the upper left: shade by the height map's slope
        soft = cv2.GaussianBlur(np.ascontiguousarray(height[y0:y1, x0:x1], np.float32), (0, 0), 1.2)
        gx = cv2.Sobel(soft, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(soft, cv2.CV_32F, 0, 1, ksize=3)
        light = np.clip(1.0 - 25.0 * (gx + gy), 0.6, 1.3)
        # numpy broadcasts over a trailing axis of 3 ~20x slower than over rows: the per-pixel
        # products are made per channel and merged, the shadow factor repeated along the rows
        lit = cv2.merge([light * c for c in colour])  # colour x light, (bh, bw, 3)
        cv2.copyTo(lit, m2.view(np.uint8), sub)  # on the object's pixels
        # a soft shadow beside the object (the mask shifted 6 px down-right, blurred)
        shifted = np.zeros(m2.shape, np.float32)
        shifted[6:, 6:] = m2[:-6, :-6]
        shadow = cv2.GaussianBlur(shifted, (0, 0), 4)
        shadow[m2] = 0.0
        sub.reshape(bh, bw * 3)[...] *= np.repeat(1 - 0.25 * shadow, 3, axis=1)
        img[y0:y1, x0:x1] = cv2.convertScaleAbs(sub)  # round and saturate; sub >= 0
    return img


# -- cameras --------------------------------------------------------------------------------------
# Both datasets see the table obliquely, the same way in every real sample (tests/test_synth.py
# measures these constants on them and skips without them).
#
# Jacquard: the perfect depth is the z depth of a table tilted about the image x axis. It is
# constant along each row, and its inverse is linear in the row: 1 / z = A + B (v + 0.5) / H, with
# A, B below the same to 1e-6 in all 10 real samples (top row 1.5743 m, bottom row 1.4324 m; the
# fit's largest error is 0.2 mm). A point h above the table on a pixel's ray has z = z_table (1 - h / D),
# D the camera's distance to the table (1.5 m: the fit gives 1.5000 m at the image centre).
JACQUARD_TABLE_INV_DEPTH = (0.635190, 0.062996)
JACQUARD_CAMERA_DISTANCE = 1.5
# Cornell: the depth readers take is the Euclidean range of each PCD point, in the robot-base frame
# the points are written in, not from the camera. A pinhole camera (f = 580 px, centre (320, 240))
# whose table plane has the normal n = (sin roll, sin tilt cos roll, cos tilt cos roll) at
# distance D, and a base origin at ``base`` (camera coordinates, metres), reproduces the real
# GG-CNN range images over the white board to a median of 0.6 mm (fitted by least squares on
# pcd0100d.tiff's 159k board pixels; range 0.80 m at the bottom to 1.55 m at the top, against a
# flat 0.7 m before this model).
CORNELL_CAMERA = {
    "f": 580.0,
    "tilt": 0.6715,
    "roll": 0.1031,
    "distance": 0.7806,
    "base": (-0.2262, 0.7331, 0.1598),
}


def jacquard_depth(height: np.ndarray) -> np.ndarray:
    """Jacquard perfect depth (float32 metres) of a height map (metres above the table)."""
    a, b = JACQUARD_TABLE_INV_DEPTH
    h = height.shape[0]
    table = (1.0 / (a + b * (np.arange(h, dtype=np.float64) + 0.5) / h)).astype(np.float32)[:, None]
    # table (1 - height / D) as height (-table / D) + table, in float32 (the table rows exact)
    depth = np.multiply(height, -table / np.float32(JACQUARD_CAMERA_DISTANCE), dtype=np.float32)
    depth += table
    return depth


_CORNELL_RAYS: dict[str, np.ndarray] = {}


def _cornell_rays() -> dict[str, np.ndarray]:
    """CORNELL_CAMERA's per-pixel constants, computed once: the rays (H W, 3) with z = 1 in the
    PCD frame's axes (rotated by _ROT), 1 / (n . ray), |ray|^2 and ray . base (H, W), float64."""
    if not _CORNELL_RAYS:
        c = CORNELL_CAMERA
        h, w = 480, 640
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        ray = np.stack([(u - w / 2) / c["f"], (v - h / 2) / c["f"], np.ones_like(u)], -1)
        t, r = c["tilt"], c["roll"]
        normal = np.array([math.sin(r), math.sin(t) * math.cos(r), math.cos(t) * math.cos(r)])
        base = np.asarray(c["base"], np.float64)
        _CORNELL_RAYS.update(
            inv_ndr=1.0 / (ray @ normal),
            rr=(ray * ray).sum(-1),
            ro=ray @ base,
            oo=np.array(base @ base),
            ray_pcd=(ray @ _ROT.T).reshape(-1, 3),
            base_pcd=base @ _ROT.T,
        )
    return _CORNELL_RAYS


def cornell_points(height: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(camera z (H, W) float64 metres, range from the robot base (H, W) float32 metres) of a
    640 x 480 Cornell height map under CORNELL_CAMERA: the point of pixel (u, v) is z times its
    ray ((u - 320) / f, (v - 240) / f, 1), on the table plane lifted by the height."""
    k = _cornell_rays()
    if height.shape != k["rr"].shape:
        raise ValueError(f"cornell height maps are 480 x 640, got {height.shape}")
    z = (CORNELL_CAMERA["distance"] - height.astype(np.float64)) * k["inv_ndr"]
    # |z ray - base|^2 = z (z |ray|^2 - 2 ray . base) + |base|^2, without the (H, W, 3) points
    sq = z * k["rr"]
    sq -= 2.0 * k["ro"]
    sq *= z
    sq += k["oo"]
    return z, np.sqrt(sq).astype(np.float32)


def _scene(
    kind: str,
    *,
    size: tuple[int, int],
    rng: np.random.Generator,
    table: np.ndarray,
    grasp_count: int,
    max_opening: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rgb (H, W, 3) uint8, height (H, W) float32 m above the table, mask (H, W) uint8 0/1,
    grasps (N, 5), negatives (M, 5)). ``table``: the (H, W, 3) uint8 image the object lies on, drawn
    on in place (a fresh array: the cached Cornell boards are passed as copies)."""
    w, h = size
    scale = min(w, h) * rng.uniform(0.12, 0.2)
    mask, height = _draw_shape(kind, h, w, rng, scale)
    rgb = _shade(mask, height, rng, table)
    jaw = max(4.0, min(w, h) * 0.02)
    good, bad = _sample_grasps(
        mask, rng, count=grasp_count, max_opening=max_opening * w, jaw=jaw, clearance=max(2.0, 0.006 * w)
    )
    return rgb, height, mask, good, bad


def make_scene(
    kind: str,
    *,
    size: tuple[int, int],
    rng: np.random.Generator,
    camera: str = "jacquard",
    grasp_count: int,
    max_opening: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rgb (H, W, 3) uint8, depth (H, W) float32 m, mask (H, W) uint8 0/1, grasps (N, 5), negatives (M, 5)).

    ``camera``: ``jacquard`` (z depth, :func:`jacquard_depth`, on seed 0's floor; ``size`` square)
    or ``cornell`` (range from the robot base, :func:`cornell_points`, on background 0's board;
    ``size`` (640, 480))."""
    if camera == "jacquard":
        if size[0] != size[1]:
            raise ValueError(f"jacquard scenes are square, got size {size}")
        table = _floor_view(0, size[0], rng)
    elif camera == "cornell":
        if tuple(size) != (640, 480):
            raise ValueError(f"cornell scenes are 640 x 480, got size {size}")
        table = _board(0).copy()  # the cached board stays clean
    else:
        raise ValueError(f"camera must be jacquard or cornell, got {camera!r}")
    rgb, height, mask, good, bad = _scene(
        kind, size=size, rng=rng, table=table, grasp_count=grasp_count, max_opening=max_opening
    )
    depth = jacquard_depth(height) if camera == "jacquard" else cornell_points(height)[1]
    return rgb, depth, mask, good, bad


def _defect(kind: str, g: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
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


def _object_id(rng: np.random.Generator, short: bool) -> str:
    h = "".join(f"{b:02x}" for b in rng.integers(0, 256, 16))
    return h[:31] if short else h


# -- writers --------------------------------------------------------------------------------------

COMPRESSIONS = ("format", "none")
# "format" writes what the real files hold (their headers read with tests/test_synth.py's checks):
# - Jacquard PNGs: libpng's adaptive row filters, as the real files have them. Writing without
#   filters is ~3x faster on these scenes, but the files then also decode ~1.5x faster than real
#   ones, which flatters any loader that re-decodes them (bench_feed's GG-CNN-style baseline went
#   from 45 to 70 samples/s): so only "none" (stored) skips them. The real files are deflated at
#   a high zlib level (header FLEVEL 3); level 1 gives the same pixels and filter choice, files
#   ~1.8x bigger, 3x faster to write (5.2 against 15.4 ms for a 512 px image at level 9).
# - Cornell PNGs: the Sub filter on every row, at the fastest level, as every real Cornell frame
#   and background.
# - Jacquard depth TIFFs: LZW without a predictor, as the real files (OpenCV's default for float
#   LZW is the floating-point predictor: other bytes, and 1.3x the time to write).
# "none" writes stored PNGs and uncompressed TIFFs (any reader takes both).
_PNG_PARAMS = {
    "format": [cv2.IMWRITE_PNG_COMPRESSION, 1],
    "none": [cv2.IMWRITE_PNG_COMPRESSION, 0, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE],
}
_CORNELL_PNG_PARAMS = {
    "format": [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB],
    "none": _PNG_PARAMS["none"],
}
_TIFF_PARAMS = {
    "format": [
        cv2.IMWRITE_TIFF_COMPRESSION,
        cv2.IMWRITE_TIFF_COMPRESSION_LZW,
        cv2.IMWRITE_TIFF_PREDICTOR,
        cv2.IMWRITE_TIFF_PREDICTOR_NONE,
    ],
    "none": [cv2.IMWRITE_TIFF_COMPRESSION, cv2.IMWRITE_TIFF_COMPRESSION_NONE],
}


def _write_png(path: Path, img: np.ndarray, compression: str = "format", *, cornell: bool = False) -> None:
    arr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
    if not cv2.imwrite(str(path), arr, (_CORNELL_PNG_PARAMS if cornell else _PNG_PARAMS)[compression]):
        raise OSError(f"{path}: could not write PNG")


def _write_tiff(path: Path, depth: np.ndarray, compression: str = "format") -> None:
    if not cv2.imwrite(str(path), np.ascontiguousarray(depth, np.float32), _TIFF_PARAMS[compression]):
        raise OSError(f"{path}: could not write TIFF")


def _jacquard_lines(g: np.ndarray, rng: np.random.Generator) -> tuple[list[str], np.ndarray]:
    """Grasp lines with jaw-size repeats, and the grasps exactly as the text says."""
    lines, rows = [], []
    g64 = g.astype(np.float64)
    # the random draws one grasp after the other (the stream stays that of the per-grasp loop this
    # was); the rounding of all jaw sizes in one call; Python floats for the text from then on
    factors = [rng.choice([0.5, 1.0, 1.5], int(rng.integers(1, 4)), replace=False) for _ in range(len(g64))]
    jaws = (
        np.round(np.concatenate(factors) * np.repeat(g64[:, 3], [len(f) for f in factors]), 4).tolist()
        if factors
        else []
    )
    k = 0
    for (x, y, w, _, t), f in zip(g64.tolist(), factors):
        deg = f"{math.degrees(t):.4f}"
        xs, ys, ws = f"{x:.5f}", f"{y:.5f}", f"{w:.1f}"
        base = f"{xs};{ys};{deg};{ws}"
        head = (float(xs), float(ys), float(ws))
        rad = math.radians(float(deg))
        for j in sorted(set(jaws[k : k + len(f)])):
            js = f"{j:.4f}"
            lines.append(f"{base};{js}")
            rows.append((*head, float(js), rad))
        k += len(f)
    arr = np.asarray(rows, np.float64).reshape(-1, 5)
    out = arr.astype(np.float32)
    out[:, 4] = normalize_angle(out[:, 4])
    return lines, out


def _cornell_text(g: np.ndarray, rng: np.random.Generator, *, nan_rect: bool) -> tuple[str, np.ndarray]:
    """4 corner lines per rectangle, random winding (p0->p1 stays the opening edge), CRLF with
    some LF, trailing spaces; optionally one rectangle with NaN corners (not in the truth)."""
    lines = []
    corners = grasps_to_corners(g).astype(np.float64)
    truth_rows = []
    for c in corners:
        if rng.random() < 0.5:
            c = c[[1, 0, 3, 2]]
        c = np.round(c, 3)
        for j, (x, y) in enumerate(c):
            lines.append(f"{x:g} {y:g}" + (" " if j < 3 else ""))
        truth_rows.append(c)
    if nan_rect:
        at = int(rng.integers(0, len(lines) // 4 + 1)) * 4
        lines[at:at] = ["NaN NaN ", "300 305 ", "321 305 ", "NaN NaN"]
    text = ""
    for ln in lines:
        text += ln + ("\n" if (rng.random() < 0.1) else "\r\n")
    from gkdata.geometry import corners_to_grasps

    truth = (
        corners_to_grasps(np.asarray(truth_rows, np.float32).reshape(-1, 4, 2))
        if truth_rows
        else np.zeros((0, 5), np.float32)
    )
    return text, truth


_ROT = np.array([[0.0, -1.0, 0.0], [-0.6, 0.0, -0.8], [0.8, 0.0, -0.6]])  # a rotation: robot-base-like axes


def _pcd_points(
    z: np.ndarray, depth_m: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The PCD rows of a frame: (points (N, 3) mm in a robot-base-like frame, rgb floats (N,),
    pixel indices (N,)), one per pixel where ``depth_m`` is finite. ``z``: the camera z of each
    pixel (:func:`cornell_points`). The points are moved to CORNELL_CAMERA's base origin and
    rotated by _ROT, so their Euclidean range, which readers take as depth, is the range from
    the base."""
    idx = np.flatnonzero(np.isfinite(depth_m.reshape(-1)))
    k = _cornell_rays()
    pts = k["ray_pcd"][idx] * z.reshape(-1)[idx, None]
    pts -= k["base_pcd"]
    pts *= 1000.0
    return pts, rng.uniform(4.0e6, 1.6e7, len(idx)), idx


def _pcd_format(pts: np.ndarray, rgbf: np.ndarray, idx: np.ndarray) -> bytes:
    """PCD v0.7 ASCII of :func:`_pcd_points`' points, packed colours and pixel indices (no random
    draws: the writer threads run it). Rows are ``"%.6f %.6f %.6f %.4e %d"``, formatted by array
    arithmetic (format_rows), ~4.5x faster than Python's %-formatting of 300k rows
    (benchmarks/bench_synth.py)."""
    body = format_rows(
        [("f", pts[:, 0], 6), ("f", pts[:, 1], 6), ("f", pts[:, 2], 6), ("e", rgbf, 4), ("d", idx, 0)]
    )
    head = (
        "# .PCD v.7 - Point Cloud Data file format\nVERSION .7\nFIELDS x y z rgb index\nSIZE 4 4 4 4 4\nTYPE F F F F U\n"
        f"COUNT 1 1 1 1 1\nWIDTH {len(idx)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(idx)}\nDATA ascii\n"
    )
    return head.encode() + body


def _digit_tables() -> dict[tuple[int, str], np.ndarray]:
    """Lookup tables of ``S{w}`` digit strings for 0 .. 10**w - 1 (w = 1, 2, 3): ``full`` with
    leading zeros; ``last`` (a number's last chunk) and ``inner`` (any other chunk) with the
    leading zeros as NUL bytes, ``inner`` all NUL for 0 and ``last`` keeping the final 0."""
    t = {}
    for w in (1, 2, 3):
        full = [f"{i:0{w}d}".encode() for i in range(10**w)]
        t[(w, "full")] = np.array(full, f"S{w}")
        t[(w, "last")] = np.array([f"{i:{w}d}".replace(" ", "\0").encode() for i in range(10**w)], f"S{w}")
        t[(w, "inner")] = np.array(
            [b"\0" * w] + [f"{i:{w}d}".replace(" ", "\0").encode() for i in range(1, 10**w)], f"S{w}"
        )
    return t


_DIGITS = _digit_tables()
_POW10 = 10.0 ** np.arange(
    -300, 301
)  # exact powers of ten where a float has them (pow() per element is slow)


def _int_segments(n: np.ndarray, width: int, *, pad: bool) -> list[np.ndarray]:
    """``S`` columns with the decimal digits of the non-negative int64 ``n`` (< 10**width), three
    per table lookup (integer division is the slow part). With ``pad`` the leading zeros are NUL
    bytes, which format_rows removes; the last digit is always shown."""
    k = -(-width // 3)
    top = width - 3 * (k - 1)
    chunks = []
    rest = n
    for _ in range(k - 1):
        rest, low = np.divmod(rest, 1000)
        chunks.append(low)
    chunks.append(rest)
    chunks.reverse()
    widths = [top] + [3] * (k - 1)
    if not pad:
        return [_DIGITS[(w, "full")][c] for w, c in zip(widths, chunks)]
    out = []
    zero_so_far = None
    for j, (w, c) in enumerate(zip(widths, chunks)):
        padded = _DIGITS[(w, "last" if j == k - 1 else "inner")][c]
        out.append(padded if zero_so_far is None else np.where(zero_so_far, padded, _DIGITS[(w, "full")][c]))
        zero_so_far = (c == 0) if zero_so_far is None else (zero_so_far & (c == 0))
    return out


def _scale10(v: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``v * 10**k`` for int arrays k within the float range's span (two table factors, each a
    power of ten that float64 holds: |k| up to ~640)."""
    a = np.clip(k, -300, 300)
    return v * _POW10[a + 300] * _POW10[np.clip(k - a, -300, 300) + 300]


def _const(text: bytes, n: int) -> np.ndarray:
    return np.broadcast_to(np.array(text, f"S{len(text)}"), (n,))


def format_rows(fields: list[tuple[str, np.ndarray, int]], sep: bytes = b" ", end: bytes = b"\n") -> bytes:
    """Text rows from columns, by array arithmetic: ``("f", v, d)`` is ``%.{d}f``, ``("e", v, d)``
    is ``%.{d}e`` (v > 0), ``("d", v, 0)`` is ``%d`` (v >= 0); all values finite. Matches
    Python's %-formatting except where the decimal rounding of a float sits within an ulp of a tie.
    Each row is a record of fixed-width byte fields; the padding NULs are dropped at the end."""
    n = len(fields[0][1])
    segs: list[np.ndarray] = []
    for j, (kind, v, d) in enumerate(fields):
        if j:
            segs.append(_const(sep, n))
        if kind == "f":
            v = np.asarray(v, np.float64)
            if n and not np.abs(v).max() * 10.0**d < 2.0**62:
                raise ValueError(
                    f"format_rows: %.{d}f of {np.abs(v).max():g} does not fit the int64 digit arithmetic"
                )
            scaled = np.rint(np.abs(v) * 10.0**d).astype(np.int64)
            ip, fp = np.divmod(scaled, 10**d)
            segs.append((np.signbit(v).astype(np.uint8) * np.uint8(ord("-"))).view("S1"))
            segs += _int_segments(ip, len(str(int(ip.max()))) if n else 1, pad=True)
            if d:
                segs.append(_const(b".", n))
                segs += _int_segments(fp, d, pad=False)
        elif kind == "e":
            v = np.asarray(v, np.float64)
            e = np.floor(np.log10(v)).astype(np.int64)
            for _ in range(2):  # log10 may be one off at a power of ten, and rounding may carry to 10.0
                m = np.rint(_scale10(v, d - e)).astype(np.int64)
                e = e + (m >= 10 ** (d + 1)) - (m < 10**d)
            lead, rest = np.divmod(np.rint(_scale10(v, d - e)).astype(np.int64), 10**d)
            segs += _int_segments(lead, 1, pad=False)
            if d:
                segs.append(_const(b".", n))
                segs += _int_segments(rest, d, pad=False)
            segs.append(_const(b"e", n))
            segs.append(np.where(e < 0, b"-", b"+").astype("S1"))
            hundreds, tens = np.divmod(np.abs(e), 100)  # at least two exponent digits, a third when needed
            segs.append(_DIGITS[(1, "inner")][hundreds])
            segs += _int_segments(tens, 2, pad=False)
        elif kind == "d":
            iv = np.asarray(v, np.int64)
            segs += _int_segments(iv, len(str(int(iv.max()))) if n else 1, pad=True)
        else:
            raise ValueError(f"unknown field kind {kind!r}")
    segs.append(_const(end, n))
    rec = np.empty(n, np.dtype([(f"f{j}", a.dtype) for j, a in enumerate(segs)]))
    for j, a in enumerate(segs):
        rec[f"f{j}"] = a
    flat = rec.view(np.uint8)
    return flat[flat != 0].tobytes()


def synth_dataset(
    opts: SynthOptions,
    *,
    progress: Callable[[int, int], None] | None = None,
    keep: bool = False,
    workers: int = 1,
) -> dict[str, Any]:
    """Write the dataset; returns the manifest (also written as ``manifest.json``). With ``keep``,
    the manifest's ``images`` entries also carry the SynthImage (for tests; memory grows with n).

    ``opts.out`` must be absent or an empty folder. A new folder appears only when its tree is
    complete: the tree is written into a hidden sibling (``.NAME.partial-PID-XXXX``) and renamed at
    the end. A run that fails or is interrupted (an exception, Ctrl-C) leaves no files: it removes
    the sibling, or empties the folder it was given. A killed process leaves the sibling.

    ``workers`` > 1 generates images in that many processes. Every image draws from its own
    random generator (seeded by its object and view), so the files are the same for any number of
    workers. The workers are spawned processes: a script that calls this with ``workers`` > 1
    must do so under ``if __name__ == "__main__":`` (Python's rule for spawned processes).
    """
    if opts.fmt not in ("cornell", "jacquard"):
        raise ValueError(f"unknown format {opts.fmt!r}; expected cornell or jacquard")
    if opts.n < 1:
        raise ValueError(f"-n must be at least 1, got {opts.n}")
    if opts.compression not in COMPRESSIONS:
        raise ValueError(
            f"unknown compression {opts.compression!r}; expected one of {', '.join(COMPRESSIONS)}"
        )
    if workers < 1:
        raise ValueError(f"--workers must be at least 1, got {workers}")
    if opts.views < 1:
        raise ValueError(f"--views must be at least 1, got {opts.views}")
    if opts.fmt == "jacquard" and not 64 <= opts.size <= 4096:
        raise ValueError(f"--size must be within 64..4096 px, got {opts.size}")
    if not 0.0 <= opts.defect_fraction <= 1.0:
        raise ValueError(f"--defects must be a share within 0..1, got {opts.defect_fraction}")
    if not 0.0 < opts.max_opening <= 1.0:
        raise ValueError(
            f"max_opening must be a share of the image width within (0, 1], got {opts.max_opening}"
        )
    out = Path(opts.out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: exists and is not empty")
    if out.exists():
        # an empty folder the caller made (perhaps the working directory): written in place; a
        # failed or interrupted run empties it again
        try:
            return _synth_tree(opts, progress, keep, workers)
        except BaseException:
            for child in list(out.iterdir()):
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child, ignore_errors=True)
                else:
                    child.unlink(missing_ok=True)
            raise
    # a new folder: the tree is written into a hidden sibling and renamed to ``out`` once
    # complete, so a failed or interrupted run leaves no tree that looks whole (a killed one
    # leaves the sibling, named as partial)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.parent / f".{out.name}.partial-{os.getpid()}-{secrets.token_hex(4)}"
    stage.mkdir()  # the permissions of a plain mkdir (tempfile.mkdtemp's would be 0700)
    try:
        manifest = _synth_tree(replace(opts, out=str(stage)), progress, keep, workers)
        os.rename(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return manifest


def _synth_tree(
    opts: SynthOptions, progress: Callable[[int, int], None] | None, keep: bool, workers: int
) -> dict[str, Any]:
    """synth_dataset's work, into the (new, empty) folder ``opts.out``."""
    out = Path(opts.out)
    rng = np.random.default_rng(opts.seed)
    n_objects = math.ceil(opts.n / opts.views)
    objects = []
    for o in range(n_objects):
        kind = (
            OBJECT_KINDS[o % len(OBJECT_KINDS)]
            if o < len(OBJECT_KINDS)
            else OBJECT_KINDS[int(rng.integers(len(OBJECT_KINDS)))]
        )
        objects.append((kind, _object_id(rng, short=rng.random() < 0.1), int(rng.integers(0, 2**31))))
    jobs = [(opts, i, *objects[i // opts.views], keep) for i in range(opts.n)]
    results: list[tuple[dict[str, Any], SynthImage | None]] = []
    if workers == 1 or opts.n < 2:

        def on_image(r: tuple[dict[str, Any], SynthImage | None]) -> None:
            results.append(r)
            if progress:
                progress(len(results), opts.n)

        _generate(jobs, on_image)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # spawn: forked children of a process that has used OpenCV's threads can deadlock in cv2
        # (no writer thread in the workers: with 2 processes on 2 cores it gained nothing, measured:
        # 15.1 against 15.4 ms per 512 px image with --compression format, 6.2 against 5.5 with none)
        with ProcessPoolExecutor(min(workers, opts.n), mp_context=mp.get_context("spawn")) as pool:
            chunk = max(1, min(16, opts.n // (workers * 8)))
            for res in pool.map(_one_image_job, jobs, chunksize=chunk):
                results.append(res)
                if progress:
                    progress(len(results), opts.n)
    images = [entry for entry, _ in results]
    if opts.fmt == "cornell":
        _write_cornell_extras(out, images, rng)
    manifest = {
        "format": "gkdata-synth-manifest",
        "format_version": MANIFEST_VERSION,
        "dataset": opts.fmt,
        "seed": opts.seed,
        "size": [640, 480] if opts.fmt == "cornell" else [opts.size, opts.size],
        "views": opts.views,
        "defect_fraction": opts.defect_fraction if opts.fmt == "jacquard" else 0.0,
        "compression": opts.compression,
        "images": images,
    }
    tmp = out / "manifest.json.tmp"
    tmp.write_text(dumps(manifest, indent=1))
    os.replace(tmp, out / "manifest.json")
    if keep:
        manifest["truth"] = [img for _, img in results]
    return manifest


#: threads that encode and write the files of the one-process path (each takes one image's files)
WRITE_THREADS = 2


def _generate(
    jobs: list[tuple[Any, ...]], on_image: Callable[[tuple[dict[str, Any], SynthImage | None]], Any]
) -> None:
    """Generate the images of ``jobs`` in order; the files of the last WRITE_THREADS images are
    encoded and written by threads while the next image is generated (OpenCV's encoders and file
    writes release the GIL). Returns when every file is written; a failed write (a full disk) is
    re-raised within the next WRITE_THREADS images."""
    from collections import deque
    from concurrent.futures import Future, ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=WRITE_THREADS, thread_name_prefix="gkdata-synth-write") as writer:
        pending: deque[Future[None]] = deque()
        try:
            for job in jobs:
                entry, img, write = _one_image(*job, write_now=False)
                while len(pending) >= WRITE_THREADS:
                    pending.popleft().result()
                pending.append(writer.submit(write))
                on_image((entry, img))
            while pending:
                pending.popleft().result()
        finally:
            for f in pending:
                f.cancel()


def _one_image_job(job: tuple[Any, ...]) -> tuple[dict[str, Any], SynthImage | None]:
    entry, img, _ = _one_image(*job)  # files written before it returns
    return entry, img


def _one_image(
    opts: SynthOptions, i: int, kind: str, obj: str, oseed: int, keep: bool, *, write_now: bool = True
) -> tuple[dict[str, Any], SynthImage | None, Callable[[], None]]:
    """Generate image ``i`` (of object ``obj``) and write its files; returns its manifest entry,
    the SynthImage (with ``keep``) and the function that writes the files. With ``write_now``
    false the files are not written yet: the caller runs that function (every random draw is
    made before it, so the files do not depend on when it runs)."""
    out = Path(opts.out)
    view = i % opts.views
    srng = np.random.default_rng([oseed, view])
    if opts.fmt == "jacquard":
        size = (opts.size, opts.size)
        rgb, height, mask, good, bad = _scene(
            kind,
            size=size,
            rng=srng,
            table=_floor_view(opts.seed, opts.size, srng),
            grasp_count=40,
            max_opening=opts.max_opening,
        )
        depth = jacquard_depth(height)
        defect = DEFECTS[int(srng.integers(len(DEFECTS)))] if srng.random() < opts.defect_fraction else None
        g = _defect(defect, good, mask, srng) if defect else good
        img, write = _write_jacquard(out, obj, view, rgb, depth, mask, g, srng, opts.compression)
        img.kind, img.defect = kind, defect
    else:
        rgb, height, mask, good, bad = _scene(
            kind,
            size=(640, 480),
            rng=srng,
            table=_board(_background_of(i)).copy(),
            grasp_count=6,
            max_opening=opts.max_opening * 1.6,
        )
        rgb = _camera_noise(
            rgb, np.random.default_rng([oseed, view, 1])
        )  # own stream: srng's draws unchanged
        z, depth = cornell_points(height)
        img, write = _write_cornell(
            out, 100 + i, obj, rgb, z, depth, mask, good[:6], bad[:4], srng, opts.compression
        )
        img.kind = kind
    if write_now:
        write()
    if keep and img.stereo_depth is not None:  # the readers' stereo depth: holes (-1) as NaN
        st = img.stereo_depth.copy()
        st[st <= 0] = np.nan
        img.stereo_depth = st
    entry = {
        "key": img.key,
        "object_id": img.object_id,
        "kind": img.kind,
        "view": view,
        "defect": img.defect,
        "grasps": int(len(img.grasps)),
        "neg_grasps": int(len(img.neg_grasps)),
        **img.meta,
    }
    return entry, (img if keep else None), write


# The real stereo depth is quantised: 161-216 distinct values in each of the 10 real 1024 px
# samples, the inverse depths spaced in multiples of 4.0875e-4 per metre (the smallest gap between
# two distinct values, the same to 0.05 % in every sample: tests/test_synth.py checks it)
STEREO_STEP = 4.0875e-4


# Where the real stereo depth has its -1 holes (tests/test_synth.py measures them): on the object
# and beside it (where one camera of the pair is occluded) far more than on the open table. In
# the 10 samples, 0-17 % of the object's pixels and 0-13 % of a 7 px ring around it (at 1024 px)
# are holes, against 0.02-0.28 % of the table 30 px or more away; 29-81 % of all holes lie on the
# object or its ring, except in the 3 views of one object that has none there.
STEREO_HOLE_SEEDS_TABLE = 0.00008  #: hole seeds per pixel anywhere (5 x 5 blobs: ~0.2 % of the image)
STEREO_HOLES_NEAR = (0.0, 0.15)  #: share of the object and its ring in holes, drawn per image


def _near_pixels(mask: np.ndarray, ring: int) -> np.ndarray:
    """Flat indices (ascending) of the pixels of a ``ring`` x ``ring`` dilation of ``mask`` (not
    empty), dilated in the object's bounding box plus the ring (the same pixels as a full-image
    dilation)."""
    h, w = mask.shape
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    r = ring // 2
    y0, y1 = max(0, rows[0] - r), min(h, rows[-1] + r + 1)
    x0, x1 = max(0, cols[0] - r), min(w, cols[-1] + r + 1)
    box = np.ascontiguousarray(mask[y0:y1, x0:x1], np.uint8)
    # border of zeros: the dilation must not see OpenCV's replicated edge where the box meets the image edge
    grown = cv2.dilate(box, np.ones((ring, ring), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    yy, xx = np.nonzero(grown)
    return (yy + y0) * w + (xx + x0)


def _stereo_depth(depth: np.ndarray, rng: np.random.Generator, mask: np.ndarray | None = None) -> np.ndarray:
    """Stereo depth as the real files have it: inverse depth quantised in STEREO_STEP levels with
    +-1 level of noise in 4 x 4 px patches (unbiased: floor(x + U(-0.5, 1.5))), -1 holes (5 x 5
    blobs: a few on the open table, and on the object ``mask`` and a ring around it a share drawn
    from STEREO_HOLES_NEAR) and rare outliers at 4.2 m (as shared/data/README.md describes; none of
    its 10 samples has one). Hole and outlier positions are drawn as indices, not as a full-image
    random field."""
    h, w = depth.shape
    # block matching errs in patches, not per pixel: the noise is drawn on a 4 x 4 px grid
    noise = rng.random(((h + 3) // 4, (w + 3) // 4), dtype=np.float32) * 2 - 0.5
    # in one float32 buffer instead of a temporary per operation (2.3 -> 0.7 ms at 512 px with the
    # holes below; the same values bit for bit for the float32 depth maps make_scene gives)
    k = np.float32(1.0 / STEREO_STEP)
    stereo = np.divide(k, depth, dtype=np.float32)
    if h % 4 == 0 and w % 4 == 0:  # each 4 x 4 block plus its noise value, without a full-size noise image
        rows = stereo.reshape(h // 4, 4, w)
        rows += np.repeat(noise, 4, axis=1)[:, None, :]  # contiguous rows: numpy's fast inner loop
    else:
        stereo += cv2.resize(noise, ((w + 3) // 4 * 4, (h + 3) // 4 * 4), interpolation=cv2.INTER_NEAREST)[
            :h, :w
        ]
    np.floor(stereo, out=stereo)  # the level
    cv2.max(stereo, 1.0, dst=stereo)  # at least level 1 (numpy's maximum is ~5x slower here)
    np.divide(k, stereo, out=stereo)
    # holes: the 5 x 5 squares around seed pixels, set by index (the same pixels as a 5 x 5
    # dilation of the seed image, without two full-image passes)
    seeds = rng.integers(0, h * w, int(rng.poisson(STEREO_HOLE_SEEDS_TABLE * h * w)))
    if mask is not None and mask.any():
        ring = max(3, round(15 * w / 1024)) | 1  # the object and 7 px around it, at 1024 px
        near = _near_pixels(mask, ring)
        cover = rng.uniform(*STEREO_HOLES_NEAR)
        # seeds of 5 x 5 blobs at density p cover 1 - exp(-25 p) of the area
        n = int(rng.poisson(-math.log1p(-cover) / 25.0 * len(near)))
        seeds = np.concatenate([seeds, near[rng.integers(0, len(near), n)]])
    r, c = np.divmod(seeds, w)
    d = np.arange(-2, 3)
    rr = np.repeat(r[:, None, None] + d[None, :, None], 5, axis=2).reshape(-1)
    cc = np.repeat(c[:, None, None] + d[None, None, :], 5, axis=1).reshape(-1)
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    stereo[rr[inside], cc[inside]] = -1.0
    stereo.reshape(-1)[rng.integers(0, h * w, int(rng.poisson(0.0005 * h * w)))] = (
        4.2  # outliers, as the real stereo depth has
    )
    return stereo


def _write_jacquard(
    out: Path,
    obj: str,
    view: int,
    rgb: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    g: np.ndarray,
    rng: np.random.Generator,
    compression: str = "format",
) -> tuple[SynthImage, Callable[[], None]]:
    """The image's stereo depth and grasp lines (drawn from ``rng`` now) and the function that
    writes its five files."""
    folder = out / obj
    folder.mkdir(exist_ok=True)  # several workers may race to create it: exist_ok
    key = f"{view}_{obj}"
    stereo = _stereo_depth(depth, rng, mask)
    lines, truth = _jacquard_lines(g, rng)
    p = folder / key
    mask255 = mask * 255

    def write() -> None:
        _write_png(Path(f"{p}_RGB.png"), rgb, compression)
        _write_png(Path(f"{p}_mask.png"), mask255, compression)
        _write_tiff(Path(f"{p}_perfect_depth.tiff"), depth, compression)
        _write_tiff(Path(f"{p}_stereo_depth.tiff"), stereo, compression)
        Path(f"{p}_grasps.txt").write_bytes(("\r\n".join(lines) + ("\r\n" if lines else "")).encode())

    # stereo_depth holds the file's values here; _one_image turns them into the readers' (holes NaN)
    # only for the images it keeps
    return SynthImage(
        key,
        obj,
        "",
        rgb,
        depth,
        mask,
        truth,
        np.zeros((0, 5), np.float32),
        stereo_depth=stereo,
        meta={"lines": len(lines)},
    ), write


def _write_cornell(
    out: Path,
    num: int,
    obj: str,
    rgb: np.ndarray,
    z: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    good: np.ndarray,
    bad: np.ndarray,
    rng: np.random.Generator,
    compression: str = "format",
) -> SynthImage:
    folder = out / f"{num // 100:02d}"
    folder.mkdir(exist_ok=True)
    key = f"pcd{num:04d}"
    d = depth.astype(np.float32).copy()
    d[rng.random(d.shape) < 0.02] = np.nan  # pixels without a point
    d[cv2.morphologyEx(mask, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0] = np.nan  # object edges
    nan_rect = rng.random() < 0.15
    pos_text, pos = _cornell_text(good, rng, nan_rect=nan_rect)
    empty_neg = rng.random() < 0.15
    neg_text, neg = (
        ("", np.zeros((0, 5), np.float32)) if empty_neg else _cornell_text(bad, rng, nan_rect=False)
    )
    points = _pcd_points(z, d, rng)  # the draws now; the text (~3/4 of a frame's time) in the writer

    def write() -> None:
        _write_png(folder / f"{key}r.png", rgb, compression, cornell=True)
        (folder / f"{key}cpos.txt").write_bytes(pos_text.encode())
        (folder / f"{key}cneg.txt").write_bytes(neg_text.encode())
        (folder / f"{key}.txt").write_bytes(_pcd_format(*points))

    return SynthImage(
        key, obj, "", rgb, d, mask, pos, neg, meta={"nan_rectangle": nan_rect, "empty_cneg": empty_neg}
    ), write


CORNELL_BACKGROUNDS = 2


def _background_of(i: int) -> int:
    """The background frame of Cornell image ``i``: its board is the frame's table."""
    return i % CORNELL_BACKGROUNDS


def _write_cornell_extras(out: Path, images: list[dict[str, Any]], rng: np.random.Generator) -> None:
    bg_dir = out / "backgrounds"
    bg_dir.mkdir(exist_ok=True)
    names = []
    for b in range(CORNELL_BACKGROUNDS):
        img = _camera_noise(_board(b), np.random.default_rng([b, 8]))
        name = f"pcdb{b + 1:04d}r.png"
        _write_png(bg_dir / name, img, cornell=True)
        names.append(name)
    mapping = "".join(f"{im['key']}r.png {names[_background_of(i)]}\r\n" for i, im in enumerate(images))
    (out / "backgroundMapping.txt").write_text(mapping)
    (out / "object_map.txt").write_text("".join(f"{im['key']} {im['object_id']}\n" for im in images))
    for i, im in enumerate(images):
        im["background"] = names[_background_of(i)][:8]
