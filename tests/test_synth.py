"""Synthetic datasets: the real readers ingest them unchanged and give back the generator's truth."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import gkdata
from gkcli.gkdata_cli import cli
from gkdata.geometry import angle_diff, grasps_to_keypoints
from gkdata.ingest import IngestOptions, ingest
from gkdata.synth import DEFECTS, SynthOptions, synth_dataset


def _tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def _same_grasps(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    return (
        a.shape == b.shape
        and np.allclose(a[:, :4], b[:, :4], atol=tol)
        and bool((angle_diff(a[:, 4], b[:, 4]) < 1e-4).all())
    )


@pytest.fixture(scope="module")
def jac(tmp_path_factory):
    root = tmp_path_factory.mktemp("synj")
    m = synth_dataset(
        SynthOptions("jacquard", 24, str(root / "src"), seed=3, size=256, defect_fraction=0.5), keep=True
    )
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "j.h5")))
    return root, m


@pytest.fixture(scope="module")
def cor(tmp_path_factory):
    root = tmp_path_factory.mktemp("sync")
    m = synth_dataset(SynthOptions("cornell", 6, str(root / "src"), seed=4), keep=True)
    ingest(
        IngestOptions(
            "cornell", str(root / "src"), str(root / "c.h5"), object_map=str(root / "src" / "object_map.txt")
        )
    )
    return root, m


def test_jacquard_round_trip_equals_generator_truth(jac) -> None:
    root, m = jac
    s = gkdata.open_store(root / "j.h5")
    truth = {t.key: t for t in m["truth"]}
    assert sorted(s.keys) == sorted(truth) and len(s) == 24
    assert s.ingest_report["problems"] == sum(
        1 for t in truth.values() if len(t.grasps) == 0
    )  # only 'no_grasps'
    for key, t in truth.items():
        smp = s[key]
        assert smp.object_id == t.object_id
        assert np.array_equal(smp.rgb, t.rgb) and np.array_equal(smp.mask, t.mask)
        assert np.array_equal(smp.depth, t.depth)
        assert np.array_equal(smp.stereo_depth, t.stereo_depth, equal_nan=True)
        assert _same_grasps(smp.grasps, t.grasps, 1e-4)


def test_cornell_round_trip_equals_generator_truth(cor) -> None:
    root, m = cor
    s = gkdata.open_store(root / "c.h5")
    truth = {t.key: t for t in m["truth"]}
    assert sorted(s.keys) == sorted(truth)
    nan_frames = {i["key"] for i in m["images"] if i["nan_rectangle"]}
    dropped = {p.key for p in s.problems if p.kind == "nan_corner"}
    assert dropped == nan_frames  # every planted NaN rectangle is dropped and reported, nothing else
    assert s.background_names == ["pcdb0001", "pcdb0002"]
    for key, t in truth.items():
        smp = s[key]
        assert smp.object_id == t.object_id and smp.background is not None
        assert np.array_equal(smp.rgb, t.rgb)
        assert _same_grasps(smp.grasps, t.grasps, 2e-3) and _same_grasps(smp.neg_grasps, t.neg_grasps, 2e-3)
        assert np.array_equal(np.isnan(smp.depth), np.isnan(t.depth))  # missing points stay missing
        ok = ~np.isnan(t.depth)
        assert np.allclose(smp.depth[ok], t.depth[ok], atol=1e-6)  # Euclidean range / 1000 of the PCD rows


def test_deterministic_for_a_seed(tmp_path: Path) -> None:
    for fmt in ("jacquard", "cornell"):
        a = synth_dataset(SynthOptions(fmt, 2, str(tmp_path / f"{fmt}a"), seed=9, size=128))
        b = synth_dataset(SynthOptions(fmt, 2, str(tmp_path / f"{fmt}b"), seed=9, size=128))
        assert a == b and _tree_digest(tmp_path / f"{fmt}a") == _tree_digest(tmp_path / f"{fmt}b")
        synth_dataset(SynthOptions(fmt, 2, str(tmp_path / f"{fmt}c"), seed=10, size=128))
        assert _tree_digest(tmp_path / f"{fmt}a") != _tree_digest(tmp_path / f"{fmt}c")


def test_real_quirks_are_reproduced(jac, cor) -> None:
    jroot, jm = jac
    raw = next((jroot / "src").rglob("*_grasps.txt")).read_bytes()
    assert b"\r\n" in raw
    lines = [ln.split(";") for ln in raw.decode().splitlines() if ln]
    firsts = [tuple(ln[:4]) for ln in lines]
    assert len(set(firsts)) < len(firsts)  # jaw-size repeats
    t = jm["truth"][0]
    assert np.isnan(t.stereo_depth).any() and np.nanmax(t.stereo_depth) > 4.0  # -1 holes and outliers
    ids = {i["object_id"] for i in jm["images"]}
    assert all(len(i) in (31, 32) for i in ids)
    croot, cm = cor
    texts = [p.read_bytes() for p in (croot / "src").rglob("*cpos.txt")]
    assert all(b"\r\n" in x for x in texts) and any(
        b"\n" in x.replace(b"\r\n", b"") for x in texts
    )  # mixed endings
    assert any(i["empty_cneg"] for i in cm["images"]) or all(len(x) > 0 for x in texts)
    pcd = next((croot / "src").rglob("pcd????.txt")).read_text().splitlines()
    assert pcd[2] == "FIELDS x y z rgb index" and pcd[10] == "DATA ascii"


def test_grasps_are_physically_meaningful(jac) -> None:
    """Clean images: both jaw ends off the object, the centre on it, opening within the gripper."""
    _, m = jac
    clean = [t for t, i in zip(m["truth"], m["images"]) if i["defect"] is None and len(t.grasps)]
    assert clean
    for t in clean:
        h, w = t.mask.shape
        lm, rm, ct = grasps_to_keypoints(t.grasps)
        for p in (lm, rm):
            x = np.clip(np.round(p[:, 0]).astype(int), 0, w - 1)
            y = np.clip(np.round(p[:, 1]).astype(int), 0, h - 1)
            assert (t.mask[y, x] == 0).all()
        x = np.clip(np.round(ct[:, 0]).astype(int), 0, w - 1)
        y = np.clip(np.round(ct[:, 1]).astype(int), 0, h - 1)
        assert (t.mask[y, x] == 1).mean() > 0.95
        assert (t.grasps[:, 2] <= 0.2 * w + 1).all()


def test_defects_recorded_and_shaped(jac) -> None:
    _, m = jac
    kinds = {i["defect"] for i in m["images"]} - {None}
    assert kinds and kinds <= set(DEFECTS)
    for t, i in zip(m["truth"], m["images"]):
        if i["defect"] == "sparse":
            assert len(np.unique(t.grasps[:, :3], axis=0)) <= 3
        if i["defect"] == "orientation_dependent" and len(t.grasps) > 1:
            spread = angle_diff(t.grasps[:, 4], t.grasps[0, 4]).max()
            assert spread < np.radians(25)


def test_synth_cli(tmp_path: Path) -> None:
    r = CliRunner().invoke(
        cli,
        ["synth", "--format", "jacquard", "-n", "4", "-o", str(tmp_path / "s"), "--size", "128", "--json"],
    )
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    man = json.loads((tmp_path / "s" / "manifest.json").read_text())
    assert summary["images"] == 4 == len(man["images"]) and man["format"] == "gkdata-synth-manifest"
    r = CliRunner().invoke(cli, ["synth", "--format", "jacquard", "-n", "4", "-o", str(tmp_path / "s")])
    assert r.exit_code == 3 and "not empty" in r.stderr
    (tmp_path / "file").write_text("x")  # a folder that cannot be made: a clear error, not a traceback
    r = CliRunner().invoke(
        cli, ["synth", "--format", "jacquard", "-n", "4", "-o", str(tmp_path / "file" / "s")]
    )
    assert r.exit_code == 3 and r.stderr.startswith("gkdata: error: ") and "file" in r.stderr, r.output


@pytest.mark.parametrize("existing", [False, True])
def test_a_failed_run_leaves_no_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, existing: bool
) -> None:
    """A write that fails on the 4th image (a full disk, raised in a writer thread) fails the run
    and leaves no tree: a new folder never appears (its hidden .partial sibling is removed), a
    given empty folder is empty again. A run that succeeds leaves no sibling, and its folder has
    a plain mkdir's permissions."""
    import gkdata.synth.files as S

    out = tmp_path / "ds"
    if existing:
        out.mkdir()
    real_png, calls = S.write_png, []

    def full_disk(path: Path, *a: object, **k: object) -> None:
        calls.append(path)
        if len(calls) > 6:  # 2 PNGs per image: the 4th image's RGB
            raise OSError(28, "No space left on device", str(path))
        real_png(path, *a, **k)

    monkeypatch.setattr(S, "write_png", full_disk)
    with pytest.raises(OSError, match="No space left"):
        synth_dataset(SynthOptions("jacquard", 6, str(out), size=64, views=2))
    assert len(calls) >= 7 and any(".partial-" in str(p) for p in calls) != existing
    assert sorted(p.name for p in tmp_path.iterdir()) == (["ds"] if existing else [])
    if existing:
        assert list(out.iterdir()) == []
    monkeypatch.undo()
    synth_dataset(SynthOptions("jacquard", 3, str(tmp_path / "ok"), size=64))
    (tmp_path / "plain").mkdir()
    assert (tmp_path / "ok" / "manifest.json").is_file()
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]
    assert (tmp_path / "ok").stat().st_mode == (tmp_path / "plain").stat().st_mode


@pytest.mark.parametrize("existing", [False, True])
def test_an_interrupted_run_leaves_no_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, existing: bool
) -> None:
    """Ctrl-C (KeyboardInterrupt) after some files are written: they are removed, and the
    interrupt goes on to the caller."""
    import gkdata.synth.dataset as S

    out = tmp_path / "ds"
    if existing:
        out.mkdir()

    def interrupted(opts: SynthOptions, *a: object) -> dict:
        (Path(opts.out) / "obj").mkdir()
        (Path(opts.out) / "obj" / "0_obj_RGB.png").write_bytes(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(S, "_synth_tree", interrupted)
    with pytest.raises(KeyboardInterrupt):
        synth_dataset(SynthOptions("jacquard", 6, str(out), size=64))
    assert sorted(p.name for p in tmp_path.iterdir()) == (["ds"] if existing else [])
    assert not existing or list(out.iterdir()) == []


def test_workers_write_the_same_files(tmp_path: Path) -> None:
    """Each image draws from its own generator: 2 processes write byte-identical trees."""
    for fmt, n in (("jacquard", 7), ("cornell", 3)):
        a = synth_dataset(SynthOptions(fmt, n, str(tmp_path / f"{fmt}1"), seed=5, size=128, views=2))
        b = synth_dataset(
            SynthOptions(fmt, n, str(tmp_path / f"{fmt}2"), seed=5, size=128, views=2), workers=2
        )
        assert a == b
        assert _tree_digest(tmp_path / f"{fmt}1") == _tree_digest(tmp_path / f"{fmt}2")
    with pytest.raises(ValueError, match="workers"):
        synth_dataset(SynthOptions("jacquard", 2, str(tmp_path / "w0")), workers=0)
    for bad, match in (
        ({"views": 0}, "--views"),
        ({"size": 32}, "--size"),
        ({"defect_fraction": 1.5}, "--defects"),
        ({"max_opening": 0.0}, "max_opening"),
    ):
        with pytest.raises(ValueError, match=match):
            synth_dataset(SynthOptions("jacquard", 2, str(tmp_path / "bad"), **bad))
    assert not (tmp_path / "bad").exists()  # refused before anything is written


def test_files_written_by_the_writer_thread_and_failures_surface(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One process: the files of the last images are written by threads while the next image is
    generated; the files are those that writing each image at once gives (the 2-process path), and a failed
    write (a full disk) stops the run with its error, before any manifest is written."""
    import threading

    import gkdata.synth.files as gs

    real, seen = gs.write_png, set()

    def spy(*a, **kw):
        seen.add(threading.current_thread().name)
        return real(*a, **kw)

    monkeypatch.setattr(gs, "write_png", spy)
    synth_dataset(SynthOptions("jacquard", 5, str(tmp_path / "t"), seed=8, size=96))
    assert all(n.startswith("gkdata-synth-write") for n in seen)
    monkeypatch.setattr(gs, "write_png", real)
    synth_dataset(SynthOptions("jacquard", 5, str(tmp_path / "p"), seed=8, size=96), workers=2)
    assert _tree_digest(tmp_path / "t") == _tree_digest(tmp_path / "p")
    calls = []

    def full(*a, **kw):
        calls.append(1)
        if len(calls) == 5:
            raise OSError(28, "No space left on device")
        return real(*a, **kw)

    monkeypatch.setattr(gs, "write_png", full)
    with pytest.raises(OSError, match="No space left"):
        synth_dataset(SynthOptions("jacquard", 6, str(tmp_path / "f"), seed=8, size=96))
    assert not (tmp_path / "f" / "manifest.json").exists() and len(calls) <= 7


def test_uncompressed_files_ingest_to_the_same_truth(tmp_path: Path) -> None:
    """--compression none changes the encoding, never the content: same truth, same store arrays."""
    opts = dict(seed=6, size=192, views=2)
    ma = synth_dataset(SynthOptions("jacquard", 4, str(tmp_path / "a"), **opts), keep=True)
    mb = synth_dataset(
        SynthOptions("jacquard", 4, str(tmp_path / "b"), compression="none", **opts), keep=True
    )
    for p, q in zip(sorted((tmp_path / "a").rglob("*.tiff")), sorted((tmp_path / "b").rglob("*.tiff"))):
        assert p.read_bytes()[:2] == b"II" and q.stat().st_size > p.stat().st_size  # LZW vs raw
    ingest(IngestOptions("jacquard", str(tmp_path / "b"), str(tmp_path / "b.h5")))
    s = gkdata.open_store(tmp_path / "b.h5")
    for ta, tb in zip(ma["truth"], mb["truth"]):
        assert ta.key == tb.key and np.array_equal(ta.rgb, tb.rgb) and np.array_equal(ta.depth, tb.depth)
        smp = s[tb.key]
        assert (
            np.array_equal(smp.rgb, ta.rgb)
            and np.array_equal(smp.mask, ta.mask)
            and np.array_equal(smp.depth, ta.depth)
        )
        assert np.array_equal(smp.stereo_depth, ta.stereo_depth, equal_nan=True)
    with pytest.raises(ValueError, match="compression"):
        synth_dataset(SynthOptions("jacquard", 2, str(tmp_path / "c"), compression="zip"))


def _smallest_inverse_gap(stereo: np.ndarray) -> tuple[float, int]:
    v = np.unique(stereo[np.isfinite(stereo) & (stereo > 0) & (stereo < 4.0)]).astype(np.float64)
    gaps = np.diff(np.sort(1.0 / v))
    return float(gaps[gaps > 1e-7].min()), len(v)


def test_stereo_depth_is_quantised_like_the_real_files(jac, samples: Path) -> None:
    """The real stereo depth has ~200 distinct values per image, inverse depths STEREO_STEP apart;
    the synthetic one is built on the same grid."""
    import cv2

    from gkdata.synth import STEREO_STEP

    real = sorted((samples / "jacquard").rglob("*_stereo_depth.tiff"))
    assert len(real) == 10
    for f in real:
        d = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        gap, distinct = _smallest_inverse_gap(d)
        assert gap == pytest.approx(STEREO_STEP, rel=5e-4), f
        assert REAL_STEREO_LEVELS[0] <= distinct <= REAL_STEREO_LEVELS[1], f
        assert 1e-4 < (d == -1).mean() < 0.02, f  # -1 holes: 0.02-1.2 % of the pixels


# distinct stereo depths per real image (161-216 in the 10 samples), with a margin
REAL_STEREO_LEVELS = (150, 230)


def test_synthetic_stereo_depth_has_the_real_levels(jac) -> None:
    """The synthetic stereo depth lies on STEREO_STEP's grid and, seen through the tilted camera,
    takes as many distinct values as a real image (a fronto-parallel table gave 8)."""
    from gkdata.synth import STEREO_STEP

    _, m = jac
    for t in m["truth"][:8]:
        gap, distinct = _smallest_inverse_gap(t.stereo_depth)
        assert gap == pytest.approx(STEREO_STEP, rel=5e-4), t.key
        assert REAL_STEREO_LEVELS[0] <= distinct <= REAL_STEREO_LEVELS[1], (t.key, distinct)
        assert 1e-4 < np.isnan(t.stereo_depth).mean() < 0.02


def test_real_depth_is_the_recorded_camera(samples: Path) -> None:
    """The camera constants in gkdata.synth, measured on the real samples: the Jacquard table's
    z depth per row (all 10 images), and the Cornell range over the white board (6 GG-CNN depth
    TIFFs; pixels of the object and the board's marks are the few over 4 mm)."""
    import cv2

    from gkdata.synth import cornell_points, jacquard_depth

    table = jacquard_depth(np.zeros((1024, 1024), np.float32))[:, 0]
    for f in sorted((samples / "jacquard").rglob("*_perfect_depth.tiff")):
        d = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        mask = cv2.imread(str(f).replace("_perfect_depth.tiff", "_mask.png"), cv2.IMREAD_GRAYSCALE)
        rows = np.nanmedian(np.where(mask == 0, d, np.nan), axis=1)
        assert np.abs(rows - table).max() < 2e-4, f  # 0.2 mm on every row, 1.43-1.57 m
    _, model = cornell_points(np.zeros((480, 640), np.float32))
    board = np.zeros((480, 640), bool)
    board[140:470, 40:540] = True
    tiffs = sorted((samples / "cornell").rglob("pcd*d.tiff"))
    assert len(tiffs) == 6
    for f in tiffs:
        d = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        err = np.abs(d - model)[board & np.isfinite(d)]
        assert np.median(err) < 1e-3 and (err < 4e-3).mean() > 0.9, (f, float(np.median(err)))


def test_synthetic_depth_follows_the_camera(jac, cor) -> None:
    """Generated depth is the real cameras' view of the table plus the object: Jacquard's table
    pixels are jacquard_depth's rows exactly and the object is nearer; Cornell's table pixels are
    cornell_points' range (0.79 m near the bottom, 1.36 m near the top of the board), the object
    nearer too. No real samples needed: test_real_depth_is_the_recorded_camera checks the model."""
    from gkdata.synth import cornell_points, jacquard_depth

    _, m = jac
    for t in m["truth"]:
        model = jacquard_depth(np.zeros(t.depth.shape, np.float32))
        table, obj = t.mask == 0, t.mask > 0
        assert np.array_equal(t.depth[table], model[table]), t.key
        assert ((model[obj] - t.depth[obj]) > 0.01).all() and ((model[obj] - t.depth[obj]) < 0.13).all(), (
            t.key
        )
    _, model = cornell_points(np.zeros((480, 640), np.float32))
    assert model[460, 320] == pytest.approx(0.786, abs=0.003) and model[150, 320] == pytest.approx(
        1.358, abs=0.003
    )  # real pcd0100
    _, c = cor
    for t in c["truth"]:
        table = (t.mask == 0) & np.isfinite(t.depth)
        obj = (t.mask > 0) & np.isfinite(t.depth)
        assert np.allclose(t.depth[table], model[table], atol=1e-6), t.key
        assert (t.depth[obj] < model[obj] - 0.005).all(), t.key


@pytest.mark.parametrize(
    "h, w", [(203, 257), (200, 256)]
)  # not multiples of 4, and multiples (the 4 x 4 block path)
def test_stereo_depth_holes_and_levels_replayed(h: int, w: int) -> None:
    """stereo_depth against its definition, replaying its random draws: levels floor(K / d + noise)
    with the noise constant on 4 x 4 px patches, -1 holes = the 5 x 5 dilation of the seed pixels
    (seeds anywhere, then seeds on the object and its ring; seeds on the image border included),
    then the 4.2 m outliers."""
    import cv2

    from gkdata.synth.cameras import STEREO_HOLE_SEEDS_TABLE, STEREO_HOLES_NEAR, STEREO_STEP, stereo_depth

    depth = np.full((h, w), 1.3, np.float32)
    depth[50:120, 60:200] = np.linspace(1.1, 1.2, 140, dtype=np.float32)[None, :]
    near_border = 0
    mask = np.zeros((h, w), np.uint8)
    mask[50:120, 60:200] = 1
    for seed in range(12):
        out = stereo_depth(depth, np.random.default_rng(seed), mask)
        r = np.random.default_rng(seed)
        noise = r.random(((h + 3) // 4, (w + 3) // 4), dtype=np.float32) * 2 - 0.5
        noise = np.repeat(np.repeat(noise, 4, 0), 4, 1)[:h, :w]
        k = np.float32(1.0 / STEREO_STEP)
        want = (k / np.maximum(np.floor(k / depth + noise), 1)).astype(np.float32)
        seeds = np.zeros(h * w, np.uint8)
        idx = r.integers(0, h * w, int(r.poisson(STEREO_HOLE_SEEDS_TABLE * h * w)))
        near = np.zeros((h, w), bool)
        near[50 - 2 : 120 + 2, 60 - 2 : 200 + 2] = (
            True  # the mask and a 2 px ring (a 5 x 5 dilation at 257 px)
        )
        cover = r.uniform(*STEREO_HOLES_NEAR)
        n = int(r.poisson(-np.log(1 - cover) / 25 * near.sum()))
        idx = np.concatenate([idx, np.flatnonzero(near)[r.integers(0, near.sum(), n)]])
        seeds[idx] = 1
        ys, xs = np.divmod(idx, w)
        near_border += int(((ys < 2) | (ys > h - 3) | (xs < 2) | (xs > w - 3)).sum())
        holes = cv2.dilate(seeds.reshape(h, w), np.ones((5, 5), np.uint8)) > 0
        want[holes] = -1.0
        want.reshape(-1)[r.integers(0, h * w, int(r.poisson(0.0005 * h * w)))] = 4.2
        assert np.array_equal(out, want), seed
        assert (out == -1).any()
    assert near_border >= 1  # a hole clipped by the image border was among them


def test_near_pixels_are_a_full_image_dilation() -> None:
    """_near_pixels dilates in the object's box: the same pixels, in the same order, as a dilation
    of the whole image, for objects inside the image and touching each of its edges."""
    import cv2

    from gkdata.synth.cameras import _near_pixels

    rng = np.random.default_rng(3)
    for t in range(40):
        h, w = int(rng.integers(40, 300)), int(rng.integers(40, 300))
        mask = np.zeros((h, w), np.uint8)
        cx, cy = (
            [(0, 0), (w - 1, h - 1), (int(rng.integers(w)), 0), (0, int(rng.integers(h)))][t % 4]
            if t < 8
            else (int(rng.integers(w)), int(rng.integers(h)))
        )
        cv2.ellipse(
            mask,
            (cx, cy),
            (int(rng.integers(2, 40)), int(rng.integers(2, 40))),
            float(rng.uniform(0, 180)),
            0,
            360,
            1,
            -1,
        )
        mask[rng.random((h, w)) < 0.001] = 1  # stray pixels anywhere: the box is the whole mask's
        ring = int(rng.choice([3, 5, 7, 15]))
        want = np.flatnonzero(cv2.dilate(mask, np.ones((ring, ring), np.uint8)).reshape(-1))
        assert np.array_equal(_near_pixels(mask, ring), want), t


def test_grasp_window_test_is_its_definition() -> None:
    """sample_grasps' run lengths and 'another part of the object within the opening' test (by
    the window's ends and prefix sums) give what testing every sample of the (m, S) grid gives."""
    from gkdata.synth.grasps import _any_on_outside, _run_length

    rng = np.random.default_rng(5)
    for t in range(600):
        s = int(rng.integers(5, 300)) | 1
        mid = s // 2
        on = rng.random((40, s)) < rng.uniform(0.2, 1.0)
        if t % 2:  # one run per row, with a few stray samples: what lines across objects give
            on[:] = False
            a, b = np.sort(rng.integers(0, s, (2, 40)), axis=0)
            for i in range(40):
                on[i, a[i] : b[i]] = True
            on |= rng.random(on.shape) < 0.02
        left = np.cumprod(on[:, mid::-1], axis=1).sum(axis=1)
        right = np.cumprod(on[:, mid:], axis=1).sum(axis=1)
        assert np.array_equal(_run_length(on[:, mid::-1]), left) and np.array_equal(
            _run_length(on[:, mid:]), right
        )
        dl, dr = (left - 0.5) * 0.5, (right - 0.5) * 0.5
        clearance, jaw = (2.0, 4.0) if t % 5 == 0 else (rng.uniform(0, 8), rng.uniform(0, 15))
        shift, reach = (dr - dl) / 2 / 0.5, ((dl + dr) / 2 + clearance + jaw) / 0.5
        k = np.arange(s)[None, :]
        lo, hi = mid - left, mid + right
        window = np.abs(k - mid - shift[:, None]) <= reach[:, None]
        want = (on & window & ((k < lo[:, None]) | (k > hi[:, None]))).any(axis=1)
        assert np.array_equal(_any_on_outside(on, mid, shift, reach, lo, hi), want), t


def test_format_rows_matches_percent_formatting() -> None:
    from gkdata.synth import format_rows

    rng = np.random.default_rng(0)
    n = 20000
    x = rng.normal(0, 300, n) * rng.choice([1e-4, 1.0, 1e3], n)
    x[:6] = [0.0, -0.0, 0.5e-6, -999.9999996, 1e6 - 1e-7, 123.0]
    c = rng.uniform(1e-3, 9e9, n)
    c[:6] = [1e7, 9.99995e6, 1.0, 0.000123, 99999.5, 4.0e6]
    i = rng.integers(0, 10**7, n)
    i[:2] = [0, 10]
    got = format_rows([("f", x, 6), ("f", x, 3), ("e", c, 4), ("d", i, 0)]).decode().split("\n")
    want = ["%.6f %.3f %.4e %d" % r for r in zip(x.tolist(), x.tolist(), c.tolist(), i.tolist())]
    assert got[-1] == "" and len(got) == n + 1
    diff = [(g, w) for g, w in zip(got, want) if g != w]
    # only ties within an ulp may round the other way; the numbers still agree to the last digit
    assert len(diff) <= n // 1000, diff[:5]
    for g, w in diff:
        for a, b, last in zip(g.split(), w.split(), (1e-6, 1e-3, None, None)):
            if a != b:  # one unit in the last place
                unit = last if last is not None else 10.0 ** (int(b.split("e")[1]) - 4)
                assert abs(float(a) - float(b)) == pytest.approx(unit, rel=1e-3), (a, b)
    assert got[:6] == want[:6]
    assert format_rows([("d", np.array([7, 123456]), 0)], sep=b";", end=b"\r\n") == b"7\r\n123456\r\n"
    big = np.array([1e99, 1e100, 5e-100, 1.7e308, 4.9e-300])
    assert format_rows([("e", big, 4)]).decode().split("\n")[:-1] == ["%.4e" % v for v in big.tolist()]
    assert format_rows([("f", np.zeros(0), 6), ("d", np.zeros(0, np.int64), 0)]) == b""
    with pytest.raises(ValueError, match="int64"):
        format_rows([("f", np.array([1e15]), 6)])


def _tiff_tags(path: Path) -> dict[int, int]:
    """The first IFD's single-valued tags of a little- or big-endian TIFF (count > 1: -1)."""
    import struct

    b = path.read_bytes()
    e = "<" if b[:2] == b"II" else ">"
    off = struct.unpack(e + "I", b[4:8])[0]
    tags = {}
    for i in range(struct.unpack(e + "H", b[off : off + 2])[0]):
        entry = b[off + 2 + 12 * i : off + 14 + 12 * i]
        tag, typ, count = struct.unpack(e + "HHI", entry[:8])
        value = struct.unpack(e + ("H" if typ == 3 else "I"), entry[8:10] if typ == 3 else entry[8:12])[0]
        tags[tag] = value if count == 1 else -1
    return tags


def _png_row_filters(path: Path) -> set[int]:
    """The filter type byte of every row of an 8-bit, non-interlaced PNG."""
    import struct
    import zlib

    b = path.read_bytes()
    i, idat = 8, b""
    while i < len(b):
        n, kind = struct.unpack(">I", b[i : i + 4])[0], b[i + 4 : i + 8]
        if kind == b"IHDR":
            w, h, depth, colour = struct.unpack(">IIBB", b[i + 8 : i + 18])
        elif kind == b"IDAT":
            idat += b[i + 8 : i + 8 + n]
        i += 12 + n
    assert depth == 8
    stride = w * {0: 1, 2: 3, 4: 2, 6: 4}[colour] + 1
    raw = zlib.decompress(idat)
    return {raw[r * stride] for r in range(h)}


def _encoding(tiffs: list[Path], cornell_pngs: list[Path], jacquard_pngs: list[Path]) -> dict[str, object]:
    tags = [_tiff_tags(p) for p in tiffs]
    return {
        # TIFF: compression (259), predictor (317, 1 when absent), sample format (339)
        "tiff": {(t[259], t.get(317, 1), t[339]) for t in tags},
        "cornell_png_filters": set().union(*(_png_row_filters(p) for p in cornell_pngs)),
        "jacquard_png_adaptive": all(len(_png_row_filters(p)) >= 2 for p in jacquard_pngs),
    }


#: how the real files are encoded (read from ../shared/data by the test below): TIFF (compression,
#: predictor, sample format) = (LZW, none, float); the Sub filter on every row of a Cornell PNG;
#: several row filters in each Jacquard PNG (libpng's adaptive choice)
REAL_ENCODING = {"tiff": {(5, 1, 3)}, "cornell_png_filters": {1}, "jacquard_png_adaptive": True}


def test_real_files_are_encoded_as_recorded(samples: Path) -> None:
    real = _encoding(
        sorted((samples / "jacquard").rglob("*_depth.tiff")),
        sorted((samples / "cornell").rglob("*r.png")),
        sorted((samples / "jacquard").rglob("*.png")),
    )
    assert real == REAL_ENCODING


def test_files_are_encoded_like_the_real_ones(jac, cor) -> None:
    """Same TIFF compression, predictor and sample format as the real Jacquard depth files (LZW,
    no predictor, float), the real Cornell PNGs' row filter (Sub on every row, frames and
    backgrounds) and the real Jacquard PNGs' adaptive row filters: a loader timed on synthetic files
    decodes what it would decode on real ones."""
    (jroot, _), (croot, _) = jac, cor
    synthetic = _encoding(
        sorted((jroot / "src").rglob("*_depth.tiff")),
        sorted((croot / "src").rglob("*r.png")),
        sorted((jroot / "src").rglob("*_RGB.png")),
    )
    assert synthetic == REAL_ENCODING


def _flat_residual_std(path: Path) -> np.ndarray:
    """Per-channel (B, G, R) std of image minus its 5 x 5 Gaussian blur, over the flattest 30 % of
    the pixels: the sensor noise, mostly free of edges and texture."""
    import cv2

    im = cv2.imread(str(path)).astype(np.float32)
    smooth = cv2.GaussianBlur(im, (5, 5), 1.5)
    grad = np.abs(cv2.Sobel(smooth.mean(2), cv2.CV_32F, 1, 1))
    flat = grad < np.percentile(grad, 30)
    return (im - smooth)[flat].std(0)


def test_cornell_frames_have_the_real_camera_noise(cor, samples: Path) -> None:
    """The synthetic Cornell frames and backgrounds carry the real frames' per-channel sensor
    noise, so their PNGs are about as big (and as slow to decode) as real ones."""
    real = sorted((samples / "cornell").rglob("*r.png"))
    assert len(real) >= 15
    real_noise = np.median([_flat_residual_std(p) for p in real], axis=0)
    assert np.allclose(real_noise, [3.0, 1.9, 1.5], atol=0.3)  # B, G, R: blue noisiest, as the camera's
    croot, _ = cor
    synthetic = sorted((croot / "src").rglob("*r.png"))
    assert len(synthetic) == 8  # 6 frames + 2 backgrounds
    noise = np.median([_flat_residual_std(p) for p in synthetic], axis=0)
    assert np.allclose(noise, real_noise, rtol=0.25), (noise, real_noise)
    size = np.mean([p.stat().st_size for p in synthetic]) / np.mean([p.stat().st_size for p in real])
    assert 0.7 < size < 1.6, size


def _floor_stats(rgb_path: Path) -> tuple[np.ndarray, float, float]:
    """A Jacquard image's floor, away from the object (the mask dilated by 6 % of the width):
    (mean RGB, std of its sigma-24-px-per-1024 blur: the light and the mottling, std of the
    residual of a sigma-1 blur: the grain)."""
    import cv2

    im = cv2.cvtColor(cv2.imread(str(rgb_path)), cv2.COLOR_BGR2RGB).astype(np.float32)
    mask = cv2.imread(str(rgb_path).replace("_RGB.png", "_mask.png"), cv2.IMREAD_GRAYSCALE)
    k = int(61 * im.shape[0] / 1024) | 1
    floor = cv2.dilate(mask, np.ones((k, k), np.uint8)) == 0
    lo = cv2.GaussianBlur(im[..., 1], (0, 0), 24 * im.shape[0] / 1024)
    grain = im[..., 1] - cv2.GaussianBlur(im[..., 1], (0, 0), 1.0)
    return im[floor].mean(0), float(lo[floor].std()), float(grain[floor].std())


# what the real samples show (test_real_tables_are_as_recorded), with margins: the Jacquard floor's
# mean RGB 183.2-183.5 (blue 0.3 lower), light and mottling std 5.8-6.6, grain 0.75-0.77; the
# Cornell board's median RGB over rows 200-460, columns 60-520: (220-236, 206-222, 204-223)
REAL_FLOOR = {"mean": (181.5, 185.5), "blue_below": (0.1, 0.8), "light": (5.0, 7.5), "grain": (0.65, 0.85)}
REAL_BOARD = ((217, 239), (203, 225), (201, 226))


def _board_median(png: Path) -> np.ndarray:
    import cv2

    return np.median(
        cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)[200:460, 60:520].reshape(-1, 3), axis=0
    )


def _check_tables(jacquard_rgbs: list[Path], cornell_pngs: list[Path]) -> None:
    for p in jacquard_rgbs:
        mean, light, grain = _floor_stats(p)
        lo, hi = REAL_FLOOR["mean"]
        assert (
            lo < mean[1] < hi
            and REAL_FLOOR["blue_below"][0] < mean[1] - mean[2] < REAL_FLOOR["blue_below"][1]
        ), (p, mean)
        assert abs(mean[0] - mean[1]) < 0.3, (p, mean)  # achromatic
        assert (
            REAL_FLOOR["light"][0] < light < REAL_FLOOR["light"][1]
            and REAL_FLOOR["grain"][0] < grain < REAL_FLOOR["grain"][1]
        ), (p, light, grain)
    for p in cornell_pngs:
        m = _board_median(p)
        assert all(lo <= v <= hi for v, (lo, hi) in zip(m, REAL_BOARD)), (p, m)


def test_real_tables_are_as_recorded(samples: Path) -> None:
    """REAL_FLOOR and REAL_BOARD hold on the real samples (all 10 Jacquard images, the 15 Cornell
    frames and both backgrounds)."""
    jac = sorted((samples / "jacquard").rglob("*_RGB.png"))
    cor = sorted((samples / "cornell").rglob("pcd*r.png"))
    assert len(jac) == 10 and len(cor) == 17
    _check_tables(jac, cor)


def test_synthetic_tables_look_like_the_real_ones(jac, cor) -> None:
    """The generated Jacquard floor and Cornell board have the real ones' colour, light and grain
    (REAL_FLOOR, REAL_BOARD; without the real samples). Each Cornell frame is its mapped
    background's board plus the object: on the board they differ by the camera noise alone, and
    the frame is farther from the other background."""
    import cv2

    jroot, _ = jac
    croot, _ = cor
    _check_tables(sorted((jroot / "src").rglob("*_RGB.png"))[:8], sorted((croot / "src").rglob("*r.png")))
    mapping = dict(
        line.split() for line in (croot / "src" / "backgroundMapping.txt").read_text().splitlines()
    )
    backgrounds = {
        p.name: cv2.imread(str(p)).astype(np.float32) for p in (croot / "src" / "backgrounds").glob("*.png")
    }
    assert len(backgrounds) == 2 and set(mapping.values()) == set(backgrounds)
    for frame in sorted((croot / "src").glob("0*/pcd*r.png")):
        im = cv2.imread(str(frame)).astype(np.float32)
        far = max(
            float(np.median(np.abs(im - b)[20:120, 20:620]))
            for name, b in backgrounds.items()
            if name != mapping[frame.name]
        )
        near = float(np.median(np.abs(im - backgrounds[mapping[frame.name]])[20:120, 20:620]))
        assert near <= 3.0 and far > near, (frame, near, far)


@pytest.mark.parametrize("size", [512, 1024])
def test_floor_statistics_hold_at_other_sizes(tmp_path: Path, size: int) -> None:
    """The floor's mottling scales with the image side, so the real statistics hold at any --size
    (the module fixture checks 256 px)."""
    synth_dataset(SynthOptions("jacquard", 2, str(tmp_path / "src"), seed=9, size=size, views=2))
    rgbs = sorted((tmp_path / "src").rglob("*_RGB.png"))
    assert len(rgbs) == 2
    _check_tables(rgbs, [])


def _hole_places(stereo: np.ndarray, mask: np.ndarray) -> tuple[float, float, float]:
    """(hole share of the object, of the table 30 px or more from it (at 1024 px), share of all
    holes on the object or within 7 px of it) of a stereo depth map (-1 or NaN holes)."""
    import cv2

    holes = (stereo == -1) | np.isnan(stereo)
    obj = mask > 0
    scale = mask.shape[1] / 1024
    ring = cv2.dilate(obj.astype(np.uint8), np.ones((int(15 * scale) | 1,) * 2, np.uint8)) > 0
    far = cv2.dilate(obj.astype(np.uint8), np.ones((int(61 * scale) | 1,) * 2, np.uint8)) == 0
    return float(holes[obj].mean()), float(holes[far].mean()), float(holes[ring].sum() / max(1, holes.sum()))


# the real stereo holes (test_real_stereo_holes_are_as_recorded), with margins: the object 0-17 %,
# the far table 0.02-0.28 %, the object and its ring 29-81 % of all holes in 7 of the 10 images
REAL_STEREO_HOLES = {"object": (0.0, 0.2), "far": (1e-4, 0.006), "near_share": 0.25, "images_near": 0.5}


def _check_holes(places: list[tuple[float, float, float]]) -> None:
    for obj, far, _ in places:
        assert REAL_STEREO_HOLES["object"][0] <= obj <= REAL_STEREO_HOLES["object"][1], places
        assert REAL_STEREO_HOLES["far"][0] <= far <= REAL_STEREO_HOLES["far"][1], places
    near = np.mean([share >= REAL_STEREO_HOLES["near_share"] for _, _, share in places])
    assert near >= REAL_STEREO_HOLES["images_near"], places


def test_real_stereo_holes_are_as_recorded(samples: Path) -> None:
    """The real stereo holes lie mostly on the object and beside it, rarely on the open table."""
    import cv2

    files = sorted((samples / "jacquard").rglob("*_stereo_depth.tiff"))
    assert len(files) == 10
    _check_holes(
        [
            _hole_places(
                cv2.imread(str(f), cv2.IMREAD_UNCHANGED),
                cv2.imread(str(f).replace("_stereo_depth.tiff", "_mask.png"), cv2.IMREAD_GRAYSCALE),
            )
            for f in files
        ]
    )


@pytest.mark.parametrize("size", [256, 1024])
def test_synthetic_stereo_holes_are_placed_like_the_real_ones(tmp_path: Path, size: int) -> None:
    """Without the real samples: the generated holes hold REAL_STEREO_HOLES (they were 1 % of every
    pixel alike: 10x the real open-table rate, and on the object only as often as anywhere)."""
    m = synth_dataset(
        SynthOptions("jacquard", 10, str(tmp_path / "src"), seed=12, size=size, views=5), keep=True
    )
    _check_holes([_hole_places(t.stereo_depth, t.mask) for t in m["truth"]])


def test_cornell_z_txt_gives_object_ids_and_object_wise_folds(tmp_path: Path) -> None:
    """gkdata synth --format cornell writes z.txt as the download has it (one line per positive
    rectangle: image id, object id, description, background id): ingested without --object-map,
    every frame has the generator's object id, and object-wise folds keep each object's views in
    one fold."""
    from gkdata.splits import kfold_of

    m = synth_dataset(SynthOptions("cornell", 9, str(tmp_path / "src"), seed=6, views=3))
    lines = (tmp_path / "src" / "z.txt").read_text().splitlines()
    assert len(lines) == sum(max(1, im["grasps"]) for im in m["images"])
    for im in m["images"]:
        mine = [ln.split() for ln in lines if ln.startswith(im["key"][3:] + " ")]
        assert mine and all(
            f == [im["key"][3:], im["object_id"], im["kind"], im["background"][4:].lstrip("0")] for f in mine
        )
    rep = ingest(IngestOptions("cornell", str(tmp_path / "src"), str(tmp_path / "c.h5")))
    assert rep["object_ids"]["source"] == "z.txt" and rep["object_ids"]["missing"] == 0
    s = gkdata.open_store(tmp_path / "c.h5")
    try:
        got = {k: s[k].object_id for k in s.keys}
    finally:
        s.close()
    assert got == {im["key"]: im["object_id"] for im in m["images"]}
    folds: dict[str, set[int]] = {}
    for key, obj in got.items():
        folds.setdefault(obj, set()).add(kfold_of(key, obj, 3, object_wise=True))
    assert len(folds) == 3 and all(len(f) == 1 for f in folds.values())
