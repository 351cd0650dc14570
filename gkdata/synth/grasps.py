"""Analytic antipodal grasps on an object mask (vectorised over candidates)."""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from gkdata.geometry import normalize_angle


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


def sample_grasps(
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
    ``bad`` being candidates that fail one test (negatives for Cornell).

    The steps: candidates drawn on the object (:func:`_candidates`), the object's run along each
    candidate's opening line (:func:`_line_runs`), the contact normals (:func:`_normals_ok`), the
    jaw rectangles (:func:`_jaws_free`)."""
    h, w = mask.shape
    nz = cv2.findNonZero(mask)  # row-major like np.nonzero, ~5x faster
    if nz is None:
        return np.zeros((0, 5), np.float32), np.zeros((0, 5), np.float32)
    nz = nz.reshape(-1, 2)
    xs, ys = nz[:, 0], nz[:, 1]
    m = count * 6
    c, theta, u, v = _candidates(xs, ys, m, rng)
    dl, dr, extra = _line_runs(mask, c, u, half=max_opening / 2 + jaw, clearance=clearance, jaw=jaw)
    seg = dl + dr
    opening = seg + 2 * clearance
    gc = c + ((dr - dl) / 2)[:, None] * u
    ok_normals = _normals_ok(mask, xs, ys, c, u, dl, dr, friction_deg)
    jaw_free = _jaws_free(mask, gc, u, v, opening, jaw)
    inside = (gc[:, 0] > jaw) & (gc[:, 0] < w - 1 - jaw) & (gc[:, 1] > jaw) & (gc[:, 1] < h - 1 - jaw)
    fits = (opening <= max_opening) & (seg > 2)
    good = fits & ~extra & ok_normals & jaw_free & inside
    g = np.stack([gc[:, 0], gc[:, 1], opening, np.full(m, jaw), theta], 1).astype(np.float32)
    g[:, 4] = normalize_angle(g[:, 4])
    bad = ~good & inside & (seg > 2)
    return g[good][:count], g[bad][: max(1, count // 2)]


def _candidates(
    xs: np.ndarray, ys: np.ndarray, m: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``m`` candidate centres (m, 2) on the object's pixels ``xs, ys`` (jittered), their angles
    (m,), opening axes ``u`` and jaw axes ``v`` (m, 2)."""
    pick = rng.integers(0, len(xs), m)
    c = np.stack([xs[pick], ys[pick]], 1).astype(np.float64) + rng.uniform(-0.4, 0.4, (m, 2))
    theta = rng.uniform(-math.pi / 2, math.pi / 2, m)
    u = np.stack([np.cos(theta), np.sin(theta)], 1)
    v = np.stack([-np.sin(theta), np.cos(theta)], 1)
    return c, theta, u, v


def _line_runs(
    mask: np.ndarray, c: np.ndarray, u: np.ndarray, *, half: float, clearance: float, jaw: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Along each candidate's opening line (samples every 0.5 px up to ``half`` each side): the
    distances ``dl``, ``dr`` from the centre to the left and right contact (the run of object
    samples through the centre), and ``extra``: is the object met again within the opening (the
    line must cross it in one segment)."""
    h, w = mask.shape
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
    return dl, dr, extra


def _normals_ok(
    mask: np.ndarray,
    xs: np.ndarray,
    ys: np.ndarray,
    c: np.ndarray,
    u: np.ndarray,
    dl: np.ndarray,
    dr: np.ndarray,
    friction_deg: float,
) -> np.ndarray:
    """Antipodal: are the normals at both contacts (gradient of the blurred mask) within the
    friction cone around the opening axis? The gradient is computed in the object's bounding box
    (``xs, ys``: its pixels; the gradient is zero farther out)."""
    h, w = mask.shape
    pad = 8
    y0, y1 = max(0, int(ys.min()) - pad), min(h, int(ys.max()) + pad + 1)
    x0, x1 = max(0, int(xs.min()) - pad), min(w, int(xs.max()) + pad + 1)
    soft = cv2.GaussianBlur(mask[y0:y1, x0:x1].astype(np.float32), (0, 0), 1.5)
    gx = cv2.Sobel(soft, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(soft, cv2.CV_32F, 0, 1, ksize=3)
    cos_ok = math.cos(math.radians(friction_deg))
    ok_normals = np.ones(len(c), bool)
    for sign, d in ((-1, dl), (1, dr)):
        sd = sign * d
        qx = _pixel(c[:, 0] + sd * u[:, 0] - x0, x1 - x0)  # the contact point on this side
        qy = _pixel(c[:, 1] + sd * u[:, 1] - y0, y1 - y0)
        nx, ny = gx[qy, qx].astype(np.float64), gy[qy, qx].astype(np.float64)
        norm = np.sqrt(nx * nx + ny * ny)
        scale = np.maximum(norm, 1e-9)
        # outward normal = -gradient / |gradient| (the mask gradient points inward), dotted with u
        ok_normals &= (norm > 1e-6) & (((-nx / scale) * u[:, 0] + (-ny / scale) * u[:, 1]) * sign > cos_ok)
    return ok_normals


def _jaws_free(
    mask: np.ndarray, gc: np.ndarray, u: np.ndarray, v: np.ndarray, opening: np.ndarray, jaw: float
) -> np.ndarray:
    """Are both jaw rectangles (jaw x 2 px thick, just outside the contacts of the grasps centred
    at ``gc``) free of the object? 2 x 5 x 3 samples each."""
    h, w = mask.shape
    flat = mask.reshape(-1)
    a, b = _jaw_samples(jaw)
    jaw_free = np.ones(len(gc), bool)
    for sign in (-1, 1):
        centre = gc + (sign * (opening / 2))[:, None] * u  # (m, 2)
        qx = centre[:, 0:1] + a[None, :] * v[:, 0:1] + b[None, :] * u[:, 0:1]  # (m, 15)
        qy = centre[:, 1:2] + a[None, :] * v[:, 1:2] + b[None, :] * u[:, 1:2]
        jaw_free &= ~(flat[_pixel(qy, h) * w + _pixel(qx, w)] > 0).any(axis=1)
    return jaw_free
