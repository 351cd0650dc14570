"""The support-plane fit looks at a stated grid of at most FIT_POINTS pixels (gknet.pick.support):
on a megapixel depth it is the fit of every 8th row and column, it finds the tilted table to
the noise, and a depth whose valid pixels all lie off the grid falls back to every pixel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gknet.pick.support import FIT_POINTS, fit_support_plane


def tilted_table(size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(depth with boxes, noise, outliers and holes; the exact z depth of the table), a table
    tilted 15 degrees, 0.8 m from a pinhole camera of focal length ``size`` px."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    c = (size - 1) / 2
    n = (0.0, math.sin(math.radians(15)), math.cos(math.radians(15)))
    table = 0.8 * n[2] / (n[1] * (v - c) / size + n[2])  # z = d0 / (n . ray), n[0] = 0
    d = table.copy()
    d[size // 5 : size // 2, size // 4 : size // 2] -= 0.06
    d[size // 2 : 4 * size // 5, size // 2 : 3 * size // 4] -= 0.1
    d += rng.normal(0, 0.0003, d.shape)
    out = rng.random(d.shape) < 0.05
    d[out] = rng.uniform(0.3, 2.0, int(out.sum()))
    d[rng.random(d.shape) < 0.05] = np.nan
    return d.astype(np.float32), table


def test_a_megapixel_fit_is_the_fit_of_every_8th_row_and_column() -> None:
    d, table = tilted_table(1024, seed=6)
    step = math.ceil(math.sqrt(d.size / FIT_POINTS))
    assert step == 8 and (1024 // step) ** 2 <= FIT_POINTS
    grid = fit_support_plane(d)
    # the same fit on the subsampled image by hand: a plane in its pixels (x' = x / 8)
    sub = fit_support_plane(np.ascontiguousarray(d[::step, ::step]), fit_points=(1024 // step) ** 2)
    assert grid.a * step == pytest.approx(sub.a, rel=1e-6) and grid.b * step == pytest.approx(sub.b, rel=1e-6)
    assert grid.c == pytest.approx(sub.c, rel=1e-9) and grid.inlier_share == sub.inlier_share
    # and it is the table: within 0.1 mm over the whole image (the noise is 0.3 mm)
    assert np.abs(grid.depth_map(d.shape) - table).max() < 1e-4
    assert fit_support_plane(d) == grid  # deterministic


def test_every_pixel_when_the_grid_holds_too_few() -> None:
    d = np.full((300, 300), np.nan, np.float32)  # 90,000 pixels: the grid is every 3rd
    ys, xs = np.array([1, 1, 2, 299]), np.array([1, 298, 2, 1])  # none on the grid (multiples of 3)
    d[ys, xs] = 0.5 + 0.001 * xs + 0.002 * ys
    p = fit_support_plane(d, model="depth")
    assert p.a == pytest.approx(0.001, abs=1e-7) and p.b == pytest.approx(0.002, abs=1e-7)  # float32 depth
    assert p.c == pytest.approx(0.5, abs=1e-6)
    with pytest.raises(ValueError, match="fit_points"):
        fit_support_plane(d, fit_points=2)
