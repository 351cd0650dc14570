"""gkdata export --format gknet-cornell: the GKNet release's Cornell layout, read back (round trip),
checked line by line against its loader's conventions (rebuilt here from its documented formulas:
``dbmctdet_cornell.py`` ``_bbox_to_points`` and ``__getitem__``, ``cornell.py`` ``cat_ids``,
``post_process.py``'s class angle), hand-computed lines, the real samples, and `--json`'s
count of the written files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from factories import write_cornell, write_jacquard

from gkdata.export import REPORT_FILE, ExportOptions, export, read_gknet_cornell
from gkdata.export.gknet_coco import depth_to_blue, distinct_first
from gkdata.export.gknet_cornell import DATA_DIR, annotation_lines, parse_annotation_lines
from gkdata.geometry import angle_diff, angle_to_class, grasps_to_keypoints
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.splits import SPLITS, split_of
from gkdata.store import open_store


def _ingest(fmt: str, src: Path, out: Path) -> Path:
    ingest(IngestOptions(fmt, str(src), str(out)))
    return out


@pytest.fixture(scope="module")
def cor_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("gcor")
    write_cornell(root / "src", 4, seed=11, pcd=True)
    (root / "src" / "z.txt").write_text("0100 17 mug 2\n0101 4 bowl 2\n0102 9 pen 3\n0103 30 cup 3\n")
    return _ingest("cornell", root / "src", root / "c.h5")


@pytest.fixture(scope="module")
def jac_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("gjac")
    write_jacquard(root / "src", 3, 2, size=64, seed=5)
    # one image over the release loader's 32 annotations: 36 distinct positions, each then repeated
    # with another jaw size right after it (as Jacquard lists its variants)
    first = sorted((root / "src").glob("*/*_grasps.txt"))[0]
    extra = "".join(
        f"{12 + i};{30 + i % 5};{5 * i - 85};{10 + i % 3};{j}\r\n" for i in range(36) for j in (4, 6)
    )
    first.write_text(extra, newline="")
    return _ingest("jacquard", root / "src", root / "j.h5")


def _release_read(line: str) -> dict[str, np.ndarray | int | float]:
    """One annotation line as the release's Cornell loader uses it (rewritten from its documented
    formulas, not its code): ``int`` class then five ``float``; the unrotated box's corners
    turned about its centre by ``T = [[cos a, sin a], [-sin a, cos a]]``; lm the middle of the
    left side (tl, bl), rm of the right side (tr, br), the centre the middle of tl, br; channel
    ``cls - 1``, whose angle its decoder takes as ``10 (j + 1) - 90`` degrees counter-clockwise."""
    f = line.split()
    cls, (x0, y0, x1, y1, a) = int(f[0]), (float(v) for v in f[1:6])
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    t = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])

    def turn(x: float, y: float) -> np.ndarray:
        return t @ (np.array([x, y]) - c) + c

    tl, br, bl, tr = turn(x0, y0), turn(x1, y1), turn(x0, y1), turn(x1, y0)
    channel = cls - 1
    return {
        "cls": cls,
        "lm": (tl + bl) / 2,
        "rm": (tr + br) / 2,
        "ct": (tl + br) / 2,
        "width": x1 - x0,
        "class_angle": -math.radians(10 * (channel + 1) - 90),  # in our sign (clockwise-positive)
    }


def _check_against_release_conventions(folder: Path, store_path: Path) -> int:
    """Every line of every annotation file, read as the release's loader reads it, gives our
    grasp's keypoints, opening and class; returns the number of lines checked."""
    s = open_store(store_path)
    data = folder / DATA_DIR
    checked = 0
    for key in s.keys:
        g = s[key].grasps
        g = g[distinct_first(g)[0]]
        raw = (data / "Annotations" / f"{key}.txt").read_bytes()
        assert b"\r" not in raw and b"\n\n" not in raw and not raw.startswith(b"\n")
        lines = raw.decode().splitlines()
        assert len(lines) == len(g), key
        lm, rm, ct = grasps_to_keypoints(g)
        for i, line in enumerate(lines):
            r = _release_read(line)
            assert 1 <= r["cls"] <= 18  # its cat_ids has no other key
            assert np.allclose(r["lm"], lm[i], atol=1e-3) and np.allclose(r["rm"], rm[i], atol=1e-3), (key, i)
            assert np.allclose(r["ct"], ct[i], atol=1e-3)
            assert r["width"] == pytest.approx(float(g[i, 2]), abs=1e-3)
            # the class the release trains on decodes to our angle, within half a 10-degree bin
            assert angle_diff(r["class_angle"], float(g[i, 4])) <= math.radians(5) + 1e-6, (key, i)
            checked += 1
    return checked


def test_layout_round_trip_and_split_files(cor_store: Path, tmp_path: Path) -> None:
    out = tmp_path / "rel"
    rep = export(ExportOptions(str(cor_store), str(out), "gknet-cornell"))
    assert validate(rep, load_schema("export-report")) == [] and rep["export_format"] == "gknet-cornell"
    s = open_store(cor_store)
    data = out / DATA_DIR
    want = {sp: [k for k in s.keys if split_of(k, s.object_id(k)) == sp] for sp in SPLITS}
    for sp in SPLITS:  # every split file, names in store order, LF endings, even an empty one
        assert (data / "ImageSets" / f"{sp}.txt").read_bytes() == "".join(f"{k}\n" for k in want[sp]).encode()
    assert sorted(p.name for p in (data / "Images").iterdir()) == sorted(f"{k}.png" for k in s.keys)
    on_disk = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert rep["written"] == [p for p in on_disk if p != REPORT_FILE]
    assert rep["grasps"] == sum(len(s[k].grasps) for k in s.keys) and rep["neg_grasps"] == 0
    negatives = sum(len(s[k].neg_grasps) for k in s.keys)
    assert any(n.startswith(f"{negatives} negative rectangles are not written") for n in rep["notes"])
    got = list(read_gknet_cornell(out))
    assert [(i.split, i.key) for i in got] == [(sp, k) for sp in SPLITS for k in want[sp]]
    for item in got:
        smp = s[item.key]
        img = item.image()  # as cv2.imread gives it to the release's loader: B = depth, G, R
        assert np.array_equal(img[:, :, 2], smp.rgb[:, :, 0]) and np.array_equal(
            img[:, :, 1], smp.rgb[:, :, 1]
        )
        assert np.array_equal(img[:, :, 0], depth_to_blue(smp.depth, smp.rgb.shape[:2]))
        want_g = smp.grasps[distinct_first(smp.grasps)[0]]
        assert item.grasps.shape == want_g.shape
        assert np.abs(item.grasps[:, :4] - want_g[:, :4]).max() <= 1e-4
        assert np.max(angle_diff(item.grasps[:, 4], want_g[:, 4])) <= 1e-6
        assert np.array_equal(item.classes, 18 - angle_to_class(want_g[:, 4], 18))
    assert _check_against_release_conventions(out, cor_store) == rep["grasps"]


def test_lines_computed_by_hand() -> None:
    # theta = +30 degrees ours (clockwise on screen) is -30 degrees counter-clockwise; our class
    # round((30 + 90) / 10) = 12, the release's 18 - 12 = 6, whose angle 10 * 6 - 90 = -30 ccw
    g = np.array([[100.0, 50.0, 40.0, 20.0, math.radians(30)]], np.float32)
    f = annotation_lines(g).split()
    assert f[0] == "6" and [float(v) for v in f[1:5]] == [80.0, 40.0, 120.0, 60.0]
    assert float(f[5]) == pytest.approx(-math.pi / 6, abs=1e-7)
    # the vertical grasp (theta = -pi/2, our class 0) is the release's class 18, angle +pi/2
    g = np.array([[10.0, 10.0, 8.0, 4.0, -math.pi / 2]], np.float32)
    f = annotation_lines(g).split()
    assert f[0] == "18" and float(f[5]) == pytest.approx(math.pi / 2, abs=1e-6)
    r = _release_read(annotation_lines(g))
    # lm below rm on screen for theta = -pi/2 (CONVENTIONS: lm = c - w/2 (0, -1))
    assert np.allclose(r["lm"], [10.0, 14.0], atol=1e-5) and np.allclose(r["rm"], [10.0, 6.0], atol=1e-5)
    # and back: theta folded into [-pi/2, pi/2)
    back, cls = parse_annotation_lines(annotation_lines(g))
    assert cls.tolist() == [18] and back[0, 4] == np.float32(-math.pi / 2)


def test_cap_note_and_size_option(jac_store: Path, tmp_path: Path) -> None:
    s = open_store(jac_store)
    rep = export(ExportOptions(str(jac_store), str(tmp_path / "a"), "gknet-cornell"))
    assert sum(len(s[k].grasps) > 32 for k in s.keys) == 1
    assert any(n.startswith("1 image has more than 32 grasps") for n in rep["notes"])
    assert _check_against_release_conventions(tmp_path / "a", jac_store) == rep["grasps"]
    # under the cap the loader sees 32 distinct positions, not 16 positions twice
    key = next(k for k in s.keys if len(s[k].grasps) == 72)
    lines = (tmp_path / "a" / DATA_DIR / "Annotations" / f"{key}.txt").read_text().splitlines()
    assert len({(f[0], f[1], f[3], f[5]) for f in (ln.split() for ln in lines[:32])}) == 32  # x, angle
    # --size: letterboxed images and grasps, what the release's scripts/test.py wants at 227
    rep = export(ExportOptions(str(jac_store), str(tmp_path / "b"), "gknet-cornell", size=227))
    item = next(read_gknet_cornell(tmp_path / "b"))
    assert item.image().shape == (227, 227, 3) and rep["size"] == 227


def test_cli_json_counts_the_written_files(cor_store: Path, tmp_path: Path) -> None:
    from gkcli.gkdata_cli import cli

    runner = CliRunner()
    out = tmp_path / "cli"
    r = runner.invoke(cli, ["export", str(cor_store), "-o", str(out), "--format", "gknet-cornell", "--json"])
    assert r.exit_code == 0, r.output
    printed = json.loads(r.stdout)
    on_file = json.loads((out / REPORT_FILE).read_text())
    schema = load_schema("export-report")
    assert validate(printed, schema) == [] and validate(on_file, schema) == []
    files = [p for p in out.rglob("*") if p.is_file() and p.name != REPORT_FILE]
    assert printed["written"] == len(files) == len(on_file["written"]) and printed["files"] == len(files) + 1
    assert {k: v for k, v in printed.items() if k != "written"} == {
        k: v for k, v in on_file.items() if k != "written"
    }
    # a report that only counts its files (a saved --json printout) never lets --overwrite delete
    (out / REPORT_FILE).write_text(json.dumps(printed))
    r = runner.invoke(
        cli, ["export", str(cor_store), "-o", str(out), "--format", "gknet-cornell", "--overwrite"]
    )
    assert r.exit_code == 3 and "counts its files instead of listing them" in r.output
    assert all(p.exists() for p in files)
    r = runner.invoke(cli, ["export", "--help"])
    assert "gkdata-export.json" in r.output and "gknet-cornell" in r.output


# -- the real samples ---------------------------------------------------------------------------


def test_real_cornell_against_release_conventions(samples: Path, tmp_path: Path) -> None:
    store = _ingest("cornell", samples / "cornell", tmp_path / "c.h5")
    rep = export(ExportOptions(str(store), str(tmp_path / "rel"), "gknet-cornell"))
    s = open_store(store)
    assert rep["grasps"] == sum(len(s[k].grasps) for k in s.keys)
    assert _check_against_release_conventions(tmp_path / "rel", store) == rep["grasps"]
    got = {i.key: i for i in read_gknet_cornell(tmp_path / "rel")}
    assert sorted(got) == sorted(s.keys)
    for k in s.keys:
        want = s[k].grasps[distinct_first(s[k].grasps)[0]]
        assert np.abs(got[k].grasps[:, :4] - want[:, :4]).max() <= 1e-4
        assert np.max(angle_diff(got[k].grasps[:, 4], want[:, 4])) <= 1e-6
