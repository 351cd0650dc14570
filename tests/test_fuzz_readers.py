"""Fuzzing the readers (slow; derandomised hypothesis, 10,200 generated inputs in all).

The property everywhere: no uncaught exception. Parsers return what they could read plus recorded
problems; a sample that cannot be read raises SampleError carrying a Problem with its file.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gkdata.readers import CornellReader, JacquardReader, SampleError
from gkdata.readers.common import decode_image, decode_text
from gkdata.readers.cornell import parse_background_mapping, parse_object_map, parse_rectangles
from gkdata.readers.jacquard import parse_jacquard_grasps
from gkdata.readers.pcd import parse_pcd_depth

pytestmark = pytest.mark.slow

FUZZ = settings(
    derandomize=True,
    max_examples=1500,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
#: the whole-sample fuzzers: fewer examples (each reads a sample from disk), a module fixture
WHOLE_SAMPLE = settings(
    FUZZ,
    max_examples=600,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

_numberish = st.sampled_from(
    [
        "0",
        "1",
        "-3.5",
        "1e3",
        "NaN",
        "nan",
        "inf",
        "-inf",
        "1e400",
        "",
        " ",
        "x",
        "1,5",
        "٣",
        "0x1p3",
        "1_000",
        "+.5",
        "\t",
        "\x00",
        "\ufeff1",
    ]
)
_seps = st.sampled_from([" ", ";", "\t", "  ", ",", ";;", " ; "])
_nl = st.sampled_from(["\n", "\r\n", "\r", "\n\n", ""])


@st.composite
def grassy_text(draw, fields: int) -> str:
    lines = []
    for _ in range(draw(st.integers(0, 14))):
        n = draw(st.integers(0, fields + 2))
        sep = draw(_seps)
        lines.append(sep.join(draw(_numberish) for _ in range(n)) + draw(st.sampled_from(["", " ", "\t"])))
        lines.append(draw(_nl))
    if draw(st.booleans()):
        lines.append(draw(st.text(max_size=40)))
    return "".join(lines)


def _check_problems(problems, file):
    for p in problems:
        assert p.file == file and p.kind and p.message
        assert p.line is None or p.line >= 1


@FUZZ
@given(grassy_text(2))
def test_fuzz_cornell_rectangles(text: str) -> None:
    g, problems = parse_rectangles(text, file="f.txt")
    assert g.ndim == 2 and g.shape[1] == 5 and g.dtype == np.float32
    assert np.isfinite(g).all()
    _check_problems(problems, "f.txt")


@FUZZ
@given(grassy_text(5))
def test_fuzz_jacquard_lines(text: str) -> None:
    text = text.replace(" ", ";")
    g, problems = parse_jacquard_grasps(text, file="g.txt")
    assert g.shape[1] == 5 and np.isfinite(g).all() and (g[:, 2:4] > 0).all()
    assert ((g[:, 4] >= -np.pi / 2 - 1e-6) & (g[:, 4] < np.pi / 2 + 1e-6)).all()
    _check_problems(problems, "g.txt")


@FUZZ
@given(st.binary(max_size=200))
def test_fuzz_maps_and_encodings(data: bytes) -> None:
    problems: list = []
    text = decode_text(data, file="m.txt", key=None, problems=problems)
    assert isinstance(text, str)
    m, p1 = parse_object_map(text, file="m.txt")
    b, p2 = parse_background_mapping(text, file="m.txt")
    assert all(k.startswith("pcd") for k in m) and all(v.startswith("pcdb") for v in b.values())
    _check_problems(problems + p1 + p2, "m.txt")


_HEADER_LINES = [
    "# .PCD v.7",
    "VERSION .7",
    "FIELDS x y z rgb index",
    "FIELDS x y z",
    "FIELDS index x y z",
    "SIZE 4 4 4 4 4",
    "TYPE F F F F U",
    "COUNT 1 1 1 1 1",
    "COUNT 2 1 1 1 1",
    "WIDTH 3",
    "HEIGHT 1",
    "POINTS 3",
    "VIEWPOINT 0 0 0 1 0 0 0",
    "DATA ascii",
    "DATA binary",
    "DATA",
    "",
    "garbage here",
]


@st.composite
def pcd_bytes(draw) -> bytes:
    header = draw(st.lists(st.sampled_from(_HEADER_LINES), max_size=12))
    if draw(st.booleans()):
        header = ["VERSION .7", "FIELDS x y z rgb index", "COUNT 1 1 1 1 1"] + header + ["DATA ascii"]
    rows = []
    for _ in range(draw(st.integers(0, 8))):
        n = draw(st.integers(0, 7))
        vals = [
            draw(
                st.one_of(_numberish, st.integers(-10, 400000).map(str), st.floats(allow_nan=True).map(repr))
            )
            for _ in range(n)
        ]
        rows.append(" ".join(vals))
    nl = draw(st.sampled_from(["\n", "\r\n"]))
    data = (nl.join(header + rows) + nl).encode("utf-8", "surrogatepass")
    if draw(st.booleans()):
        data = data[: draw(st.integers(0, len(data)))]
    return data


@FUZZ
@given(pcd_bytes())
def test_fuzz_pcd(data: bytes) -> None:
    try:
        depth, problems = parse_pcd_depth(data, file="p.txt", key="pcd0001")
    except SampleError as exc:
        assert exc.problem.file == "p.txt" and exc.problem.severity == "error"
        return
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    assert not (depth[np.isfinite(depth)] < 0).any()
    _check_problems(problems, "p.txt")


def _real_images() -> list[bytes]:
    out = []
    rgb = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)
    for ext, img in (
        (".png", rgb),
        (".png", rgb[:, :, 0]),
        (".tiff", rgb[:, :, 0].astype(np.float32) / 100),
        (".tiff", rgb),
    ):
        ok, buf = cv2.imencode(ext, img)
        assert ok
        out.append(buf.tobytes())
    return out


_IMAGES = _real_images()


@FUZZ
@given(
    st.integers(0, len(_IMAGES) - 1),
    st.integers(0, 10**6),
    st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=4),
    st.sampled_from(["rgb", "gray", "float"]),
)
def test_fuzz_truncated_and_corrupt_images(which: int, cut: int, flips, mode: str) -> None:
    data = bytearray(_IMAGES[which])
    data = data[: cut % (len(data) + 1)]
    for pos, val in flips:
        if data:
            data[pos % len(data)] = val
    try:
        img = decode_image(bytes(data), file="i.png", key="k", mode=mode)
    except SampleError as exc:
        assert exc.problem.file == "i.png" and exc.problem.key == "k"
        return
    assert isinstance(img, np.ndarray) and img.size > 0
    if mode == "rgb":
        assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8


@FUZZ
@given(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1), st.sampled_from([3, 4, 5, 16]), st.booleans())
def test_fuzz_tiff_headers(width: int, height: int, typ: int, big_endian: bool) -> None:
    e = ">" if big_endian else "<"
    head = (b"MM\x00*" if big_endian else b"II*\x00") + struct.pack(e + "I", 8)
    entries = struct.pack(e + "HHII", 256, typ, 1, width % 65536 if typ == 3 else width)
    entries += struct.pack(e + "HHII", 257, typ, 1, height % 65536 if typ == 3 else height)
    data = head + struct.pack(e + "H", 2) + entries + b"\x00" * 8
    try:
        decode_image(data, file="t.tiff", key="k", mode="float")
    except SampleError as exc:
        assert exc.problem.kind in ("image_too_large", "unreadable_image", "bad_image_type")


@pytest.fixture(scope="module")
def cornell_tree(tmp_path_factory) -> Path:
    from factories import write_cornell

    root = tmp_path_factory.mktemp("fuzzcornell")
    write_cornell(root, 1, seed=5, pcd=False)
    return root


@WHOLE_SAMPLE
@given(st.sampled_from(["pcd0100r.png", "pcd0100cpos.txt", "pcd0100cneg.txt"]), st.binary(max_size=300))
def test_fuzz_whole_cornell_sample(cornell_tree: Path, name: str, junk: bytes) -> None:
    f = cornell_tree / "01" / name
    keep = f.read_bytes()
    try:
        f.write_bytes(junk if name.endswith(".txt") else keep[: len(junk)] + junk)
        r = CornellReader(str(cornell_tree))
        refs, problems = r.discover()
        try:
            s = r.read(refs[0])
        except SampleError as exc:
            assert exc.problem.key == "pcd0100"
        else:
            assert s.grasps.shape[1] == 5 and np.isfinite(s.grasps).all()
    finally:
        f.write_bytes(keep)


@pytest.fixture(scope="module")
def jacquard_tree(tmp_path_factory) -> Path:
    from factories import write_jacquard

    root = tmp_path_factory.mktemp("fuzzjacquard")
    write_jacquard(root, 1, 1, size=32, seed=6)
    return root


@WHOLE_SAMPLE
@given(
    st.sampled_from(["RGB.png", "mask.png", "perfect_depth.tiff", "stereo_depth.tiff", "grasps.txt"]),
    st.binary(max_size=300),
    st.integers(0, 5000),
)
def test_fuzz_whole_jacquard_sample(jacquard_tree: Path, suffix: str, junk: bytes, cut: int) -> None:
    f = next(jacquard_tree.rglob(f"*_{suffix}"))
    keep = f.read_bytes()
    try:
        f.write_bytes(junk if suffix.endswith(".txt") else keep[:cut] + junk)
        r = JacquardReader(str(jacquard_tree))
        refs, _ = r.discover()
        try:
            s = r.read(refs[0])
        except SampleError as exc:
            assert exc.problem.key == refs[0].key and exc.problem.severity == "error"
        else:
            assert s.rgb.ndim == 3 and s.grasps.shape[1] == 5
    finally:
        f.write_bytes(keep)
