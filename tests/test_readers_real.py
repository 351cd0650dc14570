"""Readers on the real Cornell and Jacquard samples in ../shared/data (skipped when absent)."""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from gkdata.geometry import angle_diff
from gkdata.readers import CornellReader, JacquardReader


def _independent_rects(path: Path) -> list[np.ndarray | None]:
    """Corner arrays of a cpos/cneg file, None for a rectangle with a NaN (parsed here by hand)."""
    vals = [ln.split() for ln in path.read_bytes().decode().replace("\r", "").split("\n") if ln.strip()]
    out = []
    for i in range(0, len(vals), 4):
        pts = np.array([[float(a), float(b)] for a, b in vals[i : i + 4]])
        out.append(None if np.isnan(pts).any() else pts)
    return out


def _load(reader):
    """(reader, refs, discovery problems, {key: Sample}) for every sample of a reader."""
    refs, problems = reader.discover()
    return reader, refs, problems, {ref.key: reader.read(ref) for ref in refs}


@pytest.fixture(scope="module")
def cornell(samples: Path):
    return _load(CornellReader(str(samples / "cornell")))


def test_cornell_counts_and_keys(cornell, samples: Path) -> None:
    _, refs, problems, read = cornell
    pngs = sorted(p.name[:7] for p in (samples / "cornell/01").glob("pcd????r.png"))
    assert [r.key for r in refs] == pngs
    assert len(refs) == 15
    assert problems == []


def test_cornell_grasps_match_files(cornell, samples: Path) -> None:
    _, _, _, read = cornell
    for key, s in read.items():
        for name, arr in (("cpos", s.grasps), ("cneg", s.neg_grasps)):
            rects = [
                c for c in _independent_rects(samples / "cornell/01" / f"{key}{name}.txt") if c is not None
            ]
            assert arr.shape == (len(rects), 5) and arr.dtype == np.float32
            for g, c in zip(arr, rects):
                assert np.allclose(g[:2], c.mean(axis=0), atol=1e-3)
                assert math.isclose(g[2], np.linalg.norm(c[1] - c[0]), rel_tol=1e-5)
                assert math.isclose(g[3], np.linalg.norm(c[2] - c[1]), rel_tol=1e-5)
                theta = math.atan2(c[1, 1] - c[0, 1], c[1, 0] - c[0, 0])
                assert angle_diff(g[4], theta) < 1e-5
                assert -math.pi / 2 <= g[4] < math.pi / 2


def test_cornell_nan_rectangle_dropped_and_reported(cornell) -> None:
    s = cornell[3]["pcd0165"]
    nan = [p for p in s.problems if p.kind == "nan_corner"]
    assert len(nan) == 1
    assert nan[0].file == "01/pcd0165cpos.txt" and nan[0].line == 9 and nan[0].value == "NaN NaN"
    assert len(s.grasps) == 2  # 3 rectangles in the file, the third has NaN corners


def test_cornell_empty_cneg(cornell) -> None:
    s = cornell[3]["pcd0154"]
    assert s.neg_grasps.shape == (0, 5)
    assert not [p for p in s.problems if "cneg" in p.file]


def test_cornell_depth(cornell, samples: Path) -> None:
    read = cornell[3]
    with_tiff = {p.name[:7] for p in (samples / "cornell/01").glob("pcd????d.tiff")}
    assert with_tiff == {"pcd0100", "pcd0101", "pcd0105", "pcd0154", "pcd0165", "pcd0188"}
    for key, s in read.items():
        if key in with_tiff:
            assert s.depth.shape == (480, 640) and s.depth.dtype == np.float32
            ref = cv2.imread(str(samples / "cornell/01" / f"{key}d.tiff"), cv2.IMREAD_UNCHANGED)
            assert np.array_equal(s.depth, ref)
            assert 0.0 < np.nanmin(s.depth) and np.nanmax(s.depth) < 3.0
        else:
            assert s.depth is None
            assert any(p.kind == "missing_file" and "depth" in p.message for p in s.problems)
        assert s.rgb.shape == (480, 640, 3) and s.rgb.dtype == np.uint8
    # RGB order: the reader returns RGB, OpenCV reads BGR
    bgr = cv2.imread(str(samples / "cornell/01/pcd0100r.png"))
    assert np.array_equal(read["pcd0100"].rgb, bgr[:, :, ::-1])


def test_cornell_backgrounds(cornell) -> None:
    r = cornell[0]
    assert [n for n, _ in r.background_refs()] == ["pcdb0002", "pcdb0003"]
    assert r.read_background(r.background_refs()[0][1]).shape == (480, 640, 3)


def test_cornell_provenance(cornell, samples: Path) -> None:
    import hashlib

    s = cornell[3]["pcd0100"]
    roles = {f.role: f for f in s.files}
    assert set(roles) == {"rgb", "grasps", "neg_grasps", "depth_tiff"}
    f = roles["rgb"]
    data = (samples / "cornell" / f.path).read_bytes()
    assert f.bytes == len(data) and f.sha256 == hashlib.sha256(data).hexdigest()


def _jacquard_lines(path: Path) -> list[list[float]]:
    return [[float(v) for v in ln.split(";")] for ln in path.read_text().splitlines() if ln.strip()]


@pytest.fixture(scope="module")
def jacquard(samples: Path):
    return _load(JacquardReader(str(samples / "jacquard")))


def test_jacquard_keys_and_objects(jacquard, samples: Path) -> None:
    _, refs, problems, read = jacquard
    assert len(refs) == 10 and problems == []
    ids = {s.object_id for s in read.values()}
    assert ids == {p.name for p in (samples / "jacquard").iterdir() if p.is_dir()}
    assert sorted(len(i) for i in ids) == [31, 31, 32, 32]
    for key, s in read.items():
        assert key == f"{key.split('_')[0]}_{s.object_id}"


def test_jacquard_grasps_match_text_line_by_line(jacquard, samples: Path) -> None:
    total = 0
    for key, s in jacquard[3].items():
        lines = _jacquard_lines(samples / "jacquard" / s.object_id / f"{key}_grasps.txt")
        assert s.grasps.shape == (len(lines), 5)
        for g, (x, y, t, o, j) in zip(s.grasps, lines):
            assert np.allclose(g[:4], [x, y, o, j], atol=1e-4)
            assert angle_diff(g[4], math.radians(t)) < 1e-6
            assert -math.pi / 2 <= g[4] < math.pi / 2
        total += len(lines)
    assert total == 941  # every line kept, jaw-size repeats included


def test_jacquard_images_and_depth(jacquard, samples: Path) -> None:
    for key, s in jacquard[3].items():
        folder = samples / "jacquard" / s.object_id
        assert s.rgb.shape == (1024, 1024, 3)
        assert set(np.unique(s.mask)) <= {0, 1} and s.mask.sum() > 0
        raw_mask = cv2.imread(str(folder / f"{key}_mask.png"), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(s.mask, (raw_mask > 0).astype(np.uint8))
        perfect = cv2.imread(str(folder / f"{key}_perfect_depth.tiff"), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(s.depth, perfect, equal_nan=True)
        stereo = cv2.imread(str(folder / f"{key}_stereo_depth.tiff"), cv2.IMREAD_UNCHANGED)
        assert np.isnan(s.stereo_depth).sum() == (stereo <= 0).sum() > 0
        ok = stereo > 0
        assert np.array_equal(s.stereo_depth[ok], stereo[ok])
        assert 0.5 < np.nanmin(s.depth) and np.nanmax(s.depth) < 3.0
        assert np.nanmax(s.stereo_depth) < 5.0


def test_jacquard_from_zip_equals_folder(jacquard, samples: Path, tmp_path: Path) -> None:
    """Reading straight from zip archives (split like the official download) gives the same samples."""
    objs = sorted(p for p in (samples / "jacquard").iterdir() if p.is_dir())
    for part, chunk in enumerate((objs[:2], objs[2:])):
        with zipfile.ZipFile(tmp_path / f"Jacquard_Dataset_{part}.zip", "w") as z:
            for o in chunk:
                for f in sorted(o.iterdir()):
                    z.write(f, f"Jacquard_Dataset_{part}/{o.name}/{f.name}")
    r = JacquardReader(str(tmp_path))
    refs, problems = r.discover()
    assert problems == [] and [x.key for x in refs] == [x.key for x in jacquard[1]]
    for ref in refs:
        a, b = r.read(ref), jacquard[3][ref.key]
        assert a.object_id == b.object_id
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.grasps, b.grasps)
        assert np.array_equal(a.stereo_depth, b.stereo_depth, equal_nan=True)
        assert a.files[0].path.startswith("Jacquard_Dataset_") and "!" in a.files[0].path
        assert [f.sha256 for f in a.files] == [f.sha256 for f in b.files]
