"""gknet.pick.scoring on constructed top-down depth scenes whose answers are known by hand.

Scenes: a table 1 m below the camera (depth 1.0), axis-aligned boxes of known heights. A box's
pixels are ``[x0, x1) x [y0, y1)`` (integer pixel centres), so a rectangle edge at ``x0 - 0.5``
lies exactly on the box's border.
"""

from __future__ import annotations

import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from gkdata.geometry import grasps_to_keypoints
from gknet.pick.scoring import (
    REASONS,
    GripperModel,
    ScoreWeights,
    gripper_regions,
    score_grasps,
)
from gknet.pick.support import SupportPlane, fit_support_plane

TABLE = 1.0


def scene(
    size: tuple[int, int] = (160, 160), boxes: list[tuple[int, int, int, int, float]] = ()
) -> np.ndarray:
    """Depth (H, W) float32: the table at 1 m and boxes (x0, y0, x1, y1, height), later ones on top
    of earlier ones where they overlap (a stack)."""
    w, h = size
    height = np.zeros((h, w), np.float64)
    for x0, y0, x1, y1, top in boxes:
        base = height[y0:y1, x0:x1].max()
        height[y0:y1, x0:x1] = base + top
    return (TABLE - height).astype(np.float32)


def grasp(cx: float, cy: float, w: float, theta: float = 0.0, h: float = 10.0) -> list[float]:
    return [cx, cy, w, h, theta]


FINGERS = GripperModel(finger_width=6, finger_depth=10, max_opening=100)


def test_finger_on_a_neighbour_scores_lower_collision_than_free_space() -> None:
    # object A: x 40..59, y 40..59, 5 cm; neighbour B (8 cm) starts at x = 65, right of A
    d = scene(boxes=[(40, 40, 60, 60, 0.05), (65, 30, 95, 70, 0.08)])
    # same centre, opening 30: fingers at x in [28.5, 34.5] and [64.5, 70.5] (theta 0) -> the right
    # finger lies entirely on B; turned by 90 deg both fingers are on the table
    g = np.array([grasp(49.5, 49.5, 30, 0.0), grasp(49.5, 49.5, 30, -math.pi / 2)], np.float32)
    r = score_grasps(d, g, FINGERS, support=TABLE)
    assert r.collision[1] == 1.0  # free space below both fingertips
    assert r.collision[0] == pytest.approx(0.5)  # one of two fingers collides
    assert r.collision[0] < r.collision[1]
    assert r.ranking.tolist() == [1, 0] and r.best == 1
    # the interior of both grasps is the 20 px object in a 30 px opening: 2/3 occupied
    assert r.occupancy[1] == pytest.approx(2 / 3, abs=0.07)


def test_top_object_of_a_stack_gets_the_higher_height_score() -> None:
    # bottom box 60 x 60 px, 4 cm; a 20 x 20 px box, 4 cm, on its middle (top at 8 cm)
    d = scene(boxes=[(20, 20, 80, 80, 0.04), (40, 40, 60, 60, 0.04)])
    g = np.array([grasp(49.5, 49.5, 30), grasp(29.5, 70.0, 14, h=8)], np.float32)
    for support in (TABLE, None):  # a given table depth, and the fitted plane
        r = score_grasps(d, g, GripperModel(finger_width=4, finger_depth=8, max_opening=100), support=support)
        assert r.height[0] == pytest.approx(0.08, abs=1e-6)  # |0.92 - 1| / 1
        assert r.height[1] == pytest.approx(0.04, abs=1e-6)
        assert r.height[0] > r.height[1]
        # the top object's fingers land on the lower box, which is deeper than its top: free
        assert r.collision[0] == 1.0


def test_empty_gripper_has_zero_occupancy_even_with_sensor_noise() -> None:
    rng = np.random.default_rng(5)
    d = scene(boxes=[(70, 70, 90, 90, 0.05)])
    d = d + rng.normal(0, 0.001, d.shape).astype(np.float32)  # 1 mm noise; tolerance is 4 mm
    g = np.array([grasp(30, 30, 40), grasp(79.5, 79.5, 40)], np.float32)
    r = score_grasps(d, g, FINGERS)  # fitted plane
    assert r.occupancy[0] == 0.0
    assert r.occupancy[1] == pytest.approx(0.5, abs=0.07)  # 20 px object in a 40 px opening


def test_opening_larger_than_the_gripper_is_rejected_in_pixels_and_metres() -> None:
    d = scene(boxes=[(40, 40, 60, 60, 0.05)])
    g = np.array([grasp(49.5, 49.5, 40), grasp(49.5, 49.5, 45)], np.float32)
    # metres: 85 mm at fx = 500 px and the centre's depth 0.95 m -> 44.7 px
    grip = GripperModel(finger_width=0.01, finger_depth=0.02, max_opening=0.085, fx=500)
    r = score_grasps(d, g, grip, support=TABLE)
    assert r.valid.tolist() == [True, False]
    assert r.reason == ("", "opening_exceeds_gripper")
    assert r.max_opening_px[0] == pytest.approx(0.085 * 500 / 0.95)
    assert r.finger_width_px[0] == pytest.approx(0.01 * 500 / 0.95)
    assert r.finger_depth_px[0] == pytest.approx(0.02 * 500 / 0.95)
    assert r.ranking.tolist() == [0, 1] and r.best == 0
    assert np.isfinite(r.total[1])  # parts of a rejected candidate are still reported
    px = score_grasps(d, g, GripperModel(max_opening=42), support=TABLE)
    assert px.reason == ("", "opening_exceeds_gripper")


def test_reasons_nan_pixels_and_ranking_of_rejected() -> None:
    d = scene(boxes=[(40, 40, 60, 60, 0.05)])
    d[48:51, 48:51] = np.nan  # a hole at one grasp's centre (49, 49) with one valid pixel left in its 3x3 ...
    d[48, 48] = 0.95
    d[10:13, 10:13] = np.nan  # ... and a hole with no valid neighbour at another's (11, 11)
    g = np.array(
        [
            grasp(49, 49, 30),
            grasp(11, 11, 6),
            grasp(500, 10, 10),
            [np.nan, 1, 1, 1, 0],
            grasp(49, 49, 30, -math.pi / 2),
        ],
        np.float32,
    )
    r = score_grasps(d, g, FINGERS, support=TABLE)
    assert r.reason == ("", "no_depth_at_centre", "outside_image", "not_finite", "")
    assert r.centre_depth[0] == pytest.approx(0.95)  # the one valid pixel of its 3x3 neighbourhood
    assert np.isnan(r.collision[1]) and np.isnan(r.total[2])
    assert r.ranking[-3:].tolist() == [1, 2, 3]  # rejected last, in input order
    assert set(REASONS) >= set(r.reason) - {""}
    # a support depth map without a value at a centre
    sup = np.full(d.shape, TABLE, np.float32)
    sup[:20, :20] = np.nan
    rm = score_grasps(d, g[[4, 1]], FINGERS, support=sup)
    assert rm.reason == ("", "no_depth_at_centre")
    rm = score_grasps(
        scene(), np.array([grasp(10, 10, 6), grasp(100, 100, 6)], np.float32), FINGERS, support=sup
    )
    assert rm.reason == ("no_support_at_centre", "") and rm.best == 1
    # NaN under a finger is unknown space: not free
    d2 = scene(boxes=[(40, 40, 60, 60, 0.05)])
    g2 = np.array([grasp(49.5, 49.5, 30, -math.pi / 2)], np.float32)
    assert score_grasps(d2, g2, FINGERS, support=TABLE).collision[0] == 1.0
    d2[20:36, :] = np.nan  # under the upper finger (y in [28.5, 34.5])
    assert score_grasps(d2, g2, FINGERS, support=TABLE).collision[0] == pytest.approx(0.5)


def test_weights_change_the_choice() -> None:
    d = scene(boxes=[(20, 20, 80, 80, 0.04), (40, 40, 60, 60, 0.04), (110, 110, 130, 130, 0.02)])
    # grasp 0: the top of the stack (fingers free); grasp 1: a lone low box; grasp 2: a low box, narrow opening hits it
    g = np.array([grasp(49.5, 49.5, 30), grasp(119.5, 119.5, 30), grasp(119.5, 119.5, 12)], np.float32)
    r = score_grasps(d, g, FINGERS, support=TABLE)
    assert r.collision[2] < 1.0 and r.collision[1] == 1.0
    height_only = score_grasps(d, g, FINGERS, support=TABLE, weights=ScoreWeights(0, 0, 1))
    assert height_only.best == 0
    assert np.allclose(height_only.total, r.height)
    collision_only = score_grasps(d, g, FINGERS, support=TABLE, weights=ScoreWeights(1, 0, 0))
    assert collision_only.ranking[-1] == 2


def test_finger_rectangles_sit_beyond_the_keypoints() -> None:
    g = np.array([grasp(50, 40, 30, 0.3, h=12), grasp(20, 30, 16, -math.pi / 2, h=8)], np.float32)
    left, right, inner = gripper_regions(g, 6.0, None)  # finger depth = each grasp's h
    lm, rm, _ = grasps_to_keypoints(g)
    assert np.allclose((left[:, 1] + left[:, 2]) / 2, lm, atol=1e-4)  # left's +u edge passes through lm
    assert np.allclose((right[:, 0] + right[:, 3]) / 2, rm, atol=1e-4)  # right's -u edge through rm
    assert np.allclose(
        np.linalg.norm(left[:, 1] - left[:, 0], axis=1), 6.0, atol=1e-4
    )  # finger width along u
    assert np.allclose(
        np.linalg.norm(left[:, 2] - left[:, 1], axis=1), g[:, 3], atol=1e-4
    )  # finger depth along v
    assert np.allclose(inner[:, 0], left[:, 1], atol=1e-4) and np.allclose(
        inner[:, 1], right[:, 0], atol=1e-4
    )
    # the outer edges are w/2 + finger width from the centre
    u = np.stack([np.cos(g[:, 4]), np.sin(g[:, 4])], 1)
    assert np.allclose((left[:, 0] + left[:, 3]) / 2, g[:, :2] - (g[:, 2:3] / 2 + 6) * u, atol=1e-3)
    assert np.allclose((right[:, 1] + right[:, 2]) / 2, g[:, :2] + (g[:, 2:3] / 2 + 6) * u, atol=1e-3)


def test_vectorised_scores_agree_with_exact_rasterisation() -> None:
    rng = np.random.default_rng(11)
    d = scene(
        boxes=[
            (30, 30, 70, 60, 0.05),
            (80, 40, 100, 120, 0.09),
            (40, 90, 75, 110, 0.03),
            (45, 35, 60, 50, 0.04),
        ]
    )
    n = 60
    g = np.stack(
        [
            rng.uniform(30, 130, n),
            rng.uniform(30, 130, n),
            rng.uniform(10, 40, n),
            np.full(n, 10.0),
            rng.uniform(-math.pi / 2, math.pi / 2, n),
        ],
        1,
    ).astype(np.float32)
    r = score_grasps(d, g, FINGERS, support=TABLE, finger_samples=(6, 10), interior_samples=(40, 10))
    left, right, inner = r.regions()
    exact_c, exact_o = [], []
    for i in range(n):
        fm = np.zeros(d.shape, np.uint8)
        for poly in (left[i], right[i]):
            cv2.fillPoly(fm, [np.round(poly * 16).astype(np.int32)], 1, shift=4)
        im = np.zeros(d.shape, np.uint8)
        cv2.fillPoly(im, [np.round(inner[i] * 16).astype(np.int32)], 1, shift=4)
        exact_c.append(np.mean(d[fm > 0] > r.centre_depth[i]))
        exact_o.append(np.mean(d[im > 0] < TABLE - 0.004))
    assert np.mean(np.abs(r.collision - exact_c)) < 0.05
    assert np.mean(np.abs(r.occupancy - exact_o)) < 0.05


def test_plane_fit_recovers_a_tilted_plane_through_objects_outliers_and_holes() -> None:
    rng = np.random.default_rng(3)
    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w]
    a, b, c = 4e-4, -2.5e-4, 0.8
    d = (a * xx + b * yy + c).astype(np.float64)
    d += rng.normal(0, 0.0005, d.shape)
    d[20:70, 30:90] -= 0.06  # objects: 16 % of the image
    d[80:110, 100:150] -= 0.12
    out = rng.random(d.shape) < 0.05
    d[out] = rng.uniform(0.3, 2.0, out.sum())  # 5 % wild outliers
    d[rng.random(d.shape) < 0.05] = np.nan  # 5 % holes
    p = fit_support_plane(d.astype(np.float32), seed=1, model="depth")  # a plane linear in depth
    assert (
        p.a == pytest.approx(a, abs=2e-6)
        and p.b == pytest.approx(b, abs=2e-6)
        and p.c == pytest.approx(c, abs=3e-4)
    )
    assert 0.6 < p.inlier_share < 0.8 and p.residual < 0.001
    assert fit_support_plane(d.astype(np.float32), seed=1, model="depth") == p  # deterministic
    # a point on the table predicts its depth
    assert float(p.depth_at(10, 100)) == pytest.approx(a * 10 + b * 100 + c, abs=3e-4)
    assert isinstance(p, SupportPlane) and p.depth_map((h, w)).shape == (h, w)
    with pytest.raises(ValueError, match="valid depth pixels"):
        fit_support_plane(np.full((5, 5), np.nan, np.float32))


def test_inverse_depth_plane_is_exact_for_a_tilted_table_seen_by_a_pinhole_camera() -> None:
    """A tilted table's z depth through a pinhole camera (here the synthetic Jacquard camera's:
    1.57 m at the top row, 1.43 m at the bottom) is 1 / (affine in the pixel): the inverse-depth
    fit recovers it to the noise through objects, outliers and holes, where the depth-linear fit
    is off by millimetres; both report depth residuals in metres."""
    from gkdata.synth import jacquard_depth

    rng = np.random.default_rng(4)
    h = w = 256
    table = jacquard_depth(np.zeros((h, w), np.float32)).astype(np.float64)
    d = table + rng.normal(0, 0.0003, table.shape)
    d[40:110, 60:160] *= 0.95  # objects
    d[150:220, 20:90] *= 0.9
    out = rng.random(d.shape) < 0.05
    d[out] = rng.uniform(0.3, 2.0, out.sum())
    d[rng.random(d.shape) < 0.05] = np.nan
    d[0, :5] = 0.0  # not a depth: ignored by the inverse fit
    inv = fit_support_plane(d.astype(np.float32), seed=2)
    lin = fit_support_plane(d.astype(np.float32), seed=2, model="depth")
    assert inv.model == "inverse_depth" and lin.model == "depth"
    err_inv = np.abs(inv.depth_map((h, w)) - table).max()
    err_lin = np.abs(lin.depth_map((h, w)) - table).max()
    assert err_inv < 1e-4 and err_lin > 1.5e-3, (err_inv, err_lin)
    assert 0.6 < inv.inlier_share < 0.8 and inv.residual < 0.0005
    assert inv.as_dict()["model"] == "inverse_depth" and set(inv.as_dict()) == set(lin.as_dict())
    assert fit_support_plane(d.astype(np.float32), seed=2) == inv  # deterministic
    # beyond an inverse-depth plane's horizon there is no support: NaN, and candidates there are rejected
    edge = SupportPlane(a=-0.01, b=0.0, c=1.0, model="inverse_depth")
    assert (
        float(edge.depth_at(50, 0)) == pytest.approx(2.0)
        and np.isnan(edge.depth_at(100, 0))
        and np.isnan(edge.depth_at(150, 0))
    )
    flat = np.full((40, 160), 1.0, np.float32)
    r = score_grasps(
        flat,
        np.array([[120.0, 20.0, 10.0, 5.0, 0.0]], np.float32),
        GripperModel(finger_width=2, max_opening=50),
        support=edge,
    )
    assert not r.valid[0] and r.reason[0] == "no_support_at_centre"
    with pytest.raises(ValueError, match="model"):
        fit_support_plane(d, model="disparity")
    with pytest.raises(ValueError, match="model"):
        SupportPlane(1.0, 0.0, 0.0, model="z")


def test_inverse_depth_plane_fits_the_real_jacquard_tables(samples) -> None:  # type: ignore[no-untyped-def]
    """On the 10 real Jacquard perfect depths the table (every pixel 4 px or more from the
    object) is within 0.1 mm of the fitted inverse-depth plane (measured 0.076-0.080 mm at most at
    full size); the plane in depth is off by 2.3 mm (measured 2.30-2.32 mm). Every 4th row and
    column (still a pinhole view), to keep the test fast."""
    files = sorted((samples / "jacquard").rglob("*_perfect_depth.tiff"))
    assert len(files) == 10
    for f in files:
        d = np.ascontiguousarray(cv2.imread(str(f), cv2.IMREAD_UNCHANGED).astype(np.float32)[::4, ::4])
        mask = (
            cv2.imread(str(f).replace("_perfect_depth.tiff", "_mask.png"), cv2.IMREAD_UNCHANGED)[::4, ::4] > 0
        )
        table = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) == 0
        worst = {
            m: float(np.abs(fit_support_plane(d, model=m).depth_map(d.shape) - d)[table].max())
            for m in ("inverse_depth", "depth")
        }
        assert worst["inverse_depth"] < 1e-4 and worst["depth"] > 2e-3, (f.name, worst)


def test_input_checks() -> None:
    with pytest.raises(ValueError, match="finger_width"):
        GripperModel(finger_width=-1)
    with pytest.raises(ValueError, match="max_opening"):
        GripperModel(max_opening=float("inf"))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        score_grasps(np.zeros(4), np.zeros((0, 5)))
    with pytest.raises(ValueError, match="table depth"):
        score_grasps(scene(), np.array([grasp(50, 50, 20)], np.float32), support=-1.0)
    empty = score_grasps(scene(), np.zeros((0, 5), np.float32), support=TABLE)
    assert len(empty) == 0 and empty.best is None


def test_scoring_imports_no_torch() -> None:
    code = "import sys, gknet.pick.scoring, gknet.pick.tracking; assert 'torch' not in sys.modules, 'torch imported'"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0
