"""gknet.pick.tracking: static top-1 with keypoints in view; the paper's dynamic grasp selection on a
synthetic object that translates 100 px and turns 25 degrees over 30 frames, with occluded frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gkdata.geometry import angle_diff
from gknet.pick.tracking import DynamicSelector, grasp_distance, select_static


def test_static_takes_the_best_candidate_whose_keypoints_are_in_view() -> None:
    g = np.array(
        [
            [10.0, 50.0, 30.0, 10.0, 0.0],  # best score, but lm = (-5, 50) is outside the image
            [50.0, 4.0, 20.0, 10.0, 0.0],  # inside, 4 px from the top border
            [50.0, 50.0, 20.0, 10.0, 0.3],  # well inside
            [50.0, 50.0, 20.0, 10.0, 0.0],  # as good as the previous one, later in the input
        ],
        np.float32,
    )
    s = np.array([0.9, 0.8, 0.7, 0.7])
    assert select_static(g, s, (100, 100)) == 1
    assert select_static(g, s, (100, 100), margin=5) == 2  # ties keep the input order
    assert select_static(g, None, (100, 100)) == 1  # no scores: input order is best first
    assert select_static(g[:1], s[:1], (100, 100)) is None
    assert select_static(np.zeros((0, 5), np.float32), np.zeros(0), (100, 100)) is None
    # a vertical grasp: lm / rm are above and below the centre
    v = np.array([[50.0, 95.0, 20.0, 10.0, -math.pi / 2]], np.float32)
    assert select_static(v, [1.0], (100, 100)) is None  # u = (0, -1): lm = (50, 105) is below the image
    assert select_static(v, [1.0], (100, 106)) == 0
    with pytest.raises(ValueError, match="one score per grasp"):
        select_static(g, s[:2], (100, 100))


def _rot(p: np.ndarray, phi: float) -> np.ndarray:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([c * p[0] - s * p[1], s * p[0] + c * p[1]])


def moving_object_frames(
    seed: int = 0, occluded: range = range(17, 21)
) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[np.ndarray]]:
    """30 frames: an object translating (100, 120) -> (200, 120) and turning 0 -> 25 deg (positive:
    clockwise on screen). Its two grasps (A near its centre, B at its far end, across) are detected
    with 1 px / 1 deg noise and scores that reorder them every frame; a static object elsewhere
    often scores highest; random low-scoring clutter below. In ``occluded`` frames the object's
    grasps are not detected. Returns the frames (grasps, scores) and A's true pose per frame."""
    rng = np.random.default_rng(seed)
    frames, truth = [], []
    for k in range(30):
        f = k / 29
        centre = np.array([100.0 + 100.0 * f, 120.0])
        phi = math.radians(25.0) * f
        a_c = centre + _rot(np.array([-15.0, 0.0]), phi)
        b_c = centre + _rot(np.array([35.0, 0.0]), phi)
        a = np.array([*a_c, 40.0, 12.0, 0.0 + phi])
        b = np.array([*b_c, 20.0, 12.0, math.pi / 2 + phi])
        truth.append(a.copy())
        rows, scores = [], []
        if k not in occluded:
            for g, lo, hi in ((a, 0.5, 0.9), (b, 0.5, 0.95)):
                rows.append(g + np.r_[rng.normal(0, 1.0, 2), 0, 0, rng.normal(0, math.radians(1.0))])
                scores.append(rng.uniform(lo, hi))
        if k == 0:
            scores[0] = 0.99  # the round starts on A
        else:
            rows.append(np.array([300.0, 320.0, 30.0, 12.0, 0.4]) + np.r_[rng.normal(0, 1.0, 2), 0, 0, 0])
            scores.append(rng.uniform(0.6, 0.98))
        for _ in range(10):
            rows.append(
                np.array(
                    [
                        rng.uniform(0, 400),
                        rng.uniform(250, 400),
                        rng.uniform(15, 40),
                        12.0,
                        rng.uniform(-math.pi / 2, math.pi / 2),
                    ]
                )
            )
            scores.append(rng.uniform(0.0, 0.55))
        perm = rng.permutation(len(rows))
        frames.append((np.asarray(rows, np.float32)[perm], np.asarray(scores)[perm]))
    return frames, truth


def test_dynamic_selector_follows_a_moving_turning_object_and_holds_through_occlusion() -> None:
    occluded = range(17, 21)
    frames, truth = moving_object_frames(occluded=occluded)
    sel = DynamicSelector(tau_close=20.0)
    targets = []
    top1_on_a = 0
    for k, (g, s) in enumerate(frames):
        t = sel.update(g, s)
        assert t is not None
        targets.append(t)
        top1 = g[int(np.argmax(s))]
        top1_on_a += bool(np.hypot(*(top1[:2] - truth[k][:2])) < 5)
        if k in occluded:
            assert sel.held and sel.last_index is None
            assert np.array_equal(t, targets[occluded[0] - 1])  # the target from before the occlusion
        else:
            assert not sel.held and sel.last_index is not None
            assert np.hypot(*(t[:2] - truth[k][:2])) < 5  # on grasp A, not on B or the static object
            assert float(angle_diff(t[4], truth[k][4])) < math.radians(5)
    final = targets[-1]
    assert np.hypot(*(final[:2] - truth[-1][:2])) < 4
    assert float(angle_diff(final[4], math.radians(25.0))) < math.radians(4)
    assert np.hypot(*(truth[-1][:2] - truth[0][:2])) > 95  # it did travel
    assert top1_on_a < 15  # top-1 by score alone would have jumped between objects


def test_dynamic_selector_is_deterministic_and_resets() -> None:
    frames, _ = moving_object_frames(seed=3)
    runs = []
    for _ in range(2):
        sel = DynamicSelector(tau_close=20.0, angle_weight=15.0, top=5)
        runs.append([sel.update(g, s) for g, s in frames])
    assert all(np.array_equal(a, b) for a, b in zip(*runs))
    sel.reset()
    assert sel.target is None and sel.frame == 0
    g, s = frames[5]
    t = sel.update(g, s)  # a new round takes the frame's top-1
    assert np.array_equal(t, g[int(np.argmax(s))])


def test_no_candidates_before_a_target_and_far_candidates_are_held() -> None:
    sel = DynamicSelector(tau_close=10.0)
    assert sel.update(np.zeros((0, 5), np.float32), np.zeros(0)) is None and sel.target is None
    first = np.array([[50.0, 50.0, 20.0, 10.0, 0.0]], np.float32)
    assert np.array_equal(sel.update(first, [0.5]), first[0])
    far = np.array([[80.0, 50.0, 20.0, 10.0, 0.0]], np.float32)
    assert np.array_equal(sel.update(far, [0.9]), first[0]) and sel.held
    assert sel.last_distance == pytest.approx(30.0)
    # only the top 5 by score are compared: a close candidate ranked sixth is not taken
    many = np.concatenate([np.tile(far, (5, 1)), first + [1, 0, 0, 0, 0]]).astype(np.float32)
    assert np.array_equal(sel.update(many, [0.9] * 5 + [0.1]), first[0]) and sel.held
    assert DynamicSelector(tau_close=10.0, top=6).update(first, [1]) is not None


def test_angle_term_prefers_the_grasp_with_the_same_orientation() -> None:
    target = np.array([50.0, 50.0, 40.0, 10.0, 0.0], np.float32)
    cands = np.array([[55.0, 50.0, 40.0, 10.0, math.radians(40)], [45.0, 50.0, 40.0, 10.0, 0.0]], np.float32)
    d = grasp_distance(cands, target)  # default lambda = w/2 = 20 px / rad
    assert d[1] == pytest.approx(5.0) and d[0] == pytest.approx(math.hypot(5.0, 20.0 * math.radians(40)))
    assert grasp_distance(cands, target, angle_weight=0.0) == pytest.approx([5.0, 5.0])
    # the half turn is the same grasp
    flipped = np.array([[50.0, 50.0, 40.0, 10.0, -math.pi / 2 + 1e-6]], np.float32)
    assert grasp_distance(flipped, np.array([50, 50, 40, 10, math.pi / 2], np.float32))[0] < 1e-3
    for weight, expect in ((None, 1), (0.0, 0)):
        sel = DynamicSelector(tau_close=30.0, angle_weight=weight)
        sel.update(target[None], [1.0])
        sel.update(cands, [0.9, 0.8])  # equal centre distance: with the angle term the aligned one wins
        assert sel.last_index == expect
    with pytest.raises(ValueError, match="tau_close"):
        DynamicSelector(tau_close=0)
    with pytest.raises(ValueError, match="top"):
        DynamicSelector(tau_close=5, top=0)
