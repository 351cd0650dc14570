"""Depth units (issue 25, point 6): gkdata.camera.depth.read_depth (integers are millimetres, floats
metres, unless --depth-scale says otherwise; an implausible range refused), and what ``gknet pick``
and ``gknet predict`` make of it: poses at the right metres, the scale recorded, exit 2 with the
numbers for a depth in the wrong units. Expected positions come from the pinhole formula of
CONVENTIONS.md worked by hand, not from the code under test."""

from __future__ import annotations

import json
import math
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from gkcli.pick_cli import pick
from gkdata.camera.depth import (
    INTEGER_SCALE,
    PLAUSIBLE_RANGE_M,
    DepthFileError,
    DepthScaleError,
    read_depth,
)
from gkdata.schemas import load_schema, validate

FX, CX, CY = 200.0, 79.5, 59.5


def scene_mm() -> np.ndarray:
    """(120, 160) uint16 millimetres: table at 1000 mm, box A (x 40..59, y 40..59) top at 950 mm,
    box B (x 65..94, y 30..69) at 920 mm, a few pixels without a return (0)."""
    d = np.full((120, 160), 1000, np.uint16)
    d[40:60, 40:60] = 950
    d[30:70, 65:95] = 920
    d[100:103, 5:8] = 0
    return d


def write_inputs(folder: Path) -> dict[str, Path]:
    # 0 hits B with a finger; 1 the same grasp turned 90 deg (free: the one chosen); 2 on bare table
    grasps = [[49.5, 49.5, 30, 10, 0.0], [49.5, 49.5, 30, 10, -math.pi / 2], [130, 100, 30, 10, 0.0]]
    (folder / "c.json").write_text(json.dumps({"grasps": grasps, "scores": [0.9, 0.5, 0.8]}))
    (folder / "cam.yaml").write_text(
        "image_width: 160\nimage_height: 120\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
        f"  data: [{FX}, 0, {CX}, 0, {FX}, {CY}, 0, 0, 1]\ndistortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0, 0, 0, 0, 0]\n"
    )
    mm = scene_mm()
    np.save(folder / "mm.npy", mm)
    assert cv2.imwrite(str(folder / "mm.png"), mm)
    np.save(folder / "mm_float.npy", mm.astype(np.float32))  # millimetres written as float
    np.save(folder / "m_float.npy", np.where(mm > 0, mm / 1000.0, np.nan).astype(np.float32))
    return {
        "c": folder / "c.json",
        "cam": folder / "cam.yaml",
        **{p.stem: p for p in folder.glob("*.npy")},
        "png": folder / "mm.png",
    }


def run(args: list[object]) -> object:
    return CliRunner().invoke(pick, [str(a) for a in args])


def expected_position(u: float, v: float, z: float) -> list[float]:
    return [(u - CX) * z / FX, (v - CY) * z / FX, z]


@pytest.mark.parametrize("depth", ["mm", "png"])
def test_uint16_millimetre_depth_gives_poses_in_metres(tmp_path: Path, depth: str) -> None:
    f = write_inputs(tmp_path)
    res = run(["--candidates", f["c"], "--depth", f[depth], "--camera", f["cam"], "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert validate(doc, load_schema("pick")) == [] and doc["format_version"] == "1.3"
    assert doc["depth_scale"] == 0.001
    chosen = doc["chosen"]
    assert chosen["index"] == 1
    # box A's top: 950 mm = 0.95 m (it used to be 950 m)
    assert chosen["pose"]["position"] == pytest.approx(expected_position(49.5, 49.5, 0.95), abs=1e-6)
    assert chosen["pose"]["opening_m"] == pytest.approx(30 * 0.95 / FX, rel=1e-6)
    assert doc["support"]["kind"] == "plane"


def test_the_same_scene_in_any_units_gives_the_same_pose(tmp_path: Path) -> None:
    f = write_inputs(tmp_path)
    base = ["--candidates", f["c"], "--camera", f["cam"], "--json"]
    poses = {}
    for name, extra in (("mm", []), ("m_float", []), ("mm_float", ["--depth-scale", "0.001"])):
        res = run(base + ["--depth", f[name]] + extra)
        assert res.exit_code == 0, res.output
        doc = json.loads(res.stdout)
        poses[name] = doc["chosen"]["pose"]["position"]
        assert doc["depth_scale"] == (1.0 if name == "m_float" else 0.001)
    for p in poses.values():
        assert p == pytest.approx(expected_position(49.5, 49.5, 0.95), abs=1e-6)


def test_depth_in_the_wrong_units_is_refused_with_the_numbers(tmp_path: Path) -> None:
    f = write_inputs(tmp_path)
    # millimetres written as floats: the table would be 920 to 1,000 m away
    res = run(["--candidates", f["c"], "--depth", f["mm_float"], "--json"])
    assert res.exit_code == 2, res.output
    msg = res.stderr.strip()
    assert msg.count("\n") == 0 and "depths from 920 to 1000 m" in msg and "--depth-scale" in msg, msg
    assert "0.05 to 20 m" in msg
    # an integer depth declared in metres per unit
    res = run(["--candidates", f["c"], "--depth", f["mm"], "--depth-scale", "1", "--json"])
    assert res.exit_code == 2 and "depths from 920 to 1000 m" in res.stderr
    # a float depth of 1,475 m (a Jacquard depth written in mm)
    np.save(tmp_path / "far.npy", np.full((120, 160), 1475.0, np.float32))
    res = run(["--candidates", f["c"], "--depth", tmp_path / "far.npy"])
    assert res.exit_code == 2 and "depths from 1475 to 1475 m" in res.stderr, res.output
    # metres declared as millimetres: 0.92 to 1 mm
    res = run(["--candidates", f["c"], "--depth", f["m_float"], "--depth-scale", "0.001"])
    assert res.exit_code == 2 and "depths from 0.00092 to 0.001 m" in res.stderr, res.output
    res = run(["--candidates", f["c"], "--depth", f["mm"], "--depth-scale", "0"])
    assert res.exit_code == 2 and "--depth-scale" in res.output


def test_read_depth_units_and_the_plausible_range(tmp_path: Path) -> None:
    assert INTEGER_SCALE == 0.001 and PLAUSIBLE_RANGE_M == (0.05, 20.0)
    for dtype in (np.uint16, np.int32, np.uint32, np.int64):
        p = tmp_path / f"d_{np.dtype(dtype).name}.npy"
        np.save(p, np.array([[500, 0], [2000, 1000]], dtype))
        d = read_depth(p)
        assert d.scale == 0.001 and d.stored == np.dtype(dtype).name and d.metres.dtype == np.float32
        # hand: 500 mm = 0.5 m, 0 is no return, 2000 mm = 2 m
        assert np.allclose(d.metres, [[0.5, np.nan], [2.0, 1.0]], equal_nan=True)
    np.save(tmp_path / "f64.npy", np.array([[0.5, -1.0], [np.inf, 1.5]], np.float64))
    d = read_depth(tmp_path / "f64.npy")
    assert d.scale == 1.0 and np.allclose(d.metres, [[0.5, np.nan], [np.nan, 1.5]], equal_nan=True)
    # stray pixels (under 1 %) outside the range do not refuse a real depth; 2 % do
    big = np.full((100, 100), 800, np.uint16)
    big.flat[:50] = 10  # 1 cm: 0.5 % of the pixels
    assert np.nanmin(read_depth(_save(tmp_path, "stray.npy", big)).metres) == pytest.approx(0.01)
    big.flat[:200] = 10
    with pytest.raises(DepthScaleError) as exc:
        read_depth(_save(tmp_path, "stray2.npy", big))
    assert exc.value.kind == "implausible_range" and "depths from 0.01 to 0.8 m" in str(exc.value)
    # an all-invalid depth is not refused here (the pick says there is no depth)
    assert np.isnan(read_depth(_save(tmp_path, "zero.npy", np.zeros((4, 4), np.uint16))).metres).all()


def _save(folder: Path, name: str, a: np.ndarray) -> Path:
    np.save(folder / name, a)
    return folder / name


def _npy_header(shape: tuple[int, ...], descr: str = "<f4") -> bytes:
    h = repr({"descr": descr, "fortran_order": False, "shape": shape}).encode()
    h += b" " * (-(10 + len(h) + 1) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h


def test_hostile_depth_files_are_refused_before_they_cost_memory(tmp_path: Path) -> None:
    import tracemalloc

    cases = {
        # a header announcing 10^10 float32 pixels (40 GB) over 16 bytes of data
        "huge.npy": (_npy_header((100_000, 100_000)) + b"\0" * 16, "more than 50,000,000 pixels"),
        "short.npy": (_npy_header((100, 100)) + b"\0" * 16, "shorter than its header's shape"),
        "obj.npy": (_npy_header((2, 2), "|O"), "integers or floats, not object"),
        "c64.npy": (_npy_header((2, 2), "<c8") + b"\0" * 32, "integers or floats, not complex64"),
        "bool.npy": (_npy_header((2, 2), "|b1") + b"\0" * 4, "integers or floats, not bool"),
        "rgb.npy": (_npy_header((2, 2, 3), "|u1") + b"\1" * 12, "one channel, got shape (2, 2, 3)"),
        "junk.png": (b"not an image", "not a readable depth image"),
    }
    # a PNG whose header announces 100,000 x 100,000 pixels
    ihdr = struct.pack(">IIBBBBB", 100_000, 100_000, 16, 0, 0, 0, 0)
    png = (
        b"\x89PNG\r\n\x1a\n"
        + struct.pack(">I", 13)
        + b"IHDR"
        + ihdr
        + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    )
    cases["bomb.png"] = (png, "announces 100000x100000 pixels")
    tracemalloc.start()
    try:
        for name, (data, fragment) in cases.items():
            (tmp_path / name).write_bytes(data)
            with pytest.raises(DepthFileError) as exc:
                read_depth(tmp_path / name)
            assert str(exc.value).startswith(str(tmp_path / name)) and fragment in str(exc.value), str(
                exc.value
            )
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20 * 2**20
    for src in ("/dev/zero",):
        with pytest.raises(DepthFileError) as exc:
            read_depth(src)
        assert exc.value.kind == "not_a_file"
    with pytest.raises(DepthFileError, match="depth is 160x120, the image 10x10") as exc:
        read_depth(_save(tmp_path, "s.npy", scene_mm()), (10, 10))
    assert exc.value.kind == "size"


def test_real_depth_files_read_in_metres(samples: Path) -> None:
    """Every float TIFF of the real samples (Jacquard perfect / stereo depth, GG-CNN's Cornell d.tiff) is
    metres: read with scale 1 and inside the plausible range (Jacquard's camera ~1.5 m above the
    table, Cornell's 0.7 to 2 m)."""
    files = sorted(samples.glob("**/*.tif*"))
    if not files:
        pytest.skip(f"no depth TIFF under {samples}")
    for f in files:
        d = read_depth(f)
        v = d.metres[np.isfinite(d.metres)]
        assert d.scale == 1.0 and d.stored == "float32" and 0.5 < np.median(v) < 2.5, f


@pytest.mark.slow  # builds and runs a tiny network: ~20 s on 2 shared cores
def test_predict_records_the_depth_scale_and_refuses_wrong_units(tmp_path: Path) -> None:
    import torch

    from gkcli.gknet_cli import cli
    from gknet.checkpoint import save_checkpoint
    from gknet.models import build_model

    f = write_inputs(tmp_path)
    rgb = tmp_path / "rgb.png"
    assert cv2.imwrite(str(rgb), np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8))
    torch.manual_seed(0)
    ck = tmp_path / "tiny.pt"
    save_checkpoint(
        ck,
        {
            "model": build_model("dla34-tiny", 36).state_dict(),
            "arch": {"arch": "dla34-tiny", "num_classes": 36},
            "normalization": {"mean": [0.5, 0.5, 0.5], "std": [0.25, 0.25, 0.25]},
            "input_size": 64,
            "num_classes": 36,
            "height": 5.0,
            "preset": "ajd",
        },
    )
    base = ["predict", "--checkpoint", str(ck), str(rgb), "--camera", str(f["cam"]), "--device", "cpu"]
    res = CliRunner().invoke(cli, base + ["--depth", str(f["png"]), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert validate(doc, load_schema("prediction")) == [] and doc["depth_scale"] == 0.001
    zs = [p["position"][2] for p in doc["poses"] if p is not None]
    assert zs and all(0.92 - 1e-6 <= z <= 1.0 + 1e-6 for z in zs)  # the scene's 920 to 1000 mm
    res = CliRunner().invoke(cli, base + ["--depth", str(f["mm_float"]), "--json"])
    assert res.exit_code == 2 and "depths from 920 to 1000 m" in res.stderr, res.output


def test_a_camera_without_size_is_checked_over_the_depth_image(tmp_path: Path) -> None:
    """A simple camera file without width / height is checked against the depth's 160 x 120: a barrel
    distortion k1 = -5 folds the image over (hand: at the corner r^2 = (79.5/200)^2 + (59.5/200)^2 = 0.25,
    1 + k1 r^2 = -0.25 < 0), and a principal point at x = 400 lies 2.5 widths outside; exit 2."""
    f = write_inputs(tmp_path)
    for extra, fragment in (
        ({"dist": [-5, 0, 0, 0, 0]}, "cannot be inverted over the 160x120 image"),
        ({"cx": 400.0}, "principal point cx = 400 is outside the 160x120 image"),
    ):
        cam = tmp_path / "simple.json"
        cam.write_text(json.dumps({"fx": FX, "fy": FX, "cx": CX, "cy": CY, **extra}))
        res = run(["--candidates", f["c"], "--depth", f["mm"], "--camera", cam, "--json"])
        assert res.exit_code == 2 and fragment in res.stderr and "mm.npy is 160x120" in res.stderr, res.output
    cam.write_text(json.dumps({"fx": FX, "fy": FX, "cx": CX, "cy": CY, "dist": [-0.1, 0, 0, 0, 0]}))
    res = run(["--candidates", f["c"], "--depth", f["mm"], "--camera", cam, "--json"])
    assert res.exit_code == 0, res.output
