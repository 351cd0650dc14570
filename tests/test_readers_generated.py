"""Readers on generated trees in the real formats: round trips and every kind of bad input."""

from __future__ import annotations

import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from factories import PCD_HEADER, pcd_text, write_cornell, write_jacquard

from gkdata.geometry import angle_diff
from gkdata.readers import CornellReader, JacquardReader, SampleError
from gkdata.readers.common import MAX_PIXELS, decode_image, image_header_size
from gkdata.readers.cornell import parse_background_mapping, parse_object_map, parse_rectangles
from gkdata.readers.jacquard import parse_jacquard_grasps
from gkdata.readers.pcd import parse_pcd_depth


def _same_grasps(a: np.ndarray, b: np.ndarray, tol: float = 2e-3) -> bool:
    return (
        a.shape == b.shape
        and np.allclose(a[:, :4], b[:, :4], atol=tol)
        and bool((angle_diff(a[:, 4], b[:, 4]) < 1e-4).all())
    )


def _read_all(reader):
    refs, problems = reader.discover()
    out, errors = {}, []
    for ref in refs:
        try:
            out[ref.key] = reader.read(ref)
        except SampleError as exc:
            errors.append(exc.problem)
    return out, problems, errors


# -- round trips -----------------------------------------------------------------------------


def test_cornell_round_trip_with_point_clouds(tmp_path: Path) -> None:
    truth = write_cornell(tmp_path, 3, seed=1)
    read, problems, errors = _read_all(CornellReader(str(tmp_path)))
    assert problems == [] and errors == []
    assert sorted(read) == truth.keys
    for key, s in read.items():
        assert np.array_equal(s.rgb, truth.rgb[key])
        assert _same_grasps(s.grasps, truth.grasps[key])
        assert _same_grasps(s.neg_grasps, truth.neg_grasps[key])
        t = truth.depth[key]
        assert np.array_equal(np.isnan(s.depth), np.isnan(t))
        assert np.allclose(s.depth[~np.isnan(t)], t[~np.isnan(t)], atol=1e-5)
        assert [f.role for f in s.files] == ["rgb", "grasps", "neg_grasps", "pcd"]


def test_jacquard_round_trip(tmp_path: Path) -> None:
    truth = write_jacquard(tmp_path, 2, 2, seed=2)
    read, problems, errors = _read_all(JacquardReader(str(tmp_path)))
    assert problems == [] and errors == []
    assert sorted(read) == truth.keys
    for key, s in read.items():
        assert s.object_id == truth.object_id[key]
        assert np.array_equal(s.rgb, truth.rgb[key]) and np.array_equal(s.mask, truth.mask[key])
        assert np.array_equal(s.depth, truth.depth[key])
        assert np.array_equal(s.stereo_depth, truth.stereo_depth[key], equal_nan=True)
        assert _same_grasps(s.grasps, truth.grasps[key], tol=1e-4)


# -- PCD -------------------------------------------------------------------------------------


def test_pcd_depth_is_euclidean_range_over_1000() -> None:
    rows = "3 4 0 0 0\n0 0 1200 0 641\nnan nan nan 0 5\n"
    depth, problems = parse_pcd_depth((PCD_HEADER.format(n=3) + rows).encode(), file="x.txt")
    assert problems == []
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    assert depth[0, 0] == pytest.approx(0.005)  # |(3, 4, 0)| = 5 mm
    assert depth[1, 1] == pytest.approx(1.2)  # index 641 -> row 1, col 1
    assert np.isnan(depth).sum() == 480 * 640 - 2  # the NaN point is a missing pixel


def test_pcd_malformed_rows_are_reported_with_lines() -> None:
    body = "1 1 1 0 0\n1 2 x 0 1\n1 1 1 0\n1 1 1 0 999999\n2 2 2 0 3\r\n"
    depth, problems = parse_pcd_depth((PCD_HEADER.format(n=5) + body).encode(), file="p.txt")
    header_lines = PCD_HEADER.count("\n")
    kinds = [(p.kind, p.line) for p in problems]
    assert ("bad_pcd_row", header_lines + 2) in kinds and ("bad_pcd_row", header_lines + 3) in kinds
    assert any(p.value == "999999.0" for p in problems)
    assert np.isfinite(depth).sum() == 2


@pytest.mark.parametrize(
    "header,kind",
    [
        ("VERSION .7\nFIELDS x y z\nDATA ascii\n", "bad_pcd_header"),
        ("VERSION .7\nFIELDS x y z rgb index\nDATA binary\n", "bad_pcd_header"),
        ("VERSION .7\nFIELDS x y z rgb index\n", "bad_pcd_header"),
    ],
)
def test_pcd_bad_header_is_a_sample_error(header: str, kind: str) -> None:
    with pytest.raises(SampleError) as e:
        parse_pcd_depth((header + "1 2 3 4 5\n").encode(), file="h.txt", key="pcd0001")
    assert e.value.problem.kind == kind and e.value.problem.file == "h.txt"


def test_pcd_text_from_factory_round_trips() -> None:
    rng = np.random.default_rng(0)
    d = np.full((480, 640), np.nan, np.float32)
    d[10:20, 30:50] = 0.75
    depth, problems = parse_pcd_depth(pcd_text(d, rng).encode(), file="f.txt")
    assert (
        problems == []
        and np.allclose(depth[10:20, 30:50], 0.75, atol=1e-6)
        and np.isnan(depth).sum() == d.size - 200
    )


# -- rectangle and grasp text ------------------------------------------------------------------


def test_rectangles_bad_lines() -> None:
    text = (
        "1 1\r\n5 1 \r\n5 3\r\n1 3\n"
        "1 1\nfoo 1\n5 3\n1 3\n"
        "0 0\n4 0\n4 2\n0 2\n"
        "inf 0\n1 1\n2 2\n3 3\n"
        "7 7\n8 8\n"
    )
    g, problems = parse_rectangles(text, file="r.txt")
    assert len(g) == 2  # rectangles 1 and 3
    got = {(p.kind, p.line) for p in problems}
    assert got == {("malformed_line", 6), ("nan_corner", 13), ("incomplete_rectangle", 17)}
    assert np.allclose(g[0], [3, 2, 4, 2, 0])


def test_rectangles_zero_size_dropped() -> None:
    g, problems = parse_rectangles("1 1\n1 1\n1 1\n1 1\n", file="z.txt")
    assert g.shape == (0, 5) and problems[0].kind == "degenerate_rectangle" and problems[0].line == 1


def test_jacquard_grasp_lines() -> None:
    text = "10;20;90;30;5\r\n10;20;-90;30;5\r\n1;2;3;4\r\n1;2;x;4;5\r\n1;2;nan;4;5\r\n1;2;3;0;5\r\n\r\n"
    g, problems = parse_jacquard_grasps(text, file="g.txt")
    assert len(g) == 2
    assert np.allclose(g[:, 4], [-np.pi / 2, -np.pi / 2])  # +-90 degrees fold to -pi/2
    assert [(p.kind, p.line) for p in problems] == [
        ("malformed_line", 3),
        ("malformed_line", 4),
        ("non_finite", 5),
        ("degenerate_rectangle", 6),
    ]


def test_object_map_and_background_mapping() -> None:
    m, problems = parse_object_map(
        "image,object,description\r\n100, 7, mug\r\npcd0101;8\r\n0102 9 extra words\r\nbad\r\n100 3\n",
        file="m.txt",
    )
    assert m == {"pcd0100": "7", "pcd0101": "8", "pcd0102": "9"}
    assert [(p.kind, p.line) for p in problems] == [("malformed_line", 5), ("duplicate_key", 6)]
    b, problems = parse_background_mapping("pcd0100r.png pcdb0002r.png\r\npcd0101r.png\r\n", file="b.txt")
    assert b == {"pcd0100": "pcdb0002"} and problems[0].line == 2


# -- bad files in a tree -----------------------------------------------------------------------


def test_cornell_bad_samples_do_not_sink_the_rest(tmp_path: Path) -> None:
    write_cornell(tmp_path, 6, seed=3, pcd=False)
    f = tmp_path / "01"
    png = (f / "pcd0100r.png").read_bytes()
    (f / "pcd0100r.png").write_bytes(png[: len(png) // 3])  # truncated
    (f / "pcd0101cpos.txt").unlink()  # missing companion
    (f / "pcd0102cpos.txt").write_bytes(b"1 1\n\xff\xfe 2\n3 3\n1 3\n")  # non-UTF-8
    import cv2

    cv2.imwrite(str(f / "pcd0103r.png"), np.zeros((10, 10, 3), np.uint8))  # wrong size
    (tmp_path / "02").mkdir()
    (tmp_path / "02" / "pcd0104r.png").write_bytes((f / "pcd0104r.png").read_bytes())  # duplicate key
    read, problems, errors = _read_all(CornellReader(str(tmp_path)))
    assert sorted(read) == ["pcd0102", "pcd0104", "pcd0105"]
    assert sorted((p.kind, p.key) for p in errors) == [
        ("missing_file", "pcd0101"),
        ("unreadable_image", "pcd0100"),
        ("wrong_size", "pcd0103"),
    ]
    assert [(p.kind, p.file) for p in problems] == [("duplicate_key", "02/pcd0104r.png")]
    p102 = {p.kind for p in read["pcd0102"].problems}
    assert {"non_utf8", "malformed_line"} <= p102
    assert all(p.key is not None and p.file and p.severity == "error" for p in errors)
    assert all(
        any(k == "missing_file" for k in [p.kind for p in s.problems]) for s in read.values()
    )  # no depth


def test_jacquard_bad_samples(tmp_path: Path) -> None:
    truth = write_jacquard(tmp_path, 1, 5, seed=4)
    keys = truth.keys
    obj = truth.object_id[keys[0]]
    d = tmp_path / obj
    import cv2

    cv2.imwrite(str(d / f"{keys[0]}_mask.png"), np.zeros((7, 7), np.uint8))  # wrong size
    t = (d / f"{keys[1]}_perfect_depth.tiff").read_bytes()
    (d / f"{keys[1]}_perfect_depth.tiff").write_bytes(t[:200])  # truncated TIFF
    (d / f"{keys[2]}_RGB.png").unlink()
    (d / f"{keys[3]}_grasps.txt").write_bytes(b"")  # empty grasp file: ingested, reported
    read, problems, errors = _read_all(JacquardReader(str(tmp_path)))
    assert problems == []
    assert sorted((p.kind, p.key) for p in errors) == sorted(
        [("wrong_size", keys[0]), ("unreadable_image", keys[1]), ("missing_file", keys[2])]
    )
    assert sorted(read) == [keys[3], keys[4]]
    assert read[keys[3]].grasps.shape == (0, 5) and [p.kind for p in read[keys[3]].problems] == ["no_grasps"]


def _png_header(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + struct.pack(">I", 13)
        + b"IHDR"
        + ihdr
        + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    )


def test_huge_image_refused_before_decoding() -> None:
    data = _png_header(10000, 6000) + b"\x00" * 100
    assert image_header_size(data) == (10000, 6000) and 10000 * 6000 > MAX_PIXELS
    with pytest.raises(SampleError) as e:
        decode_image(data, file="big.png", key="k", mode="rgb")
    assert e.value.problem.kind == "image_too_large" and e.value.problem.value == "10000x6000"


def test_tiff_header_size(tmp_path: Path) -> None:
    import cv2

    cv2.imwrite(str(tmp_path / "a.tiff"), np.zeros((37, 53), np.float32))
    assert image_header_size((tmp_path / "a.tiff").read_bytes()) == (53, 37)
    with pytest.raises(ValueError):
        image_header_size(b"II*\x00\x08\x00\x00\x00")


def test_zip_unsafe_members_refused(tmp_path: Path) -> None:
    src = tmp_path / "src"
    truth = write_jacquard(src, 1, 1, seed=5)
    key = truth.keys[0]
    obj = truth.object_id[key]
    with zipfile.ZipFile(tmp_path / "data.zip", "w") as z:
        for f in sorted((src / obj).iterdir()):
            z.write(f, f"J/{obj}/{f.name}")
        z.writestr("../evil/1_x_RGB.png", b"x")
        z.writestr("/abs/2_y_RGB.png", b"y")
    r = JacquardReader(str(tmp_path / "data.zip"))
    refs, problems = r.discover()
    assert [x.key for x in refs] == [key]
    assert sorted(p.value for p in problems if p.kind == "unsafe_member") == [
        "../evil/1_x_RGB.png",
        "/abs/2_y_RGB.png",
    ]
    assert np.array_equal(r.read(refs[0]).rgb, truth.rgb[key])


def test_missing_root_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no such file or folder"):
        CornellReader(str(tmp_path / "nope"))
