"""Tests for gkdata.geometry: hand-computed cases first, then derandomised property tests.

The conventions under test are in ../shared/CONVENTIONS.md: y points down, so a positive theta
turns clockwise on screen; ``u = (cos t, sin t)``, ``v = (-sin t, cos t)``; corners ``p0..p3`` with
``p0 -> p1`` the opening edge; angles folded into ``[-pi/2, pi/2)``.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import shapely
from hypothesis import example, given, settings
from hypothesis import strategies as st

from gkdata.geometry import (
    angle_diff,
    angle_to_class,
    as_grasps,
    class_to_angle,
    corners_to_grasps,
    grasp_correct,
    grasps_to_corners,
    grasps_to_keypoints,
    grasps_to_polygons,
    keypoints_to_grasps,
    normalize_angle,
    rectangle_iou,
    top1_accuracy,
    topk_accuracy,
    validate_grasps,
)

PI = math.pi
HALF_PI_F32 = np.float32(PI / 2)  # slightly larger than pi/2
PROPERTY = settings(derandomize=True, max_examples=200, deadline=None, database=None)


def deg(x: float) -> float:
    return math.radians(x)


def explicit_polygon(g: np.ndarray) -> shapely.Polygon:
    """A grasp rectangle built independently of the module: rotate (+-w/2, +-h/2) by theta."""
    cx, cy, w, h, t = (float(v) for v in g)
    c, s = math.cos(t), math.sin(t)
    local = [(-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2)]
    return shapely.Polygon([(cx + c * x - s * y, cy + s * x + c * y) for x, y in local])


def explicit_iou(a: np.ndarray, b: np.ndarray) -> float:
    pa, pb = explicit_polygon(a), explicit_polygon(b)
    union = pa.area + pb.area - pa.intersection(pb).area
    return 0.0 if union == 0 else pa.intersection(pb).area / union


# ---------------------------------------------------------------------------------- strategies

thetas = st.floats(-PI / 2, PI / 2, exclude_max=True, allow_nan=False)
any_thetas = st.floats(-10.0, 10.0, allow_nan=False)


@st.composite
def grasps(draw: st.DrawFn, min_size: float = 2.0, theta=thetas) -> np.ndarray:
    """One (1, 5) float32 grasp, pixels in a 640x480 image."""
    g = [
        draw(st.floats(0, 640)),
        draw(st.floats(0, 480)),
        draw(st.floats(min_size, 150)),
        draw(st.floats(min_size, 150)),
        draw(theta),
    ]
    return np.asarray([g], dtype=np.float32)


@st.composite
def nearby_pairs(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    """(K, 5) float64 rectangles a and b with b's centre near a's, so that they often overlap."""
    n = draw(st.integers(1, 6))
    size = st.floats(0.5, 60)
    a, b = [], []
    for _ in range(n):
        cx, cy = draw(st.floats(0, 100)), draw(st.floats(0, 100))
        a.append([cx, cy, draw(size), draw(size), draw(any_thetas)])
        dx, dy = draw(st.floats(-40, 40)), draw(st.floats(-40, 40))
        b.append([cx + dx, cy + dy, draw(size), draw(size), draw(any_thetas)])
    return np.asarray(a), np.asarray(b)


def assert_same_grasp(g1: np.ndarray, g2: np.ndarray, *, atol: float = 2e-3) -> None:
    """Same centre and sizes within float32-suited tolerances, angles compared modulo pi."""
    np.testing.assert_allclose(g1[:, :4], g2[:, :4], rtol=1e-5, atol=atol)
    assert np.all(angle_diff(g1[:, 4], g2[:, 4]) < 1e-3)


# ---------------------------------------------------------------------------------- angles


def test_normalize_angle_hand_cases() -> None:
    assert normalize_angle(PI / 2) == -PI / 2
    assert normalize_angle(-PI / 2) == -PI / 2
    assert normalize_angle(3 * PI / 4) == pytest.approx(-PI / 4)
    assert normalize_angle(PI) == pytest.approx(0.0, abs=1e-12)
    assert normalize_angle(-3 * PI / 4) == pytest.approx(PI / 4)
    assert normalize_angle(0.3) == 0.3  # inside: unchanged, exactly
    assert isinstance(normalize_angle(1.0), np.float64)


def test_normalize_angle_dtype_and_float32_boundary() -> None:
    x = np.array([0.0, PI / 2, PI, -2.0], dtype=np.float32)
    out = normalize_angle(x)
    assert out.dtype == np.float32 and out.shape == (4,)
    # -float32(pi/2) is the float32 stand-in for -pi/2 and is inside the interval...
    assert normalize_angle(-HALF_PI_F32) == -HALF_PI_F32
    # ...while float32(pi/2) (> pi/2) folds to just above -pi/2.
    folded = normalize_angle(HALF_PI_F32)
    assert folded.dtype == np.float32 and -HALF_PI_F32 <= folded < -HALF_PI_F32 + 1e-6
    assert normalize_angle(np.array([1, 2])).dtype == np.float64  # ints -> float64


def test_angle_folding_never_returns_plus_half_pi() -> None:
    """Rounding can land a folded angle on +pi/2; it must come back as -pi/2 instead."""
    below = np.nextafter(-PI / 2, -np.inf)  # (below + pi/2) mod pi rounds to exactly pi
    out = normalize_angle(below)
    assert -PI / 2 <= out < PI / 2 and angle_diff(out, below) < 1e-12
    # atan2 = pi/2 - 1e-8 in float64 rounds to float32(pi/2): stored as -float32(pi/2)
    g = keypoints_to_grasps([[0, 0]], [[1e-8, 1]], 1.0)
    assert g[0, 4] == -HALF_PI_F32
    c = corners_to_grasps([[[0, 0], [1e-8, 1], [0, 1], [0, 0]]])
    assert c[0, 4] == -HALF_PI_F32


def test_normalize_angle_nonfinite_is_nan_without_warning() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = normalize_angle(np.array([np.nan, np.inf]))
    assert np.all(np.isnan(out))


def test_angle_diff_wraps_at_90_degrees() -> None:
    assert angle_diff(deg(89), deg(-89)) == pytest.approx(deg(2))
    assert angle_diff(deg(-89), deg(89)) == pytest.approx(deg(2))
    assert angle_diff(deg(90), deg(-90)) == pytest.approx(0.0, abs=1e-12)
    assert angle_diff(0.0, deg(90)) == pytest.approx(PI / 2)
    assert angle_diff(deg(10), deg(10 + 180)) == pytest.approx(0.0, abs=1e-12)


def test_angle_diff_broadcasts_and_keeps_float32() -> None:
    a = np.zeros((3, 1), dtype=np.float32)
    b = np.linspace(-1, 1, 4, dtype=np.float32)
    d = angle_diff(a, b)
    assert d.shape == (3, 4) and d.dtype == np.float32
    np.testing.assert_allclose(d[0], np.abs(b), atol=1e-7)
    with pytest.raises(ValueError, match="broadcast"):
        angle_diff(np.zeros(3), np.zeros(4))


def test_angle_class_zero_is_vertical() -> None:
    c = 18  # bins of 10 degrees
    assert angle_to_class(-PI / 2, c) == 0
    assert angle_to_class(PI / 2 - 1e-6, c) == 0
    assert angle_to_class(deg(-90 + 4.9), c) == 0
    assert angle_to_class(deg(-90 + 5.1), c) == 1
    assert angle_to_class(deg(90 - 4.9), c) == 0
    assert angle_to_class(deg(90 - 5.1), c) == 17
    assert angle_to_class(0.0, c) == 9
    assert angle_to_class(PI, c) == 9  # period pi
    assert class_to_angle(0, c) == -PI / 2
    assert class_to_angle(9, c) == pytest.approx(0.0, abs=1e-12)
    assert class_to_angle(17, c) == pytest.approx(deg(80))
    out = angle_to_class(np.array([-PI / 2, 0.0], dtype=np.float32), 36)
    assert out.dtype == np.int64 and out.tolist() == [0, 18]
    assert angle_to_class(-HALF_PI_F32, 36) == 0


def test_class_errors() -> None:
    with pytest.raises(ValueError, match=r"\[0, 18\)"):
        class_to_angle(18, 18)
    with pytest.raises(ValueError, match="integer"):
        class_to_angle(1.5, 18)
    with pytest.raises(ValueError, match="num_classes"):
        angle_to_class(0.0, 0)
    with pytest.raises(ValueError, match="finite"):
        angle_to_class(np.nan, 18)


@PROPERTY
@given(t=any_thetas, use_f32=st.booleans())
def test_normalize_angle_properties(t: float, use_f32: bool) -> None:
    x = np.float32(t) if use_f32 else np.float64(t)
    n = normalize_angle(x)
    hi = n.dtype.type(PI / 2)
    assert n.dtype == x.dtype
    assert -hi <= n < hi
    assert normalize_angle(n) == n  # idempotent
    assert angle_diff(np.float64(n), np.float64(x)) < 1e-6  # same angle modulo pi


@PROPERTY
@given(a=any_thetas, b=any_thetas)
def test_angle_diff_properties(a: float, b: float) -> None:
    d = angle_diff(a, b)
    assert 0.0 <= d <= PI / 2
    assert d == pytest.approx(angle_diff(b, a), abs=1e-12)
    assert angle_diff(a + PI, b) == pytest.approx(d, abs=1e-9)


@PROPERTY
@given(t=any_thetas, c=st.sampled_from([18, 36]))
def test_class_round_trip_within_half_bin(t: float, c: int) -> None:
    k = angle_to_class(t, c)
    assert 0 <= k < c
    assert angle_diff(class_to_angle(k, c), t) <= PI / (2 * c) + 1e-9


# ---------------------------------------------------------------------------------- grasp arrays


def test_as_grasps_accepts_lists_and_empty() -> None:
    g = as_grasps([[1, 2, 3, 4, 0.5]])
    assert g.dtype == np.float32 and g.shape == (1, 5)
    assert as_grasps([]).shape == (0, 5)
    assert as_grasps(np.zeros((0, 5))).dtype == np.float32


def test_as_grasps_rejects_wrong_shapes_with_both_shapes_named() -> None:
    with pytest.raises(ValueError, match=r"\(N, 5\).*\(5,\)"):
        as_grasps([1, 2, 3, 4, 5])
    with pytest.raises(ValueError, match=r"\(N, 5\).*\(3, 4\)"):
        as_grasps(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="real numbers"):
        as_grasps([["a", "b", "c", "d", "e"]])


def test_validate_grasps() -> None:
    assert validate_grasps([[1, 2, 3, 4, 0.1]]) is None
    assert validate_grasps([]) is None
    with pytest.raises(ValueError, match="row 1"):
        validate_grasps([[1, 2, 3, 4, 0], [1, np.nan, 3, 4, 0]])
    with pytest.raises(ValueError, match="w and h must be >= 0"):
        validate_grasps([[1, 2, -3, 4, 0]])
    with pytest.raises(ValueError, match=r"\(N, 5\).*\(2, 6\)"):
        validate_grasps(np.zeros((2, 6)))


# ---------------------------------------------------------------------------------- corners


def test_corners_of_axis_aligned_grasp() -> None:
    c = grasps_to_corners([[10, 20, 4, 2, 0]])
    assert c.shape == (1, 4, 2) and c.dtype == np.float32
    np.testing.assert_allclose(c[0], [[8, 19], [12, 19], [12, 21], [8, 21]], atol=1e-6)


def test_corners_of_vertical_grasp() -> None:
    # theta = -pi/2: u = (0, -1) points up on screen, v = (1, 0).
    c = grasps_to_corners([[10, 20, 4, 2, -PI / 2]])
    np.testing.assert_allclose(c[0], [[9, 22], [9, 18], [11, 18], [11, 22]], atol=1e-5)


def test_positive_theta_turns_clockwise_on_screen() -> None:
    # theta = +45 deg: u points right-down (x and y both increase), y being down.
    c = grasps_to_corners([[0, 0, 2 * math.sqrt(2), 2, PI / 4]])[0]
    opening = c[1] - c[0]
    np.testing.assert_allclose(opening, [2, 2], atol=1e-5)
    lm, rm, _ = grasps_to_keypoints([[0, 0, 2 * math.sqrt(2), 2, PI / 4]])
    np.testing.assert_allclose(rm[0], [1, 1], atol=1e-6)
    np.testing.assert_allclose(lm[0], [-1, -1], atol=1e-6)


def test_corners_to_grasps_orderings() -> None:
    """What each corner ordering gives, for the rectangle (10, 20, 4, 2, 0).

    Winding flip (p1, p0, p3, p2) and half-turn start (p2, p3, p0, p1) give the same grasp;
    starting one corner later (p1, p2, p3, p0) makes p1 -> p2 the opening edge: w and h swap
    and theta turns by 90 degrees.
    """
    p = np.array([[8, 19], [12, 19], [12, 21], [8, 21]], dtype=np.float64)
    expected = np.array([[10, 20, 4, 2, 0]], dtype=np.float32)
    for order in ([0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]):
        np.testing.assert_allclose(corners_to_grasps(p[order][None]), expected, atol=1e-6)
    shifted = corners_to_grasps(p[[1, 2, 3, 0]][None])
    np.testing.assert_allclose(shifted, [[10, 20, 2, 4, -PI / 2]], atol=1e-6)


def test_corners_to_grasps_shapes() -> None:
    assert corners_to_grasps([]).shape == (0, 5)
    assert corners_to_grasps(np.zeros((0, 4, 2))).shape == (0, 5)
    with pytest.raises(ValueError, match=r"\(N, 4, 2\).*\(2, 3, 2\)"):
        corners_to_grasps(np.zeros((2, 3, 2)))
    # NaN propagates (readers drop and count such rectangles).
    bad = np.array([[[0, 0], [1, np.nan], [1, 1], [0, 1]]])
    assert np.isnan(corners_to_grasps(bad)).any()


@PROPERTY
@given(g=grasps())
def test_grasp_corners_grasp_round_trip(g: np.ndarray) -> None:
    back = corners_to_grasps(grasps_to_corners(g))
    assert back.dtype == np.float32
    assert_same_grasp(back, g)


@PROPERTY
@given(g=grasps())
def test_corners_grasp_corners_round_trip_up_to_half_turn(g: np.ndarray) -> None:
    """Corners come back; at theta near +-pi/2 the labels may turn by a half turn (p2 first)."""
    c = grasps_to_corners(g)
    again = grasps_to_corners(corners_to_grasps(c))
    err = min(np.abs(again - c).max(), np.abs(again[:, [2, 3, 0, 1]] - c).max())
    assert err < 2e-3


@PROPERTY
@given(g=grasps())
def test_corner_order_invariance_and_quarter_turn(g: np.ndarray) -> None:
    """Winding flip and half-turn start keep the grasp; a one-corner shift swaps w and h."""
    c = grasps_to_corners(g).astype(np.float64)
    ref = corners_to_grasps(c)
    for order in ([1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]):
        assert_same_grasp(corners_to_grasps(c[:, order]), ref)
    shifted = corners_to_grasps(c[:, [1, 2, 3, 0]])
    np.testing.assert_allclose(shifted[:, [2, 3]], ref[:, [3, 2]], rtol=1e-5, atol=2e-3)
    np.testing.assert_allclose(shifted[:, :2], ref[:, :2], atol=2e-3)
    assert np.all(np.abs(angle_diff(shifted[:, 4], ref[:, 4]) - PI / 2) < 1e-3)


# ---------------------------------------------------------------------------------- keypoints


def test_keypoints_of_known_grasp() -> None:
    lm, rm, ct = grasps_to_keypoints([[10, 20, 4, 2, 0]])
    assert lm.dtype == rm.dtype == ct.dtype == np.float32
    np.testing.assert_allclose(lm, [[8, 20]])
    np.testing.assert_allclose(rm, [[12, 20]])
    np.testing.assert_allclose(ct, [[10, 20]])
    # vertical grasp: theta = -pi/2, u points up, so lm is the lower point on screen
    lm, rm, _ = grasps_to_keypoints(np.array([[10, 20, 4, 2, -HALF_PI_F32]], np.float32))
    np.testing.assert_allclose(lm, [[10, 22]], atol=1e-5)
    np.testing.assert_allclose(rm, [[10, 18]], atol=1e-5)
    assert lm[0, 0] <= rm[0, 0]


def test_keypoints_to_grasps_hand_case_and_errors() -> None:
    g = keypoints_to_grasps([[8, 20]], [[12, 20]], 2.0)
    np.testing.assert_allclose(g, [[10, 20, 4, 2, 0]])
    swapped = keypoints_to_grasps([[12, 20]], [[8, 20]], [2.0])  # same grasp
    np.testing.assert_allclose(swapped, g, atol=1e-6)
    vertical = keypoints_to_grasps([[10, 22]], [[10, 18]], 2.0)
    assert vertical[0, 4] == -HALF_PI_F32
    with pytest.raises(ValueError, match=r"h must be a scalar or have shape \(1,\)"):
        keypoints_to_grasps([[8, 20]], [[12, 20]], [1.0, 2.0])
    with pytest.raises(ValueError, match=r"lm must have shape \(N, 2\)"):
        keypoints_to_grasps([8, 20, 1], [[12, 20]], 1.0)
    assert keypoints_to_grasps([], [], 1.0).shape == (0, 5)


@PROPERTY
@given(g=grasps(theta=any_thetas))
@example(g=np.array([[10, 20, 4, 2, -HALF_PI_F32]], np.float32))
@example(g=np.array([[10, 20, 4, 2, HALF_PI_F32]], np.float32))
@example(g=np.array([[0, 0, 1000, 2, -HALF_PI_F32]], np.float32))  # cos(-float32(pi/2)) < 0
def test_lm_never_right_of_rm(g: np.ndarray) -> None:
    lm, rm, ct = grasps_to_keypoints(g)
    assert np.all(lm[:, 0] <= rm[:, 0])
    np.testing.assert_allclose(ct, g[:, :2])


@PROPERTY
@given(g=grasps())
def test_keypoints_round_trip(g: np.ndarray) -> None:
    lm, rm, ct = grasps_to_keypoints(g)
    back = keypoints_to_grasps(lm, rm, g[:, 3])
    assert_same_grasp(back, g)
    np.testing.assert_allclose(back[:, :2], ct, atol=1e-3)


# ---------------------------------------------------------------------------------- IoU


def test_iou_hand_cases() -> None:
    square = [5, 5, 10, 10, 0]
    assert rectangle_iou(square, [10, 5, 10, 10, 0]) == pytest.approx(50 / 150)  # offset 5 px
    assert rectangle_iou(square, square) == pytest.approx(1.0)
    assert rectangle_iou(square, [50, 50, 10, 10, 0]) == 0.0  # disjoint
    assert rectangle_iou(square, [15, 5, 10, 10, 0]) == 0.0  # touching edge
    assert rectangle_iou(square, [5, 10, 10, 20, 0]) == pytest.approx(0.5)  # half overlap
    # w and h swapped with a 90 deg turn is the same rectangle
    assert rectangle_iou([0, 0, 10, 4, 0], [0, 0, 4, 10, PI / 2]) == pytest.approx(1.0)
    assert isinstance(rectangle_iou(square, square), np.float64)


def test_iou_rotated_45_against_explicit_octagon() -> None:
    """A square and itself turned 45 deg: the overlap is a regular octagon, IoU = 1/sqrt(2)."""
    s = 10.0
    turned = shapely.Polygon(
        [(s / math.sqrt(2), 0), (0, s / math.sqrt(2)), (-s / math.sqrt(2), 0), (0, -s / math.sqrt(2))]
    )
    axis = shapely.box(-s / 2, -s / 2, s / 2, s / 2)
    inter = turned.intersection(axis).area
    independent = inter / (turned.area + axis.area - inter)
    iou = rectangle_iou([0, 0, s, s, PI / 4], [0, 0, s, s, 0])
    assert independent == pytest.approx(1 / math.sqrt(2))
    assert iou == pytest.approx(independent, abs=1e-12)


def test_iou_broadcasting_pairwise() -> None:
    a = np.array([[0, 0, 10, 10, 0], [5, 0, 10, 10, 0], [100, 0, 10, 10, 0]], float)
    b = np.array([[0, 0, 10, 10, 0], [0, 5, 10, 10, 0]], float)
    m = rectangle_iou(a[:, None], b[None, :])
    assert m.shape == (3, 2)
    np.testing.assert_allclose(m, [[1, 1 / 3], [1 / 3, 25 / 175], [0, 0]], atol=1e-12)
    assert rectangle_iou(a[0], b).shape == (2,)
    with pytest.raises(ValueError, match="broadcast"):
        rectangle_iou(a, b)
    with pytest.raises(ValueError, match=r"\(\.\.\., 5\).*\(3, 4\)"):
        rectangle_iou(np.zeros((3, 4)), b)
    with pytest.raises(ValueError, match="finite"):
        rectangle_iou([0, 0, np.nan, 1, 0], b)


def test_iou_zero_area_is_zero_without_warnings() -> None:
    line = [5, 5, 0, 10, 0]
    point = [5, 5, 0, 0, 0.3]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert rectangle_iou(line, line) == 0.0
        assert rectangle_iou(point, [5, 5, 10, 10, 0]) == 0.0
        out = rectangle_iou(np.array([line, point]), np.array([line, point]))
    np.testing.assert_array_equal(out, [0.0, 0.0])
    assert rectangle_iou(np.zeros((0, 5)), np.zeros((0, 5))).shape == (0,)


def test_grasps_to_polygons() -> None:
    polys = grasps_to_polygons([[10, 20, 4, 2, 0.3], [0, 0, 6, 1, -1.0]])
    assert polys.shape == (2,) and all(isinstance(p, shapely.Polygon) for p in polys)
    np.testing.assert_allclose(shapely.area(polys), [8, 6], rtol=1e-6)
    np.testing.assert_allclose(
        shapely.get_coordinates(polys[0])[:4],
        grasps_to_corners([[10, 20, 4, 2, 0.3]])[0],
        atol=1e-5,
    )
    assert grasps_to_polygons([]).shape == (0,)
    with pytest.raises(ValueError, match="finite"):
        grasps_to_polygons([[0, 0, np.inf, 1, 0]])


@PROPERTY
@given(pair=nearby_pairs())
def test_iou_symmetric_bounded_and_one_on_itself(pair: tuple[np.ndarray, np.ndarray]) -> None:
    a, b = pair
    ab, ba = rectangle_iou(a, b), rectangle_iou(b, a)
    np.testing.assert_allclose(ab, ba, atol=1e-12)
    assert np.all((ab >= 0) & (ab <= 1))
    np.testing.assert_allclose(rectangle_iou(a, a), 1.0, atol=1e-9)


@PROPERTY
@given(pair=nearby_pairs())
def test_vectorised_iou_equals_loop_over_explicit_polygons(
    pair: tuple[np.ndarray, np.ndarray],
) -> None:
    a, b = pair
    expected = [explicit_iou(x, y) for x, y in zip(a, b)]
    np.testing.assert_allclose(rectangle_iou(a, b), expected, atol=1e-9)


# ---------------------------------------------------------------------------------- metric

GT = np.array([[50, 50, 40, 20, 0]], dtype=np.float32)


def test_grasp_correct_angle_threshold() -> None:
    """29 deg off passes, 31 deg off fails although the IoU alone would pass."""
    ok = [50, 50, 40, 20, deg(29)]
    off = [50, 50, 40, 20, deg(31)]
    assert rectangle_iou(off, GT[0]) > 0.25
    assert grasp_correct(ok, GT) is True
    assert grasp_correct(off, GT) is False
    assert grasp_correct([50, 50, 40, 20, deg(89)], [[50, 50, 40, 20, deg(-89)]])  # wraps


def test_grasp_correct_iou_threshold() -> None:
    # Same size, shifted by dx along x: IoU = (40 - dx) / (40 + dx); 0.25 at dx = 24.
    assert grasp_correct([73, 50, 40, 20, 0], GT)  # 17/63
    assert rectangle_iou([74, 50, 40, 20, 0], GT[0]) == 0.25
    assert not grasp_correct([74, 50, 40, 20, 0], GT)  # exactly 0.25: strict >
    assert not grasp_correct([75, 50, 40, 20, 0], GT)  # 15/65
    assert grasp_correct([75, 50, 40, 20, 0], GT, iou_threshold=0.2)


def test_grasp_correct_h_replacement() -> None:
    tall = [50, 50, 40, 200, 0]  # IoU 800 / 8000 = 0.1
    assert not grasp_correct(tall, GT)
    assert grasp_correct(tall, GT, h=20.0)  # IoU 1
    assert grasp_correct([50, 50, 40, 20, 0], GT)
    assert not grasp_correct([50, 50, 40, 20, 0], GT, h=2.0)  # IoU 80 / 800 = 0.1
    with pytest.raises(ValueError, match="h must be"):
        grasp_correct(tall, GT, h=0.0)


def test_grasp_correct_any_gt_and_empty() -> None:
    gts = [[0, 0, 10, 10, 0], [50, 50, 40, 20, 0]]
    assert grasp_correct([50, 50, 40, 20, 0.1], gts)
    assert not grasp_correct([50, 50, 40, 20, 0], [])
    assert not grasp_correct([50, 50, 40, 20, 0], np.zeros((0, 5)))
    with pytest.raises(ValueError, match=r"\(5,\)"):
        grasp_correct([[50, 50, 40, 20, 0]], gts)


def test_top1_and_topk_accuracy() -> None:
    good = [50, 50, 40, 20, 0]
    bad = [50, 50, 40, 20, deg(60)]
    preds = [
        [good, bad],  # top-1 correct
        [bad, good],  # only top-2 correct
        [],  # no prediction: a failure
        [good],  # no ground truth: a failure
    ]
    gts = [GT, GT, GT, np.zeros((0, 5))]
    assert top1_accuracy(preds, gts) == 0.25
    assert topk_accuracy(preds, gts, k=2) == 0.5
    assert topk_accuracy(preds, gts) == 0.5  # k = 5, fewer predictions are fine
    assert top1_accuracy([[[50, 50, 40, 200, 0]]], [GT]) == 0.0
    assert top1_accuracy([[[50, 50, 40, 200, 0]]], [GT], h=20.0) == 1.0
    with pytest.raises(ValueError, match="one entry per image"):
        top1_accuracy(preds, gts[:2])
    with pytest.raises(ValueError, match="k must be"):
        topk_accuracy(preds, gts, k=0)
    with pytest.raises(ValueError, match="zero images"):
        top1_accuracy([], [])


@settings(derandomize=True, max_examples=60, deadline=None, database=None)
@given(st.integers(0, 2**31 - 1))
def test_grasps_correct_matches_grasp_correct(seed: int) -> None:
    """The batched metric (with its exact shortcuts) decides exactly as the one-by-one metric."""
    from gkdata.geometry import grasp_correct, grasps_correct

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 12))

    def rand(m: int) -> np.ndarray:
        return np.c_[
            rng.uniform(0, 100, (m, 2)),
            rng.uniform(2, 40, m),
            rng.uniform(2, 30, m),
            rng.uniform(-np.pi / 2, np.pi / 2, m),
        ].astype(np.float32)

    preds = rand(n)
    gts = [rand(int(rng.integers(0, 8))) for _ in range(n)]
    h = None if rng.random() < 0.5 else float(rng.uniform(2, 30))
    got = grasps_correct(preds, gts, h=h)
    want = [grasp_correct(p, g, h=h) for p, g in zip(preds, gts)]
    assert got.tolist() == want
