"""The two datasets' cameras as the real samples show them: Jacquard's tilted z depth and its
quantised stereo depth with holes, Cornell's range from the robot base and its sensor noise."""

from __future__ import annotations

import math

import cv2
import numpy as np

_ROT = np.array([[0.0, -1.0, 0.0], [-0.6, 0.0, -0.8], [0.8, 0.0, -0.6]])  # a rotation: robot-base-like axes


# The real Cornell frames come from a camera: the high-frequency residual (image minus a 5 x 5,
# sigma 1.5 Gaussian blur) in their flat areas has a standard deviation of about 1.5 / 1.9 / 3.0
# grey levels in R / G / B (tests/test_synth.py measures it on the real samples). Without it the
# synthetic frames' PNGs were 17 KB against ~390 KB and decoded 5x faster than the real ones.
CAMERA_NOISE_RGB = (1.6, 2.0, 3.2)  #: sigma of the added white noise per channel, grey levels


def camera_noise(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``rgb`` with the sensor noise of the real Cornell frames (a new uint8 array)."""
    noisy = rng.standard_normal(rgb.shape, dtype=np.float32)
    noisy *= np.asarray(CAMERA_NOISE_RGB, np.float32)
    noisy += rgb
    np.clip(noisy, 0, 255, out=noisy)
    return np.rint(noisy, out=noisy).astype(np.uint8)


# -- one scene -----------------------------------------------------------------------------------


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


def cornell_rays() -> dict[str, np.ndarray]:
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
    k = cornell_rays()
    if height.shape != k["rr"].shape:
        raise ValueError(f"cornell height maps are 480 x 640, got {height.shape}")
    z = (CORNELL_CAMERA["distance"] - height.astype(np.float64)) * k["inv_ndr"]
    # |z ray - base|^2 = z (z |ray|^2 - 2 ray . base) + |base|^2, without the (H, W, 3) points
    sq = z * k["rr"]
    sq -= 2.0 * k["ro"]
    sq *= z
    sq += k["oo"]
    return z, np.sqrt(sq).astype(np.float32)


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


def stereo_depth(depth: np.ndarray, rng: np.random.Generator, mask: np.ndarray | None = None) -> np.ndarray:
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
