"""One scene: the table (Jacquard's floor, Cornell's board), the object shaded on it, its grasps."""

from __future__ import annotations

import cv2
import numpy as np

from .cameras import cornell_points, jacquard_depth
from .grasps import sample_grasps
from .shapes import draw_shape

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


def floor_view(seed: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """A (size, size, 3) uint8 RGB view of the dataset's floor at an offset drawn from ``rng``,
    under the fixed light."""
    y, x = rng.integers(0, size // 2 + 1, 2)
    g = cv2.add(_floor(seed, size)[y : y + size, x : x + size], _light(size))
    grey = cv2.convertScaleAbs(g)  # rounded and saturated to uint8 (the floor is > 0)
    blue = cv2.convertScaleAbs(g, beta=-0.4)  # blue a shade lower, as the real floor's
    return cv2.merge([grey, grey, blue])


def board_image(b: int) -> np.ndarray:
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


def scene_on_table(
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
    mask, height = draw_shape(kind, h, w, rng, scale)
    rgb = _shade(mask, height, rng, table)
    jaw = max(4.0, min(w, h) * 0.02)
    good, bad = sample_grasps(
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
        table = floor_view(0, size[0], rng)
    elif camera == "cornell":
        if tuple(size) != (640, 480):
            raise ValueError(f"cornell scenes are 640 x 480, got size {size}")
        table = board_image(0).copy()  # the cached board stays clean
    else:
        raise ValueError(f"camera must be jacquard or cornell, got {camera!r}")
    rgb, height, mask, good, bad = scene_on_table(
        kind, size=size, rng=rng, table=table, grasp_count=grasp_count, max_opening=max_opening
    )
    depth = jacquard_depth(height) if camera == "jacquard" else cornell_points(height)[1]
    return rgb, depth, mask, good, bad


def new_object_id(rng: np.random.Generator, short: bool) -> str:
    h = "".join(f"{b:02x}" for b in rng.integers(0, 256, 16))
    return h[:31] if short else h
