"""gkdata.curation and ``gkdata build-ajd``: the coverage ratio, rule decisions, the AJD store."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import shapely
from click.testing import CliRunner
from factories import write_jacquard

from gkcli.curate_cli import build_ajd
from gkdata import curation as curate
from gkdata.curation import (
    CurationParams,
    JournalEntry,
    JournalWriter,
    RatioTable,
    coverage_ratio,
    coverage_ratio_exact,
    decide,
    grasp_union_mask,
    ratios_for_store,
    resize_sample,
    rule_decision,
    sample_ratio,
    warp_depth,
)
from gkdata.curation import ajd as ajd_module
from gkdata.curation import ratio as ratio_module
from gkdata.geometry import affine_grasps, grasps_to_corners, letterbox_matrix
from gkdata.ingest import IngestOptions, ingest
from gkdata.sample import Sample
from gkdata.schemas import load_schema, validate
from gkdata.store import StoreBuilder, open_store, read_derived, write_derived


def _square_mask(size: int = 40, lo: int = 10, hi: int = 30) -> np.ndarray:
    m = np.zeros((size, size), np.uint8)
    m[lo:hi, lo:hi] = 1  # pixels 10..29: the square [9.5, 29.5] x [9.5, 29.5]
    return m


def _g(*rows: tuple[float, float, float, float, float]) -> np.ndarray:
    return np.asarray(rows, np.float32).reshape(-1, 5)


# --------------------------------------------------------------------------------------------
# the ratio: hand-computed cases
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fn", [coverage_ratio, coverage_ratio_exact])
def test_half_of_a_square(fn) -> None:
    m = _square_mask()
    # left half: x in [9.5, 19.5], full height [9.5, 29.5]
    assert fn(_g((14.5, 19.5, 10, 20, 0)), m) == pytest.approx(0.5, abs=1e-9)
    # the same half with the opening vertical (theta = -pi/2: w runs along y, h along x)
    assert fn(_g((14.5, 19.5, 20, 10, -math.pi / 2)), m) == pytest.approx(0.5, abs=1e-6)
    # top half, rectangle larger than the square sideways: only the object part counts
    assert fn(_g((19.5, 14.5, 60, 10, 0)), m) == pytest.approx(0.5, abs=1e-9)
    # a rotated rectangle covering everything
    assert fn(_g((19.5, 19.5, 40, 40, math.pi / 4)), m) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("fn", [coverage_ratio, coverage_ratio_exact])
def test_overlaps_not_double_counted(fn) -> None:
    m = _square_mask()
    half = (14.5, 19.5, 10, 20, 0)
    assert fn(_g(half, half, half), m) == pytest.approx(0.5, abs=1e-9)
    # left half and the top half overlap in a quarter: 1/2 + 1/2 - 1/4
    assert fn(_g(half, (19.5, 14.5, 20, 10, 0)), m) == pytest.approx(0.75, abs=1e-9)
    # a cross of two rotated rectangles: ours agrees with the exact value
    cross = _g((19.5, 19.5, 30, 6, math.pi / 4), (19.5, 19.5, 30, 6, -math.pi / 4))
    assert fn(cross, m) == pytest.approx(coverage_ratio_exact(cross, m), abs=0.02)
    assert fn(cross, m) < coverage_ratio_exact(cross[:1], m) * 2  # not the sum of the two


@pytest.mark.parametrize("fn", [coverage_ratio, coverage_ratio_exact])
def test_rectangles_outside_the_mask_do_not_count(fn) -> None:
    m = _square_mask()
    assert fn(_g((3, 3, 4, 4, 0.3), (36, 20, 5, 30, 0)), m) == 0.0
    assert fn(np.zeros((0, 5), np.float32), m) == 0.0
    # half in, half out: only the inside half of the rectangle counts
    assert fn(_g((9.5, 19.5, 10, 20, 0)), m) == pytest.approx(0.25, abs=1e-9)
    # far outside the image
    assert fn(_g((-500, 2000, 40, 40, 0.1)), m) == 0.0


def test_empty_mask_has_no_ratio() -> None:
    for fn in (coverage_ratio, coverage_ratio_exact):
        with pytest.raises(ValueError, match="empty"):
            fn(_g((10, 10, 5, 5, 0)), np.zeros((20, 20), np.uint8))


def test_sample_ratio_reasons() -> None:
    rgb = np.zeros((40, 40, 3), np.uint8)
    g = _g((14.5, 19.5, 10, 20, 0))
    assert sample_ratio(Sample("a", "jacquard", rgb=rgb, grasps=g)).reason == "no_mask"
    r = sample_ratio(Sample("b", "jacquard", rgb=rgb, grasps=g, mask=np.zeros((40, 40), np.uint8)))
    assert (r.ratio, r.reason, r.grasps) == (None, "empty_mask", 1)
    r = sample_ratio(
        Sample("c", "jacquard", rgb=rgb, grasps=np.zeros((0, 5), np.float32), mask=_square_mask())
    )
    assert (r.ratio, r.reason) == (None, "no_grasps")
    r = sample_ratio(Sample("d", "jacquard", rgb=rgb, grasps=g, mask=_square_mask() * 255))  # 0/255 masks too
    assert r.reason is None and r.ratio == pytest.approx(0.5)


def test_union_mask_is_centre_sampling_up_to_edge_rounding() -> None:
    """Filled pixels are those whose centre is inside the rectangle, but for pixels whose centre
    lies within a fraction of a pixel of a slanted edge (OpenCV's rounding); no bias in area."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:60, 0:60]
    dists, got_px, want_px = [], 0, 0
    for _ in range(400):
        g = _g(
            (
                rng.uniform(10, 50),
                rng.uniform(10, 50),
                rng.uniform(1.5, 40),
                rng.uniform(1.5, 30),
                rng.uniform(-math.pi / 2, math.pi / 2),
            )
        )
        got = grasp_union_mask(g, (60, 60))
        poly = shapely.Polygon(grasps_to_corners(g)[0])
        inside = shapely.contains_xy(poly, xx, yy)
        got_px, want_px = got_px + int(got.sum()), want_px + int(inside.sum())
        wrong = got != inside
        if wrong.any():
            dists += list(shapely.distance(poly.exterior, shapely.points(xx[wrong], yy[wrong])))
    d = np.asarray(dists)
    assert len(d) < 0.03 * want_px  # few pixels differ
    assert np.percentile(d, 99) < 0.4 and d.max() < 1.0  # and only next to an edge
    assert abs(got_px - want_px) < 0.01 * want_px  # no bias
    # axis-aligned edges are exact: pixel centres strictly inside, nothing else
    m = grasp_union_mask(_g((10.0, 10.0, 7.0, 3.0, 0.0)), (20, 20))
    assert np.array_equal(np.argwhere(m), np.argwhere(np.pad(np.ones((3, 7), bool), ((9, 8), (7, 6)))))


# --------------------------------------------------------------------------------------------
# agreement with the exact computation
# --------------------------------------------------------------------------------------------


def _real_jacquard(samples: Path) -> list[Sample]:
    from gkdata.readers import make_reader

    reader = make_reader("jacquard", str(samples / "jacquard"))
    refs, _ = reader.discover()
    return [reader.read(r) for r in refs]


def test_agreement_on_the_real_samples(samples: Path) -> None:
    real = _real_jacquard(samples)
    assert len(real) == 10
    diffs = [abs(coverage_ratio(s.grasps, s.mask) - coverage_ratio_exact(s.grasps, s.mask)) for s in real]
    assert max(diffs) < 0.01, diffs
    # and both are proper shares: the real images span covered and partly covered objects
    ratios = [coverage_ratio(s.grasps, s.mask) for s in real]
    assert min(ratios) < 0.8 < max(ratios) <= 1.0


def test_agreement_on_generated_images() -> None:
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(25):
        size = 256
        mask = np.zeros((size, size), np.uint8)
        cv2.ellipse(
            mask,
            (int(rng.integers(90, 160)), int(rng.integers(90, 160))),
            (int(rng.integers(20, 70)), int(rng.integers(20, 70))),
            float(rng.uniform(0, 180)),
            0,
            360,
            1,
            -1,
        )
        n = int(rng.integers(1, 60))
        g = np.stack(
            [
                rng.uniform(60, 200, n),
                rng.uniform(60, 200, n),
                rng.uniform(10, 60, n),
                rng.uniform(5, 30, n),
                rng.uniform(-math.pi / 2, math.pi / 2, n),
            ],
            1,
        ).astype(np.float32)
        worst = max(worst, abs(coverage_ratio(g, mask) - coverage_ratio_exact(g, mask)))
    assert worst < 0.01


def test_agreement_on_factory_store_images(tmp_path: Path) -> None:
    truth = write_jacquard(tmp_path / "src", 3, 2, seed=5, smooth=True)
    for k in truth.keys:
        a, b = (
            coverage_ratio(truth.grasps[k], truth.mask[k]),
            coverage_ratio_exact(truth.grasps[k], truth.mask[k]),
        )
        assert abs(a - b) < 0.01 and 0 < a < 1


# --------------------------------------------------------------------------------------------
# decisions
# --------------------------------------------------------------------------------------------


def test_rule_thresholds() -> None:
    assert rule_decision(0.81) == "keep"
    assert rule_decision(0.8) == "pending"  # "larger than 0.8"
    assert rule_decision(0.5) == "pending"
    assert rule_decision(0.2) == "pending"  # "less than 0.2"
    assert rule_decision(0.19) == "drop"
    assert rule_decision(0.0) == "drop" and rule_decision(1.0) == "keep"
    assert rule_decision(0.55, keep_above=0.5, drop_below=0.1) == "keep"
    with pytest.raises(ValueError, match="must not exceed"):
        CurationParams(keep_above=0.3, drop_below=0.6)
    with pytest.raises(ValueError, match="keep_above"):
        CurationParams(keep_above=1.5)
    with pytest.raises(ValueError, match="pending"):
        CurationParams(pending="maybe")


def _entry(key: str, decision: str, reviewer: str = "ana", reason: str | None = None) -> JournalEntry:
    return JournalEntry(key, decision, reviewer, "2025-01-01T00:00:00Z", reason)


def test_reviewer_decisions_override_rules() -> None:
    table = RatioTable(
        ["hi", "mid", "low", "empty", "mid2"],
        np.array([0.9, 0.5, 0.1, np.nan, 0.6]),
        np.array([3, 4, 5, 6, 7]),
        ["", "", "", "empty_mask", ""],
    )
    eff = {
        "hi": _entry("hi", "reject", reason="implausible"),
        "low": _entry("low", "keep", "bo"),
        "empty": _entry("empty", "keep"),
        "mid2": _entry("mid2", "skip"),
        "ghost": _entry("ghost", "keep"),
    }
    d = {x.key: x for x in decide(table, CurationParams(), eff)}
    assert (d["hi"].decision, d["hi"].origin, d["hi"].rule, d["hi"].reason) == (
        "drop",
        "ana",
        "keep",
        "implausible",
    )
    assert (d["low"].decision, d["low"].origin, d["low"].rule) == ("keep", "bo", "drop")
    assert (d["mid"].decision, d["mid"].origin) == ("pending", "rule")
    assert (d["mid2"].decision, d["mid2"].reviewed) == ("pending", "skip")  # a skip leaves it pending
    assert (d["empty"].decision, d["empty"].reason) == ("drop", "empty_mask")  # no ratio: cannot be kept
    assert list(d) == table.keys  # unknown journal keys ignored, store order kept
    queue = curate.review_queue(list(d.values()))
    assert [x.key for x in queue] == ["mid", "mid2"]  # skipped ones last


# --------------------------------------------------------------------------------------------
# resizing through one affine
# --------------------------------------------------------------------------------------------


def test_depth_nan_stays_nan_and_does_not_bleed() -> None:
    depth = np.full((128, 128), 1.5, np.float32)
    depth[:, 64:] = 2.0
    depth[20:60, 20:60] = np.nan  # a hole: 40 px -> 20 px
    depth[100, 100] = np.nan  # one stray invalid pixel
    m = letterbox_matrix((128, 128), (64, 64))
    out = warp_depth(depth, m, (64, 64))
    assert out.dtype == np.float32 and out.shape == (64, 64)
    assert np.isnan(out[12:28, 12:28]).all()  # the hole is still a hole
    nan = np.isnan(out)
    assert nan.sum() <= 22 * 22  # and it did not grow by more than a pixel each side
    assert nan[45:55, 45:55].sum() <= 1  # the stray pixel is not spread (at most the one sampled on it)
    v = out[~nan]
    assert v.min() >= 1.5 - 1e-6 and v.max() <= 2.0 + 1e-6  # no zeros mixed in at the hole's edge
    # plain bilinear warping would have made a NaN ring: our valid pixels next to the hole are valid
    assert np.isfinite(out[30, 12:28]).all()


def test_resize_one_affine_dot_and_grasps() -> None:
    """A dot drawn at a grasp corner lands where the transformed corner says (CONVENTIONS)."""
    rng = np.random.default_rng(3)
    w, h = 200, 120  # non-square: letterbox padding on y
    g = _g((80, 60, 40, 16, 0.4), (120, 50, 30, 10, -1.2))
    rgb = np.zeros((h, w, 3), np.uint8)
    corner = grasps_to_corners(g)[0, 2]
    px, py = int(round(float(corner[0]))), int(round(float(corner[1])))
    cv2.circle(rgb, (px, py), 3, (255, 255, 255), -1)
    mask = np.zeros((h, w), np.uint8)
    mask[40:80, 60:140] = 1
    depth = rng.uniform(1, 2, (h, w)).astype(np.float32)
    s = Sample("k", "jacquard", rgb=rgb, depth=depth, mask=mask, grasps=g)
    out, m = resize_sample(s, 100)
    assert out.rgb.shape == (100, 100, 3) and out.depth.shape == (100, 100) and out.mask.shape == (100, 100)
    np.testing.assert_allclose(m, letterbox_matrix((w, h), (100, 100)))
    # grasps through the same matrix, every line kept
    np.testing.assert_array_equal(out.grasps, affine_grasps(g, m))
    want = m[:, :2] @ np.array([px, py], np.float64) + m[:, 2]
    lum = out.rgb[..., 0].astype(np.float64)
    yy, xx = np.mgrid[0:100, 0:100]
    got = np.array([(lum * xx).sum() / lum.sum(), (lum * yy).sum() / lum.sum()])
    assert np.abs(got - want).max() < 0.35, (got, want)
    # the transformed corner of the transformed grasp is the transformed corner
    np.testing.assert_allclose(grasps_to_corners(out.grasps)[0, 2], m[:, :2] @ corner + m[:, 2], atol=1e-3)
    # the mask stays a label image; padding rows are 0
    assert set(np.unique(out.mask)) <= {0, 1} and not out.mask[:15].any()


# --------------------------------------------------------------------------------------------
# build-ajd end to end
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def gen_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("gen")
    write_jacquard(root / "src", 4, 2, size=128, seed=11, smooth=True)
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "j.h5")))
    return root / "j.h5"


@pytest.fixture()
def store(gen_store: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "j.h5"
    shutil.copy(gen_store, dst)
    return dst


def _thresholds(path: Path) -> tuple[float, float, dict[str, float]]:
    """Thresholds that split the generated store's ratios into keep / pending / drop (>= 2 each)."""
    st_ = open_store(path)
    r = {k: coverage_ratio(st_[k].grasps, st_[k].mask) for k in st_.keys}
    st_.close()
    v = sorted(r.values())
    drop_below = (v[1] + v[2]) / 2
    keep_above = (v[-3] + v[-2]) / 2
    return keep_above, drop_below, r


def _run(args: list[str]) -> tuple[int, str, str]:
    res = CliRunner().invoke(build_ajd, args)
    return res.exit_code, res.stdout, res.stderr


def _content(path: Path) -> dict[str, tuple]:
    s = open_store(path)
    out = {}
    for k in s.keys:
        x = s[k]
        out[k] = (
            x.rgb.tobytes(),
            np.nan_to_num(x.depth, nan=-1).tobytes(),
            x.mask.tobytes(),
            x.grasps.tobytes(),
            json.dumps(s.extra(k), sort_keys=True),
        )
    s.close()
    return out


def test_build_ajd_end_to_end(store: Path, tmp_path: Path) -> None:
    keep_above, drop_below, ratios = _thresholds(store)
    out, csv_path = tmp_path / "ajd.h5", tmp_path / "r.csv"
    code, stdout, _ = _run(
        [
            str(store),
            "-o",
            str(out),
            "--keep-above",
            str(keep_above),
            "--drop-below",
            str(drop_below),
            "--size",
            "64",
            "--report",
            str(csv_path),
            "--json",
        ]
    )
    assert code == 0
    rep = json.loads(stdout)
    assert validate(rep, load_schema("ajd-report")) == []
    want_keep = sorted(k for k, r in ratios.items() if r > keep_above)
    want_drop = sorted(k for k, r in ratios.items() if r < drop_below)
    assert (rep["kept"], rep["dropped"], rep["pending"]) == (
        len(want_keep),
        len(want_drop),
        8 - len(want_keep) - len(want_drop),
    )
    assert rep["kept"] >= 2 and rep["dropped"] >= 2 and rep["pending"] >= 2
    assert rep["ratios"]["cached"] is False and rep["written"] and rep["resized"] == rep["kept"]
    assert sum(rep["ratio_histogram"]["counts"]) == 8

    src, ajd = open_store(store), open_store(out)
    assert ajd.source == "ajd" and sorted(ajd.keys) == want_keep
    assert [k for k in src.keys if k in want_keep] == ajd.keys  # source order
    for k in ajd.keys:
        a, s = ajd[k], src[k]
        assert a.rgb.shape == (64, 64, 3) and a.depth.shape == (64, 64) and a.stereo_depth.shape == (64, 64)
        assert a.mask.shape == (64, 64) and set(np.unique(a.mask)) <= {0, 1}
        m = letterbox_matrix((128, 128), (64, 64))
        np.testing.assert_array_equal(a.grasps, affine_grasps(s.grasps, m))  # every line, one affine
        assert len(a.grasps) == len(s.grasps)
        ex = ajd.extra(k)
        assert (
            ex["decision"] == "keep"
            and ex["origin"] == "rule"
            and ex["ratio"] == pytest.approx(ratios[k], abs=1e-12)
        )
    assert rep["grasps"]["in_output"] == sum(len(ajd[k].grasps) for k in ajd.keys)
    # the ratios are cached in the source store with their parameters
    arrays, attrs = read_derived(src, "curation_ratios")
    assert attrs["params"] == curate.RATIO_PARAMS and list(arrays["keys"]) == src.keys
    src.close()
    ajd.close()
    from gkdata.store import validate_store

    assert (
        validate_store(out) == [] and validate_store(store) == []
    )  # schemas/store.schema.json: curation groups, extra

    # the report CSV
    lines = csv_path.read_text().splitlines()
    assert lines[0] == "key,ratio,grasps,decision,origin" and len(lines) == 9
    rows = {ln.split(",")[0]: ln.split(",") for ln in lines[1:]}
    for k, r in ratios.items():
        want = "keep" if k in want_keep else "drop" if k in want_drop else "pending"
        assert rows[k][3] == want and rows[k][4] == "rule" and float(rows[k][1]) == pytest.approx(r, abs=1e-6)


def test_build_ajd_text_output_and_pending_include(store: Path, tmp_path: Path) -> None:
    keep_above, drop_below, _ = _thresholds(store)
    code, stdout, _ = _run(
        [
            str(store),
            "-o",
            str(tmp_path / "a.h5"),
            "--keep-above",
            str(keep_above),
            "--drop-below",
            str(drop_below),
            "--size",
            "32",
            "--pending",
            "include",
        ]
    )
    assert code == 0
    assert "ratio histogram" in stdout and "kept" in stdout and "pending" in stdout and "#" in stdout
    a = open_store(tmp_path / "a.h5")
    decisions = sorted({a.extra(k)["decision"] for k in a.keys})
    assert decisions == ["keep", "pending"] and a[0].rgb.shape == (32, 32, 3)


def test_ratio_cache_reused_and_recomputed(store: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    table, cached = ratios_for_store(store)
    assert not cached
    calls = []
    real = ratio_module.compute_ratios
    monkeypatch.setattr(ratio_module, "compute_ratios", lambda *a, **k: calls.append(1) or real(*a, **k))
    table2, cached2 = ratios_for_store(store)
    assert cached2 and not calls and table2.keys == table.keys
    np.testing.assert_array_equal(table2.ratio, table.ratio)
    # a cache made with other parameters is recomputed (and replaced)
    arrays, attrs = read_derived(store, "curation_ratios")
    write_derived(store, "curation_ratios", arrays, dict(attrs, params=dict(attrs["params"], version=0)))
    table3, cached3 = ratios_for_store(store)
    assert not cached3 and calls == [1]
    np.testing.assert_array_equal(table3.ratio, table.ratio)
    assert read_derived(store, "curation_ratios")[1]["params"] == curate.RATIO_PARAMS


def test_idempotent_and_incremental(store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    keep_above, drop_below, ratios = _thresholds(store)
    out = tmp_path / "ajd.h5"
    args = [
        str(store),
        "-o",
        str(out),
        "--keep-above",
        str(keep_above),
        "--drop-below",
        str(drop_below),
        "--size",
        "64",
        "--json",
    ]
    assert _run(args)[0] == 0
    first = _content(out)
    stamp = out.stat().st_mtime_ns, out.read_bytes()

    # again, nothing new: nothing resized, the file untouched, the same content
    code, stdout, _ = _run(args)
    rep = json.loads(stdout)
    assert code == 0 and rep["written"] is False and rep["resized"] == 0 and rep["ratios"]["cached"]
    assert (out.stat().st_mtime_ns, out.read_bytes()) == stamp and _content(out) == first

    # a reviewer keeps one pending image: only that sample is added, the rest copied as stored
    pending = sorted((r, k) for k, r in ratios.items() if drop_below <= r <= keep_above)
    new_key = pending[0][1]
    with JournalWriter(store, reviewer="ana") as w:
        w.record(new_key, "keep")
    resized: list[str] = []
    real = ajd_module.resize_sample
    monkeypatch.setattr(ajd_module, "resize_sample", lambda s, size: resized.append(s.key) or real(s, size))
    code, stdout, _ = _run(args)
    rep = json.loads(stdout)
    assert code == 0 and rep["written"] and resized == [new_key]
    assert rep["resized"] == 1 and rep["copied"] == len(first) and rep["kept"] == len(first) + 1
    second = _content(out)
    assert set(second) == set(first) | {new_key}
    assert {k: v for k, v in second.items() if k != new_key} == first
    assert json.loads(second[new_key][4]) == {
        "ratio": pytest.approx(ratios[new_key]),
        "decision": "keep",
        "origin": "ana",
        "reason": None,
    }

    # a different size resizes everything
    resized.clear()
    code, stdout, _ = _run(args[:-3] + ["--size", "48", "--json"])
    assert code == 0 and sorted(resized) == sorted(second) and open_store(out)[0].rgb.shape == (48, 48, 3)


def _tiny_store(path: Path) -> None:
    """A store with an empty-mask image, one without grasps and one fully covered."""
    rgb = np.zeros((40, 40, 3), np.uint8)
    m = _square_mask()
    with StoreBuilder(path, source="jacquard") as b:
        b.add_sample(
            Sample(
                "a_empty", "jacquard", rgb=rgb, mask=np.zeros((40, 40), np.uint8), grasps=_g((5, 5, 4, 4, 0))
            )
        )
        b.add_sample(Sample("b_nograsp", "jacquard", rgb=rgb, mask=m, grasps=np.zeros((0, 5), np.float32)))
        b.add_sample(Sample("c_full", "jacquard", rgb=rgb, mask=m, grasps=_g((19.5, 19.5, 30, 30, 0))))
        b.set_report({"finished": "2025-01-01T00:00:00Z"})


def test_dropped_with_reason(tmp_path: Path) -> None:
    _tiny_store(tmp_path / "t.h5")
    code, stdout, _ = _run(
        [
            str(tmp_path / "t.h5"),
            "-o",
            str(tmp_path / "a.h5"),
            "--size",
            "20",
            "--json",
            "--report",
            str(tmp_path / "r.csv"),
        ]
    )
    rep = json.loads(stdout)
    assert code == 0 and rep["kept"] == 1 and rep["dropped"] == 2
    assert rep["dropped_by_reason"] == {"empty_mask": 1, "no_grasps": 1}
    assert (tmp_path / "r.csv").read_text().splitlines()[1:] == [
        "a_empty,,1,drop,rule",
        "b_nograsp,,0,drop,rule",
        "c_full,1.000000,1,keep,rule",
    ]
    assert open_store(tmp_path / "a.h5").keys == ["c_full"]


def test_build_ajd_errors(store: Path, tmp_path: Path) -> None:
    code, _, err = _run([str(store), "-o", str(store)])
    assert code == 2 and "is the source store" in err  # refused before any work (usage error)
    other = tmp_path / "other.h5"
    other.write_text("not a store")
    code, _, err = _run([str(store), "-o", str(other)])
    assert (
        code == 3
        and "is not a gkdata store" in err
        and "Traceback" not in err
        and other.read_text() == "not a store"
    )
    code, _, err = _run(
        [str(store), "-o", str(store.with_name("j2.h5"))]
    )  # a real store, but no AJD: refused
    assert code == 0  # (fresh output is fine)
    shutil.copy(store, tmp_path / "plain.h5")
    code, _, err = _run([str(store), "-o", str(tmp_path / "plain.h5")])
    assert code == 3 and "not an AJD store" in err
    code, _, err = _run(
        [str(store), "-o", str(tmp_path / "x.h5"), "--keep-above", "0.3", "--drop-below", "0.6"]
    )
    assert code == 2 and "must not exceed" in err and not (tmp_path / "x.h5").exists()
    code, _, err = _run(
        [str(store), "-o", str(tmp_path / "y.h5"), "--report", str(tmp_path / "nope" / "r.csv")]
    )
    assert code == 3 and "does not exist" in err


def test_report_ratios_on_the_real_samples_match_shapely(samples: Path, tmp_path: Path) -> None:
    """build-ajd on a store ingested from the real Jacquard samples: every ratio of the --report CSV
    agrees with the exact shapely computation on the source files within 0.01, and the rule
    decisions follow those ratios."""
    store = tmp_path / "real.h5"
    rep = ingest(IngestOptions("jacquard", str(samples / "jacquard"), str(store)))
    assert rep["samples"] == 10
    csv_path = tmp_path / "r.csv"
    code, stdout, _ = _run([str(store), "-o", str(tmp_path / "ajd.h5"), "--report", str(csv_path), "--json"])
    assert code == 0
    rows = {ln.split(",")[0]: ln.split(",") for ln in csv_path.read_text().splitlines()[1:]}
    exact = {s.key: coverage_ratio_exact(s.grasps, s.mask) for s in _real_jacquard(samples)}
    assert set(rows) == set(exact)
    for k, r in exact.items():
        assert abs(float(rows[k][1]) - r) < 0.01, (k, rows[k], r)
        want = "keep" if float(rows[k][1]) > 0.8 else "drop" if float(rows[k][1]) < 0.2 else "pending"
        assert rows[k][3] == want and rows[k][4] == "rule"
    out = json.loads(stdout)
    assert out["kept"] == sum(r[3] == "keep" for r in rows.values()) and out["kept"] >= 1
    ajd = open_store(tmp_path / "ajd.h5")
    kept = [k for k, r in rows.items() if r[3] == "keep"]
    assert sorted(ajd.keys) == sorted(kept)
    for k in kept:  # every annotation line kept, images 512 x 512
        assert len(ajd[k].grasps) == int(rows[k][2]) and ajd[k].rgb.shape == (512, 512, 3)
    ajd.close()
