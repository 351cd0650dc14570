"""Keypoint ground truth: hand-computed cases, collisions, radii, vectorised == loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gkdata.render import (
    RenderSettings,
    gaussian_radius,
    gaussian_radius_legacy,
    pad_targets,
    render_targets,
    render_targets_loop,
)

S = RenderSettings(input_size=(64, 48), num_classes=18, stride=4)


def test_single_grasp_by_hand() -> None:
    # horizontal grasp: lm = (21, 26), rm = (41, 26), ct = (31, 26); class of theta 0 with C=18 is 9
    t = render_targets(np.array([[31, 26, 20, 8, 0.0]], np.float32), S)
    assert t.lm.shape == (18, 12, 16) and t.ct.shape == (1, 12, 16)
    assert t.classes.tolist() == [9] and t.kept.tolist() == [True]
    assert t.lm[9, 6, 5] == 1.0 and t.rm[9, 6, 10] == 1.0 and t.ct[0, 6, 7] == 1.0  # floor(p / 4)
    assert (
        t.lm_index.tolist() == [6 * 16 + 5]
        and t.rm_index.tolist() == [6 * 16 + 10]
        and t.ct_index.tolist() == [6 * 16 + 7]
    )
    assert (
        np.allclose(t.lm_offset, [[0.25, 0.5]])
        and np.allclose(t.rm_offset, [[0.25, 0.5]])
        and np.allclose(t.ct_offset, [[0.75, 0.5]])
    )
    assert t.lm[[c for c in range(18) if c != 9]].max() == 0  # nothing in other classes


def test_collision_first_wins_whatever_the_class() -> None:
    g = np.array(
        [
            [31, 26, 20, 8, 0.0],  # kept
            [31.5, 26.5, 20, 8, 0.0],  # same lm and rm pixels and class: a duplicate, dropped
            [33, 26, 24, 8, 0.0],  # lm (21, 26) -> pixel (5, 6) again, rm (45, 26) -> (11, 6): lm collision
            [20, 10, 12, 8, math.pi / 3],  # elsewhere, other class: kept
            [62, 10, 12, 8, 0.0],  # rm beyond the right edge: outside
        ],
        np.float32,
    )
    t = render_targets(g, S)
    assert t.kept.tolist() == [True, False, False, True, False]
    assert (
        t.dropped_collision == 1 and t.duplicate_keypoints == 1 and t.dropped_outside == 1 and t.num_kept == 2
    )
    assert t.distinct_grasps == 3
    assert t.grasp_index.tolist() == [0, 3]


def test_duplicates_counted_apart_from_collisions() -> None:
    # C = 18 (bins of 10 degrees), R = 4. Keypoints by hand, (x, y) input pixels -> pixel floor(p / 4):
    w = math.hypot(20, 3)
    t8 = math.atan2(3, 20)  # 8.53 degrees: class round((8.53 + 90) / 10) = 10; -8.53 degrees: class 8
    g = np.array(
        [
            [31, 26, 20, 8, 0.0],  # 0 lm (21, 26) -> (5, 6), rm (41, 26) -> (10, 6), class 9: kept
            [31, 26, 20, 14, 0.0],  # 1 its jaw-size variant: same cells, same class -> duplicate
            [33, 26, 24, 8, 0.0],  # 2 lm (21, 26) -> (5, 6), rm (45, 26) -> (11, 6): collision (lm)
            [
                33,
                26,
                24,
                12,
                0.0,
            ],  # 3 jaw variant of the collided grasp 2 -> duplicate, not a second collision
            [
                30.5,
                26,
                w,
                8,
                t8,
            ],  # 4 lm (20.5, 24.5) -> (5, 6), rm (40.5, 27.5) -> (10, 6), class 10: collision
            [30.5, 26, w, 8, -t8],  # 5 lm (20.5, 27.5) -> (5, 6), rm (40.5, 24.5) -> (10, 6), class 8: same
            #   cells as 4 but another class -> a collision, not a duplicate
            [30.5, 26, w, 10, -t8],  # 6 jaw variant of 5 -> duplicate
            [20, 10, 12, 8, math.pi / 3],  # 7 elsewhere: kept
            [62, 10, 12, 8, 0.0],  # 8 rm beyond the right edge: outside
            [62, 10, 12, 9, 0.0],  # 9 its jaw variant: also outside (duplicates are counted on the map only)
        ],
        np.float32,
    )
    assert render_targets(g[[4, 5]], S).classes.tolist() == [10]  # (4 kept alone; 5 collides with it)
    t = render_targets(g, S)
    assert t.kept.tolist() == [True, False, False, False, False, False, False, True, False, False]
    assert (t.num_kept, t.dropped_collision, t.duplicate_keypoints, t.dropped_outside) == (2, 3, 3, 2)
    assert (
        t.distinct_grasps == 5
        and t.num_kept + t.dropped_collision + t.duplicate_keypoints + t.dropped_outside == len(g)
    )
    ref = render_targets_loop(g, S)
    assert (ref.dropped_collision, ref.duplicate_keypoints, ref.dropped_outside) == (3, 3, 2)


def test_gaussian_radius_hand_values() -> None:
    # w = h = 10, overlap 0.7: corrected roots (b - sqrt(d)) / 2a ... -> min 0.8167; CenterNet's -> 2.7332
    assert gaussian_radius(10.0, 10.0) == pytest.approx((40 - math.sqrt(1600 - 480)) / 8, abs=1e-9)
    assert gaussian_radius(10.0, 10.0) == pytest.approx(0.8167, abs=1e-4)
    assert gaussian_radius_legacy(10.0, 10.0) == pytest.approx(2.7332, abs=1e-4)


@pytest.mark.parametrize(
    "radius,expected", [("fixed:0", 0), ("fixed:3", 3), ("legacy", None), ("corrected", None)]
)
def test_radius_modes(radius: str, expected: int | None) -> None:
    g = np.array([[128, 128, 100, 40, 0.3]], np.float32)
    t = render_targets(g, RenderSettings((256, 256), 18, 4, radius))
    if expected is not None:
        assert t.radius.tolist() == [expected]
    elif radius == "legacy":
        # CenterNet's formula on w = |lm - rm| / 4 = 25 and h = 20 / 4 = 5
        assert t.radius.tolist() == [int(gaussian_radius_legacy(5.0, 25.0))]
    else:
        assert t.radius.tolist() == [int(gaussian_radius(10.0, 25.0))]
    r = int(t.radius[0])
    c = int(t.classes[0])
    y, x = divmod(int(t.lm_index[0]), 64)
    patch = t.lm[c, y - r - 1 : y + r + 2, x - r - 1 : x + r + 2]
    assert (
        patch.max() == 1.0 and (patch > 0).sum() == (2 * r + 1) ** 2
    )  # disc of diameter 2r+1, clipped square
    if r:
        sigma = (2 * r + 1) / 6
        assert t.lm[c, y, x + 1] == pytest.approx(math.exp(-1 / (2 * sigma**2)), rel=1e-6)


def test_bad_settings() -> None:
    with pytest.raises(ValueError, match="multiples of the stride"):
        RenderSettings((30, 32), 18, 4)
    with pytest.raises(ValueError, match="radius"):
        RenderSettings((32, 32), 18, 4, "huge")


def test_pad_targets() -> None:
    t = render_targets(np.array([[31, 26, 20, 8, 0.0], [20, 10, 12, 8, 1.0]], np.float32), S)
    p = pad_targets(t, 5)
    assert p["mask"].tolist() == [True, True, False, False, False]
    assert p["lm_index"][:2].tolist() == t.lm_index.tolist() and p["lm_offset"].shape == (5, 2)
    assert pad_targets(t, 1)["mask"].tolist() == [True]


@st.composite
def grasp_sets(draw):
    n = draw(st.integers(0, 40))
    rows = [
        draw(
            st.tuples(
                st.floats(-10, 140),
                st.floats(-10, 140),
                st.floats(1, 60),
                st.floats(1, 40),
                st.floats(-math.pi, math.pi),
            )
        )
        for _ in range(n)
    ]
    return np.asarray(rows, np.float32).reshape(-1, 5)


@settings(derandomize=True, max_examples=120, deadline=None, database=None)
@given(grasp_sets(), st.sampled_from(["corrected", "legacy", "fixed:0", "fixed:2"]))
def test_vectorised_equals_loop(g: np.ndarray, radius: str) -> None:
    s = RenderSettings((128, 128), 36, 4, radius)
    a, b = render_targets(g, s), render_targets_loop(g, s)
    for name in ("lm", "rm", "ct", "lm_offset", "rm_offset", "ct_offset"):
        assert np.allclose(getattr(a, name), getattr(b, name), atol=1e-6), name
    for name in ("lm_index", "rm_index", "ct_index", "classes", "radius", "grasp_index", "kept"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert (a.dropped_collision, a.duplicate_keypoints, a.dropped_outside) == (
        b.dropped_collision,
        b.duplicate_keypoints,
        b.dropped_outside,
    )
    assert a.num_kept + a.dropped_collision + a.duplicate_keypoints + a.dropped_outside == len(g)
    # invariants: offsets in [0, 1), kept lm / rm pixels unique, peaks equal 1
    assert ((a.lm_offset >= 0) & (a.lm_offset < 1)).all()
    assert len(set(a.lm_index.tolist())) == a.num_kept == len(set(a.rm_index.tolist()))
    if a.num_kept:
        assert a.lm.reshape(36, -1)[a.classes, a.lm_index].min() == 1.0


def test_render_gt_writes_compact_targets_into_the_store(tmp_path) -> None:
    import json

    from click.testing import CliRunner
    from factories import write_jacquard
    from test_store_ingest import _store_content

    import gkdata
    from gkcli.gkdata_cli import cli
    from gkdata.geometry import affine_grasps, letterbox_matrix
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.render import targets_from_compact
    from gkdata.store import read_derived, validate_store

    write_jacquard(tmp_path / "src", 2, 2, size=200, seed=51)
    store = tmp_path / "j.h5"
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(store)))
    before = _store_content(store)
    r = CliRunner().invoke(cli, ["render-gt", str(store), "--input-size", "128", "--classes", "18", "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert (
        summary["samples"] == 4
        and summary["kept"]
        + summary["dropped_collision"]
        + summary["duplicate_keypoints"]
        + summary["dropped_outside"]
        == summary["grasps"]
    )
    assert summary["distinct_grasps"] == summary["kept"] + summary["dropped_collision"]
    assert summary["collision_drop_rate"] == pytest.approx(
        summary["dropped_collision"] / max(1, summary["distinct_grasps"])
    )
    assert validate_store(store) == [] and _store_content(store) == before  # samples untouched
    arrays, attrs = read_derived(store, "targets")
    assert attrs["settings"]["input_size"] == [128, 128] and attrs["settings"]["num_classes"] == 18
    s = gkdata.open_store(store)
    settings = RenderSettings((128, 128), 18, 4)
    for key in s.keys:
        smp = s[key]
        want = render_targets(affine_grasps(smp.grasps, letterbox_matrix((200, 200), (128, 128))), settings)
        got = targets_from_compact(arrays, attrs, key)
        for name in ("lm", "rm", "ct", "lm_offset", "rm_offset", "ct_offset"):
            assert np.allclose(getattr(got, name), getattr(want, name), atol=1e-6), name
        for name in ("lm_index", "classes", "grasp_index", "kept"):
            assert np.array_equal(getattr(got, name), getattr(want, name)), name
        assert (got.dropped_collision, got.duplicate_keypoints) == (
            want.dropped_collision,
            want.duplicate_keypoints,
        )
    # again with other settings: replaced, not duplicated
    assert CliRunner().invoke(cli, ["render-gt", str(store), "--radius", "fixed:2"]).exit_code == 0
    _, attrs2 = read_derived(store, "targets")
    assert attrs2["settings"]["radius"] == "fixed:2" and attrs2["settings"]["input_size"] == [512, 512]
    r = CliRunner().invoke(cli, ["render-gt", str(store), "--radius", "nope"])
    assert r.exit_code == 2 and "radius" in r.stderr


def test_show_gt_overlays_rendered_targets(tmp_path) -> None:
    from click.testing import CliRunner
    from factories import write_jacquard
    from rerun.chunk import RrdReader

    from gkcli.gkdata_cli import cli
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.viz import gt_overlay

    write_jacquard(tmp_path / "src", 1, 1, size=128, seed=52)
    store = tmp_path / "j.h5"
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(store)))
    r = CliRunner().invoke(cli, ["show", str(store), "--gt", "--save", str(tmp_path / "a.rrd")])
    assert r.exit_code == 3 and "render-gt" in r.stderr  # nothing rendered yet: says what to run
    assert CliRunner().invoke(cli, ["render-gt", str(store), "--input-size", "64"]).exit_code == 0
    r = CliRunner().invoke(cli, ["show", str(store), "--gt", "--save", str(tmp_path / "a.rrd")])
    assert r.exit_code == 0, r.output
    paths = {str(c.entity_path) for c in RrdReader(str(tmp_path / "a.rrd")).stream()}
    assert any(p.endswith("/gt/heatmaps") for p in paths) and any(
        p.endswith("/gt/kept_grasps") for p in paths
    )
    # the overlay puts the lm peak (blue) where the keypoint is, in store pixels
    g = np.array([[64, 64, 40, 10, 0.0]], np.float32)  # store 128 px -> input 64: scale 0.5
    m = np.array([[0.5, 0, 0], [0, 0.5, 0]])
    t = render_targets(g * np.array([0.5, 0.5, 0.5, 0.5, 1], np.float32), RenderSettings((64, 64), 18, 4))
    ov = gt_overlay((128, 128), t, m)
    assert ov[64, 44, 2] == 255 and ov[64, 84, 0] == 255 and ov[64, 64, 1] > 0  # lm (44, 64), rm (84, 64), ct
    assert ov[10, 10, 3] == 0


def test_duplicates_and_collisions_on_the_real_jacquard_samples(samples, tmp_path) -> None:
    """The 10 real Jacquard images: 941 lines, 268 distinct ``x;y;theta;opening`` (the rest repeat
    a grasp at another jaw size). At 512 px / 36 classes / stride 4 each repeat shares the first
    copy's keypoint pixels and class (673 duplicates); 5 of the 268 distinct grasps collide."""
    import gkdata
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.render import render_store

    store = tmp_path / "j.h5"
    ingest(IngestOptions("jacquard", str(samples / "jacquard"), str(store)))
    lines = [
        ln.strip()
        for f in sorted((samples / "jacquard").rglob("*_grasps.txt"))
        for ln in f.read_text().splitlines()
        if ln.strip()
    ]
    by_image = {}
    for f in sorted((samples / "jacquard").rglob("*_grasps.txt")):
        by_image[f.name] = {
            tuple(ln.strip().split(";")[:4]) for ln in f.read_text().splitlines() if ln.strip()
        }
    distinct_lines = sum(len(v) for v in by_image.values())
    s = gkdata.open_store(store)
    arrays, attrs = render_store(s, RenderSettings((512, 512), 36, 4))
    s.close()
    m = attrs["summary"]
    assert (len(lines), distinct_lines) == (941, 268)
    assert m["grasps"] == 941 and m["distinct_grasps"] == distinct_lines == 268
    assert (m["kept"], m["duplicate_keypoints"], m["dropped_collision"], m["dropped_outside"]) == (
        263,
        673,
        5,
        0,
    )
    assert m["collision_drop_rate"] == pytest.approx(5 / 268)
    assert arrays["duplicate_keypoints"].sum() == 673 and arrays["dropped_collision"].sum() == 5


def test_stored_targets_reads_what_render_gt_stored_and_names_what_is_missing(tmp_path) -> None:
    from factories import write_jacquard

    from gkdata.ingest import IngestOptions, ingest
    from gkdata.render import render_store, stored_targets
    from gkdata.store import open_store, write_derived

    write_jacquard(tmp_path / "src", 1, 2, size=128, seed=53)
    path = tmp_path / "j.h5"
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(path)))
    store = open_store(path)
    with pytest.raises(LookupError, match="render-gt"):
        stored_targets(store, store.keys[0])
    arrays, attrs = render_store(store, RenderSettings((64, 64), 18, 4))
    write_derived(path, "targets", arrays, attrs)
    store = open_store(path)
    t, m = stored_targets(store, store.keys[1])
    np.testing.assert_allclose(m, [[0.5, 0, 0], [0, 0.5, 0]])  # 128 px letterboxed to 64
    assert t.kept.any() and t.lm.shape == (18, 16, 16) and len(t.classes) == int(t.kept.sum())
    with pytest.raises(LookupError, match="stale"):
        stored_targets(store, "no-such-key")
