"""gkdata export: ingest(export(S)) == S for the jacquard and cornell formats (generated data and the
real samples), the gknet-coco layout read back and checked against the GKNet release's loader
geometry, the options (--keys, --split, --size), never a half-written folder, and the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from factories import write_cornell, write_jacquard

from gkdata.export import REPORT_FILE, ExportError, ExportOptions, export, read_gknet_coco
from gkdata.export.gknet_coco import depth_to_blue
from gkdata.geometry import (
    affine_grasps,
    angle_diff,
    grasps_to_keypoints,
    letterbox_matrix,
)
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.splits import split_of
from gkdata.store import open_store

ARRAYS = ("rgb", "depth", "stereo_depth", "mask")


def _ingest(fmt: str, src: Path, out: Path) -> Path:
    ingest(IngestOptions(fmt, str(src), str(out)))
    return out


def _assert_same_store(a: Path, b: Path, *, grasp_atol: float = 0.0, angle_atol: float = 0.0) -> None:
    """Same keys, object ids, backgrounds, arrays (NaN where NaN) and grasps (within the tolerance;
    0: bit-exact) in ``a`` and ``b``."""
    s, t = open_store(a), open_store(b)
    assert s.keys == t.keys
    assert [s.object_id(k) for k in s.keys] == [t.object_id(k) for k in t.keys]
    assert s.background_names == t.background_names
    for name in s.background_names:
        assert np.array_equal(s.background(name), t.background(name))
    for k in s.keys:
        x, y = s[k], t[k]
        assert x.background == y.background, k
        for n in ARRAYS:
            u, v = getattr(x, n), getattr(y, n)
            assert (u is None) == (v is None), (k, n)
            if u is not None:
                assert u.dtype == v.dtype and np.array_equal(u, v, equal_nan=True), (k, n)
        for n in ("grasps", "neg_grasps"):
            u, v = getattr(x, n), getattr(y, n)
            assert (u is None) == (v is None), (k, n)
            if u is None:
                continue
            assert u.shape == v.shape, (k, n)
            if grasp_atol == 0 and angle_atol == 0:
                assert np.array_equal(u, v), (k, n)
            elif len(u):
                assert np.abs(u[:, :4] - v[:, :4]).max() <= grasp_atol, (k, n)
                assert np.max(angle_diff(u[:, 4], v[:, 4])) <= angle_atol, (k, n)


def _written_order(g: np.ndarray) -> np.ndarray:
    """The grasps as a gknet-coco export lists them, by a brute-force loop: each grasp whose
    (cx, cy, w, theta) no earlier grasp has, in stored order, then the others in stored order."""
    first, rest = [], []
    for i in range(len(g)):
        repeat = any(np.array_equal(g[j, [0, 1, 2, 4]], g[i, [0, 1, 2, 4]]) for j in range(i))
        (rest if repeat else first).append(g[i])
    return np.asarray(first + rest, np.float32).reshape(-1, 5)


@pytest.fixture(scope="module")
def jac_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("jac")
    write_jacquard(root / "src", 4, 2, size=64, seed=7)
    return _ingest("jacquard", root / "src", root / "j.h5")


@pytest.fixture(scope="module")
def cor_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Cornell frames with object ids (z.txt), two backgrounds and a background mapping."""
    root = tmp_path_factory.mktemp("cor")
    src = root / "src"
    write_cornell(src, 4, seed=3, pcd=True)
    write_cornell(src, 2, seed=4, pcd=False, start=1000)  # folder 10 in the download
    rng = np.random.default_rng(0)
    (src / "backgrounds").mkdir()
    for b in (2, 3):
        cv2.imwrite(
            str(src / "backgrounds" / f"pcdb{b:04d}r.png"), rng.integers(0, 255, (480, 640, 3), np.uint8)
        )
    (src / "z.txt").write_text("0100 17 mug 2\n0101 17 mug 2\n0102 4 bowl 3\n0103 9 pen 3\n1000 4 bowl 2\n")
    (src / "backgroundMapping.txt").write_text("pcd0100r.png pcdb0002r.png\npcd0102r.png pcdb0003r.png\n")
    return _ingest("cornell", src, root / "c.h5")


def test_jacquard_round_trip_is_exact(jac_store: Path, tmp_path: Path) -> None:
    out = tmp_path / "exp"
    rep = export(ExportOptions(str(jac_store), str(out), "jacquard"))
    assert validate(rep, load_schema("export-report")) == []
    assert json.loads((out / REPORT_FILE).read_text()) == rep
    # one folder level: what GG-CNN / GR-ConvNet glob (DIR/*/*_grasps.txt)
    assert len(list(out.glob("*/*_grasps.txt"))) == rep["samples"] == 8
    _assert_same_store(jac_store, _ingest("jacquard", out, tmp_path / "back.h5"))
    s = open_store(jac_store)
    key = s.keys[0]
    obj = s.object_id(key)
    mask = cv2.imread(str(out / obj / f"{key}_mask.png"), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(mask)) <= {0, 255} and np.array_equal(mask > 0, s[key].mask > 0)
    stereo = cv2.imread(str(out / obj / f"{key}_stereo_depth.tiff"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(stereo == -1, np.isnan(s[key].stereo_depth))  # Jacquard's own invalid marker
    lines = (out / obj / f"{key}_grasps.txt").read_bytes().split(b"\r\n")
    assert lines[-1] == b"" and all(len(ln.split(b";")) == 5 for ln in lines[:-1])


def test_jacquard_lines_come_back_as_they_were_read(jac_store: Path, tmp_path: Path) -> None:
    """A grasp read from ``x;y;theta;w;h`` is written back with the same numbers (Jacquard's sign)."""
    from gkdata.export.jacquard import grasps_text

    text = "515.977;485.46;-52.5;42.7357;18\r\n12;3.5;90;7;9.25\r\n"
    from gkdata.readers.jacquard import parse_jacquard_grasps

    g, problems = parse_jacquard_grasps(text, file="x")
    assert problems == []
    assert grasps_text(g).split("\r\n")[0] == "515.977;485.46;-52.5;42.7357;18"
    back, _ = parse_jacquard_grasps(grasps_text(g), file="y")
    assert np.array_equal(back, g)


def test_cornell_round_trip(cor_store: Path, tmp_path: Path) -> None:
    out = tmp_path / "exp"
    rep = export(ExportOptions(str(cor_store), str(out), "cornell"))
    assert validate(rep, load_schema("export-report")) == []
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["01", "10", "backgrounds", "z.txt", "backgroundMapping.txt", REPORT_FILE]
    )
    assert (out / "10" / "pcd1000r.png").exists() and not (out / "10" / "pcd1000d.tiff").exists()
    # corners written as float32 text: the grasps come back to ~1e-4 px and ~1e-6 rad
    _assert_same_store(
        cor_store, _ingest("cornell", out, tmp_path / "back.h5"), grasp_atol=2e-4, angle_atol=5e-6
    )
    s = open_store(cor_store)
    assert s.object_id("pcd0100") == "17" and s["pcd0100"].background == "pcdb0002"
    assert rep["neg_grasps"] == sum(len(s[k].neg_grasps) for k in s.keys)


def _release_keypoints(bbox: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """lm, rm as the GKNet release's loader makes them from a COCO bbox (read from its
    dbmctdet.py, rewritten): the box's corners turned by +angle about its centre, lm the midpoint
    of its left side (top-left, bottom-left), rm of its right side."""
    x0, y0, w, h, deg = bbox
    c = np.array([x0 + w / 2, y0 + h / 2])
    a = math.radians(deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])

    def turn(p: tuple[float, float]) -> np.ndarray:
        return rot @ (np.asarray(p) - c) + c

    tl, bl, tr, br = turn((x0, y0)), turn((x0, y0 + h)), turn((x0 + w, y0)), turn((x0 + w, y0 + h))
    return (tl + bl) / 2, (tr + br) / 2


def test_gknet_coco_layout_and_read_back(jac_store: Path, tmp_path: Path) -> None:
    out = tmp_path / "coco"
    rep = export(ExportOptions(str(jac_store), str(out), "gknet-coco"))
    s = open_store(jac_store)
    expected_split = {k: split_of(k, s.object_id(k)) for k in s.keys}
    for split, n in rep["splits"].items():
        assert n == sum(1 for v in expected_split.values() if v == split)
        folder = out / split
        assert folder.is_dir() == (n > 0)
        if n:
            doc = json.loads((folder / f"instances_grasps_{split}2018_filter.json").read_text())
            assert validate(doc, load_schema("gknet-coco")) == []
            unfiltered = json.loads((folder / f"instances_grasps_{split}2018.json").read_text())
            assert unfiltered == doc  # the release's --flag_test reads this one
            for ann in doc["annotations"]:
                # the category is the release's orientation channel: its decoder's angle 5 (k - 1) - 85
                release_angle = math.radians(5 * (ann["category_id"] - 1) - 85)
                assert angle_diff(math.radians(ann["bbox"][4]), release_angle) <= math.radians(2.5) + 1e-9
    got = list(read_gknet_coco(out))
    assert sorted(i.key for i in got) == sorted(s.keys)
    for item in got:
        smp = s[item.key]
        assert item.split == expected_split[item.key] and item.object_id == smp.object_id
        img = item.image()  # as cv2.imread gives it to the release's loader: B = depth, G, R
        assert np.array_equal(img[:, :, 2], smp.rgb[:, :, 0]) and np.array_equal(
            img[:, :, 1], smp.rgb[:, :, 1]
        )
        assert np.array_equal(img[:, :, 0], depth_to_blue(smp.depth, smp.rgb.shape[:2]))
        want = _written_order(smp.grasps)
        assert item.grasps.shape == want.shape
        assert np.abs(item.grasps[:, :4] - want[:, :4]).max() < 1e-4
        assert np.max(angle_diff(item.grasps[:, 4], want[:, 4])) < 1e-6
    # the release's loader sees our keypoints: lm, rm of each annotation equal gkdata's
    split = next(sp for sp, n in rep["splits"].items() if n)
    doc = json.loads((out / split / f"instances_grasps_{split}2018_filter.json").read_text())
    first = doc["images"][0]
    anns = [a for a in doc["annotations"] if a["image_id"] == first["id"]]
    lm, rm, _ = grasps_to_keypoints(_written_order(s[first["gkdata_key"]].grasps))
    for i, ann in enumerate(anns):
        rlm, rrm = _release_keypoints(ann["bbox"])
        assert np.allclose(rlm, lm[i], atol=1e-3) and np.allclose(rrm, rm[i], atol=1e-3)


def test_depth_to_blue_scales_near_dark_and_invalid_white() -> None:
    d = np.linspace(1.0, 2.0, 1000, dtype=np.float32).reshape(10, 100)
    d[0, 0] = np.nan
    blue = depth_to_blue(d, d.shape)
    assert blue[0, 0] == 255 and blue[0, 1] == 0 and blue[-1, -1] == 255
    assert np.all(np.diff(blue[5].astype(int)) >= 0)  # monotone: farther is brighter
    assert np.all(depth_to_blue(None, (4, 5)) == 255)
    from gkdata.rgd import depth_to_uint8  # the training feed's RG-D: the one rule

    assert np.array_equal(blue, depth_to_uint8(d))


def test_keys_and_split_options(jac_store: Path, tmp_path: Path) -> None:
    s = open_store(jac_store)
    keys_file = tmp_path / "keys.txt"
    keys_file.write_text(f"# two of them\n{s.keys[3]}\n\n{s.keys[0]}  # first\n")
    rep = export(ExportOptions(str(jac_store), str(tmp_path / "k"), "jacquard", keys_file=str(keys_file)))
    assert rep["samples"] == 2
    assert sorted(open_store(_ingest("jacquard", tmp_path / "k", tmp_path / "k.h5")).keys) == sorted(
        [s.keys[0], s.keys[3]]
    )
    keys_file.write_text(f"{s.keys[0]}\nno_such_key\n")
    with pytest.raises(ExportError, match=r"keys.txt, line 2: no sample 'no_such_key'"):
        export(ExportOptions(str(jac_store), str(tmp_path / "k2"), "jacquard", keys_file=str(keys_file)))
    for split in ("train", "val", "test"):
        want = [k for k in s.keys if split_of(k, s.object_id(k)) == split]
        opts = ExportOptions(str(jac_store), str(tmp_path / split), "jacquard", split=split)
        if not want:
            with pytest.raises(ExportError, match="no sample to export in split"):
                export(opts)
            continue
        export(opts)
        assert open_store(_ingest("jacquard", tmp_path / split, tmp_path / f"{split}.h5")).keys == want


def test_size_letterboxes_images_and_grasps_through_one_affine(jac_store: Path, tmp_path: Path) -> None:
    out = tmp_path / "big"
    export(ExportOptions(str(jac_store), str(out), "jacquard", size=256))
    s, t = open_store(jac_store), open_store(_ingest("jacquard", out, tmp_path / "big.h5"))
    m = letterbox_matrix((64, 64), (256, 256))
    for k in s.keys:
        assert t[k].rgb.shape == (256, 256, 3) and t[k].mask.shape == (256, 256)
        want = affine_grasps(s[k].grasps, m)
        assert np.abs(t[k].grasps[:, :4] - want[:, :4]).max() < 1e-3
        assert np.max(angle_diff(t[k].grasps[:, 4], want[:, 4])) < 1e-5


def test_formats_refuse_what_they_cannot_hold(jac_store: Path, cor_store: Path, tmp_path: Path) -> None:
    with pytest.raises(ExportError, match=r"sample 'pcd0100': a Jacquard export needs Jacquard keys"):
        export(ExportOptions(str(cor_store), str(tmp_path / "a"), "jacquard"))
    with pytest.raises(ExportError, match="a Cornell export needs Cornell keys 'pcdNNNN'"):
        export(ExportOptions(str(jac_store), str(tmp_path / "b"), "cornell"))
    with pytest.raises(ExportError, match="--size does not apply to a Cornell export"):
        export(ExportOptions(str(cor_store), str(tmp_path / "c"), "cornell", size=512))
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written, not even a staging folder


def test_never_half_written_and_overwrite_only_an_export(
    jac_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from gkdata.export import jacquard

    out = tmp_path / "exp"
    real = jacquard.JacquardWriter.write
    calls = []

    def full_disk(self, sample, split, where):  # noqa: ANN001
        calls.append(sample.key)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        return real(self, sample, split, where)

    monkeypatch.setattr(jacquard.JacquardWriter, "write", full_disk)
    with pytest.raises(OSError, match="No space left"):
        export(ExportOptions(str(jac_store), str(out), "jacquard", workers=1))
    assert list(tmp_path.iterdir()) == []  # no folder, no hidden sibling
    monkeypatch.undo()
    export(ExportOptions(str(jac_store), str(out), "jacquard"))
    with pytest.raises(ExportError, match="already exists") as exc:
        export(ExportOptions(str(jac_store), str(out), "jacquard"))
    assert exc.value.io
    export(ExportOptions(str(jac_store), str(out), "jacquard", overwrite=True))
    assert (out / REPORT_FILE).exists()
    (out / "mine.txt").write_text("x")  # a file the export did not write: never deleted
    with pytest.raises(ExportError, match="mine.txt was not written by it"):
        export(ExportOptions(str(jac_store), str(out), "jacquard", overwrite=True))
    assert (out / "mine.txt").read_text() == "x"
    (out / "mine.txt").unlink()
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(ExportError, match="replaces only an earlier export"):
        export(ExportOptions(str(jac_store), str(other), "jacquard", overwrite=True))
    assert (other / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exp", "other"]


def test_cli_export_json_and_exit_codes(jac_store: Path, tmp_path: Path) -> None:
    from gkcli.gkdata_cli import cli

    runner = CliRunner()
    out = tmp_path / "cli"
    r = runner.invoke(cli, ["export", str(jac_store), "-o", str(out), "--format", "gknet-coco", "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert validate(rep, load_schema("export-report")) == [] and rep["export_format"] == "gknet-coco"
    r = runner.invoke(cli, ["export", str(jac_store), "-o", str(out), "--format", "jacquard"])
    assert r.exit_code == 3 and "already exists" in r.output
    keys = tmp_path / "keys.txt"
    keys.write_text("nope\n")
    r = runner.invoke(
        cli,
        ["export", str(jac_store), "-o", str(tmp_path / "x"), "--format", "jacquard", "--keys", str(keys)],
    )
    assert r.exit_code == 2 and "line 1: no sample 'nope'" in r.output
    r = runner.invoke(cli, ["export", "--help"])
    assert r.exit_code == 0 and "--split" in r.output and "default: 2" in r.output


# -- the real samples ---------------------------------------------------------------------------


def test_real_jacquard_round_trip(samples: Path, tmp_path: Path) -> None:
    store = _ingest("jacquard", samples / "jacquard", tmp_path / "j.h5")
    export(ExportOptions(str(store), str(tmp_path / "exp"), "jacquard"))
    _assert_same_store(store, _ingest("jacquard", tmp_path / "exp", tmp_path / "back.h5"))
    # each grasp file reads back as Jacquard's own does, line for line (a number may be written as
    # another decimal of the same float32, 470.14815 as 470.14816, and 90 degrees as its folded -90)
    from gkdata.readers.jacquard import parse_jacquard_grasps

    for src in sorted((samples / "jacquard").glob("*/*_grasps.txt")):
        mine = (tmp_path / "exp" / src.parent.name / src.name).read_text()
        assert np.array_equal(
            parse_jacquard_grasps(mine, file="mine")[0],
            parse_jacquard_grasps(src.read_text(), file="theirs")[0],
        ), src.name


def test_real_cornell_round_trip(samples: Path, tmp_path: Path) -> None:
    store = _ingest("cornell", samples / "cornell", tmp_path / "c.h5")
    export(ExportOptions(str(store), str(tmp_path / "exp"), "cornell"))
    _assert_same_store(
        store, _ingest("cornell", tmp_path / "exp", tmp_path / "back.h5"), grasp_atol=2e-4, angle_atol=5e-6
    )


def test_real_jacquard_gknet_coco_read_back(samples: Path, tmp_path: Path) -> None:
    store = _ingest("jacquard", samples / "jacquard", tmp_path / "j.h5")
    rep = export(ExportOptions(str(store), str(tmp_path / "coco"), "gknet-coco"))
    s = open_store(store)
    got = {i.key: i for i in read_gknet_coco(tmp_path / "coco")}
    assert sorted(got) == s.keys and rep["grasps"] == sum(len(s[k].grasps) for k in s.keys)
    for k in s.keys:
        assert got[k].object_id == s.object_id(k)
        want = _written_order(s[k].grasps)
        assert np.abs(got[k].grasps[:, :4] - want[:, :4]).max() < 1e-3
        assert np.max(angle_diff(got[k].grasps[:, 4], want[:, 4])) < 1e-6
    # images over the release loader's 128 annotations: the note counts them and the distinct
    # positions among their first 128 (the real samples: 16 images, 124 of 667 unseen before)
    over = [k for k in s.keys if len(s[k].grasps) > 128]
    distinct = [len(np.unique(s[k].grasps[:, [0, 1, 2, 4]], axis=0)) for k in over]
    if over:
        note = next(n for n in rep["notes"] if "more than 128 grasps" in n)
        assert note.startswith(f"{len(over)} images") and (
            f"{sum(min(d, 128) for d in distinct)} of the {sum(distinct)} distinct positions" in note
        )
