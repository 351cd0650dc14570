"""gkdata.camera: camera files (ROS camera_info in its two YAML forms, the simple JSON), extrinsics,
projection / deprojection with and without distortion, and the errors bad files get."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gkdata.camera import Camera, CameraFileError, read_camera, read_extrinsics

# as camera_calibration writes it (ROS 1 and 2)
CALIBRATION_YAML = """\
image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [612.5, 0, 321.25, 0, 611.75, 238.5, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.12, 0.031, 0.0005, -0.0007, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [600, 0, 320, 0, 0, 600, 240, 0, 0, 0, 1, 0]
"""

# as `rostopic echo -n1 /camera/color/camera_info` prints it (ROS 1 message field names)
MESSAGE_YAML = """\
header:
  seq: 17
  stamp: {secs: 1700000000, nsecs: 5}
  frame_id: "camera_color_optical_frame"
height: 720
width: 1280
distortion_model: "plumb_bob"
D: [0.0, 0.0, 0.0, 0.0, 0.0]
K: [910.1, 0.0, 641.2, 0.0, 909.8, 362.7, 0.0, 0.0, 1.0]
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [910.1, 0.0, 641.2, 0.0, 0.0, 909.8, 362.7, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
roi: {x_offset: 0, y_offset: 0, height: 0, width: 0, do_rectify: False}
---
"""


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_ros_calibration_file(tmp_path: Path) -> None:
    cam = read_camera(write(tmp_path, "cal.yaml", CALIBRATION_YAML))
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (612.5, 611.75, 321.25, 238.5)
    assert (cam.width, cam.height) == (640, 480)
    assert cam.dist == (-0.12, 0.031, 0.0005, -0.0007, 0.0) and cam.distorted


def test_ros_message_forms_and_p_only(tmp_path: Path) -> None:
    cam = read_camera(write(tmp_path, "info.yaml", MESSAGE_YAML))  # with rostopic's closing '---'
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == (910.1, 909.8, 641.2, 362.7, 1280, 720)
    assert not cam.distorted  # all-zero D
    ros2 = (
        MESSAGE_YAML.replace("---\n", "")
        .replace("\nD:", "\nd:")
        .replace("\nK:", "\nk:")
        .replace("\nP:", "\np:")
    )
    assert read_camera(write(tmp_path, "info2.yaml", ros2)).fx == 910.1
    # K all zeros (uncalibrated raw stream): P gives the rectified image's intrinsics, no distortion
    p_only = CALIBRATION_YAML.replace(
        "data: [612.5, 0, 321.25, 0, 611.75, 238.5, 0, 0, 1]", "data: [0, 0, 0, 0, 0, 0, 0, 0, 0]"
    )
    cam = read_camera(write(tmp_path, "p.yaml", p_only))
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.dist) == (600.0, 600.0, 320.0, 240.0, None)


def test_simple_json_and_options_form(tmp_path: Path) -> None:
    p = write(
        tmp_path,
        "c.json",
        json.dumps({"fx": 580, "fy": 581, "cx": 319.5, "cy": 239.5, "dist": [0.1, 0, 0, 0]}),
    )
    cam = read_camera(p)
    assert (cam.fx, cam.cy, cam.dist, cam.width) == (580.0, 239.5, (0.1, 0.0, 0.0, 0.0), None)


@pytest.mark.parametrize(
    "text, message",
    [
        ("fx: 500\nfy: 500\ncx: 1\n", "cy is missing"),
        ("fx: 500\nfy: 500\ncx: 1\ncy: 2\nfz: 3\n", "unknown field 'fz'"),
        ("fx: 'five'\nfy: 500\ncx: 1\ncy: 2\n", "fx must be a finite number, got 'five'"),
        ("fx: '1e999'\nfy: 500\ncx: 1\ncy: 2\n", "fx must be a finite number, got '1e999'"),
        ("fx: 'nan'\nfy: 500\ncx: 1\ncy: 2\n", "fx must be a finite number, got 'nan'"),
        ("fx: '1_000'\nfy: 500\ncx: 1\ncy: 2\n", "fx must be a finite number"),
        ("fx: -5\nfy: 500\ncx: 1\ncy: 2\n", "fx must be > 0, got -5"),
        (
            "fx: 5\nfy: 500\ncx: 1\ncy: 2\ndist: [1, 2]\n",
            "dist must be a list of 4 or 5 or 8 numbers, got 2 values",
        ),
        ("fx: .nan\nfy: 500\ncx: 1\ncy: 2\n", "fx must be a finite number, got nan"),
        ("[1, 2, 3]\n", "expected a mapping of camera fields"),
        ("fx: [1\n", "not valid YAML / JSON"),
        ("camera: x\n", "not a camera file"),
        ("fx: 1\n---\nfx: 2\n", "2 YAML documents; a camera file holds one"),
        (CALIBRATION_YAML.replace("image_width: 640\n", ""), "needs width and height"),
        (
            CALIBRATION_YAML.replace("image_height: 480", "image_height: -480"),
            "image_height must be a whole number of pixels > 0, got -480",
        ),
        (
            CALIBRATION_YAML.replace("0, 0, 1]\ndistortion_model", "0, 1]\ndistortion_model"),
            "camera_matrix.data must be a list of 9 numbers, got 8 values",
        ),
        (
            CALIBRATION_YAML.replace("data: [612.5,", "data: [abc,"),
            "camera_matrix.data[0] must be a finite number, got 'abc'",
        ),
        (
            CALIBRATION_YAML.replace("plumb_bob", "equidistant"),
            "distortion_model 'equidistant' is not supported",
        ),
        (CALIBRATION_YAML.replace("-0.0007, 0]", "-0.0007]"), "plumb_bob takes 5 coefficients, got 4"),
        (
            MESSAGE_YAML.replace("K: [910.1", "K: [-910.1").replace("D: [0.0", "D: [0.1"),
            "fx and fy must be > 0",
        ),
    ],
)
def test_bad_camera_files_name_file_field_and_value(tmp_path: Path, text: str, message: str) -> None:
    p = write(tmp_path, "bad.yaml", text)
    with pytest.raises(CameraFileError) as exc:
        read_camera(p)
    assert str(exc.value).startswith(str(p)) and message in str(exc.value), str(exc.value)


def test_unreadable_and_huge_camera_files(tmp_path: Path) -> None:
    with pytest.raises(CameraFileError, match="cannot read the camera file"):
        read_camera(tmp_path / "missing.yaml")
    big = tmp_path / "big.yaml"
    big.write_bytes(b"#" * (2 << 20))
    with pytest.raises(CameraFileError, match="cap"):
        read_camera(big)
    bin_ = tmp_path / "b.yaml"
    bin_.write_bytes(b"fx: \xff\n")
    with pytest.raises(CameraFileError, match="not UTF-8"):
        read_camera(bin_)


def test_extrinsics_forms_agree(tmp_path: Path) -> None:
    # 90 degrees about z, then a translation
    m = [[0, -1, 0, 0.5], [1, 0, 0, -0.2], [0, 0, 1, 1.1], [0, 0, 0, 1]]
    s = 0.5**0.5
    forms = {
        "rows.json": json.dumps(m),
        "key.yaml": "T_base_camera:\n" + "".join(f"  - {r}\n" for r in m),
        "flat.json": json.dumps({"T_base_camera": sum(m, [])}),
        "tq.yaml": f"translation: [0.5, -0.2, 1.1]\nrotation: [0, 0, {s}, {s}]\n",
        "tf.yaml": f"translation: {{x: 0.5, y: -0.2, z: 1.1}}\nrotation: {{x: 0, y: 0, z: {s}, w: {s}}}\n",
    }
    for name, text in forms.items():
        t = read_extrinsics(write(tmp_path, name, text))
        assert np.allclose(t, m, atol=1e-12), name


@pytest.mark.parametrize(
    "text, message",
    [
        ("[[1, 0, 0], [0, 1, 0], [0, 0, 1]]", "must be a list of 16 numbers, got 3 values"),
        ("[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "not a rotation"),
        ("[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]", "last row must be [0, 0, 0, 1]"),
        ("[[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "not a rotation"),
        (
            "translation: [1, 2]\nrotation: [0, 0, 0, 1]\n",
            "translation must be a list of 3 numbers, got 2 values",
        ),
        ("translation: [1, 2, 3]\nrotation: {x: 0, y: 0, z: 0}\n", "rotation.w is missing"),
        ("translation: [1, 2, 3]\n", "give both translation and rotation"),
        (
            "T_base_camera: [[1, 0, 0, x], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]",
            "T_base_camera[0][3] must be a finite number, got 'x'",
        ),
        ("hello", "expected a 4x4 matrix"),
    ],
)
def test_bad_extrinsics(tmp_path: Path, text: str, message: str) -> None:
    p = write(tmp_path, "bad.yaml", text)
    with pytest.raises(CameraFileError) as exc:
        read_extrinsics(p)
    assert str(exc.value).startswith(str(p)) and message in str(exc.value), str(exc.value)


def test_project_deproject_round_trip_with_distortion() -> None:
    cam = Camera(600.0, 602.0, 320.0, 240.0, 640, 480, (-0.2, 0.07, 0.001, -0.002, -0.01, 0.0, 0.0, 0.0))
    rng = np.random.default_rng(1)
    uv = rng.uniform([0, 0], [639, 479], size=(500, 2))
    z = rng.uniform(0.3, 2.0, size=500)
    p = cam.deproject(uv, z)
    assert np.allclose(p[:, 2], z)
    assert np.abs(cam.project(p) - uv).max() < 1e-6
    # pinhole: the formula of CONVENTIONS.md
    pin = Camera(600.0, 602.0, 320.0, 240.0)
    q = pin.deproject([[20.0, 40.0]], [0.5])[0]
    assert np.allclose(q, [(20 - 320) * 0.5 / 600, (40 - 240) * 0.5 / 602, 0.5])
    assert np.isnan(pin.project([[0.0, 0.0, -1.0]])).all()


def test_undistort_depth_moves_pixels_not_depths() -> None:
    cam = Camera(300.0, 300.0, 80.0, 60.0, 160, 120, (-0.3, 0.1, 0.0, 0.0, 0.0))
    d = np.full((120, 160), 1.25, np.float32)
    d[:, :5] = np.nan
    u = cam.undistort_depth(d)
    vals = u[np.isfinite(u)]
    assert vals.size > 0.8 * u.size and np.all(vals == np.float32(1.25))


def test_gkdata_camera_does_not_import_torch() -> None:
    code = (
        "import sys, gkdata.camera, gkdata.camera.files; assert 'torch' not in sys.modules, 'torch imported'"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


# ---- issue 25, points 3-5: one capped reader, YAML bombs, K and distortion checked, numbers as text


def test_camera_and_gripper_readers_refuse_devices_and_accept_a_bom(tmp_path: Path) -> None:
    import time

    from gknet.pick.gripper import GripperFileError, read_gripper

    link = tmp_path / "cam.yaml"
    link.symlink_to("/dev/zero")
    t0 = time.perf_counter()
    for reader, error in (
        (read_camera, CameraFileError),
        (read_extrinsics, CameraFileError),
        (read_gripper, GripperFileError),
    ):
        for src in ("/dev/zero", link):
            with pytest.raises(error) as exc:
                reader(src)
            assert exc.value.kind == "not_a_file" and "not a regular file" in str(exc.value)
    assert time.perf_counter() - t0 < 5  # refused before a byte is read (it used to read until killed)
    bom = write(tmp_path, "bom.yaml", "\ufeff" + CALIBRATION_YAML)
    assert read_camera(bom).fx == 612.5
    g = tmp_path / "g.yaml"
    g.write_bytes("\ufeffmax_opening_px: 90\n".encode())
    assert read_gripper(g).max_opening == 90.0
    ext = write(tmp_path, "t.yaml", "\ufeff[[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]")
    assert read_extrinsics(ext)[0, 3] == 0.5


def _laughs(levels: int = 9, key: str = "fx") -> str:
    """The 'billion laughs' YAML: level i is a list of 9 aliases of level i-1, so the last level expands
    to 9**levels strings (9**9 = 387,420,489) from ~340 bytes."""
    names = "abcdefghijklmnopq"
    lines = ["a: &a [" + ",".join(["lol"] * 9) + "]"]
    for i in range(1, levels):
        lines.append(f"{names[i]}: &{names[i]} [" + ",".join([f"*{names[i - 1]}"] * 9) + "]")
    lines.append(f"{key}: *{names[levels - 1]}")
    return "\n".join(lines) + "\n"


def test_a_yaml_alias_bomb_is_refused_before_it_is_walked(tmp_path: Path) -> None:
    import tracemalloc

    from gkdata.camera.files import MAX_YAML_NODES

    text = _laughs()
    assert len(text.encode()) < 400
    tracemalloc.start()
    try:
        for reader in (read_camera, read_extrinsics):
            with pytest.raises(CameraFileError) as exc:
                reader(write(tmp_path, "bomb.yaml", text))
            msg = str(exc.value)
            assert exc.value.kind == "too_complex" and len(msg) < 300, msg
            assert f"more than {MAX_YAML_NODES:,} nodes" in msg
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20 * 2**20  # the expanded document would be gigabytes
    # a document that contains itself, and one nested deeper than the parser recurses
    with pytest.raises(CameraFileError, match="contains it") as exc:
        read_camera(write(tmp_path, "self.yaml", "fx: &a [1, *a]\n"))
    assert exc.value.kind == "too_complex"
    with pytest.raises(CameraFileError, match="levels deep") as exc:
        read_camera(write(tmp_path, "deep.yaml", "[" * 50_000 + "]" * 50_000))
    from gknet.pick.gripper import GripperFileError, parse_gripper_text

    with pytest.raises(GripperFileError, match="levels deep"):
        parse_gripper_text("fx: " + "[" * 50_000 + "]" * 50_000, "g.yaml")
    # aliases a real file might use (one anchored list shared by K and the message's k) still read
    shared = MESSAGE_YAML.replace("K: [910.1", "K: &k [910.1").replace("---\n", "") + "k: *k\n"
    assert read_camera(write(tmp_path, "shared.yaml", shared)).fx == 910.1


def test_messages_show_bounded_excerpts(tmp_path: Path) -> None:
    from gknet.pick.gripper import GripperFileError, read_gripper

    long = "x" * 5_000
    cases = [
        (read_camera, f"fx: 500\nfy: 500\ncx: 1\ncy: 2\n? {long}\n: 3\n", CameraFileError),
        (read_camera, f"fx: {long}\nfy: 500\ncx: 1\ncy: 2\n", CameraFileError),
        (read_camera, f"? {long}\n: 1\n", CameraFileError),
        (read_extrinsics, f"T_base_camera: {long}\n", CameraFileError),
        (read_gripper, f"? {long}\n: 3\n", GripperFileError),
        (read_gripper, f"max_opening_px: {long}\n", GripperFileError),
    ]
    for reader, text, error in cases:
        with pytest.raises(error) as exc:
            reader(write(tmp_path, "long.yaml", text))
        assert len(str(exc.value)) < 400 and "xxx" in str(exc.value), str(exc.value)[:200]


K_ROWS = "[612.5, 0, 321.25, 0, 611.75, 238.5, 0, 0, 1]"


@pytest.mark.parametrize(
    "k, fragment",
    [
        # written transposed: cx, cy in the bottom row (used to read as cx = cy = 0, a pose 0.57 m off)
        ("[612.5, 0, 0, 0, 611.75, 0, 321.25, 238.5, 1]", "looks transposed"),
        ("[612.5, 0, 321.25, 0, 611.75, 238.5, 0, 0, 2]", "bottom row must be 0 0 1, got 0, 0, 2"),
        ("[612.5, 0.5, 321.25, 0, 611.75, 238.5, 0, 0, 1]", "skew 0.5 (row 1, column 2) is not supported"),
        ("[612.5, 0, 321.25, 3, 611.75, 238.5, 0, 0, 1]", "element below fx must be 0, got 3"),
        ("[612.5, 0, 321.25, 0, -611.75, 238.5, 0, 0, 1]", "fx and fy must be > 0"),
        # the principal point far outside the 640 x 480 image
        ("[612.5, 0, 1321.25, 0, 611.75, 238.5, 0, 0, 1]", "principal point cx = 1321.25 is outside"),
        ("[612.5, 0, 321.25, 0, 611.75, -100, 0, 0, 1]", "principal point cy = -100 is outside"),
    ],
)
def test_k_must_be_an_intrinsic_matrix(tmp_path: Path, k: str, fragment: str) -> None:
    p = write(tmp_path, "k.yaml", CALIBRATION_YAML.replace(K_ROWS, k))
    with pytest.raises(CameraFileError) as exc:
        read_camera(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: camera_matrix.data: ") and fragment in msg, msg


def test_principal_point_margin_and_tiny_skew(tmp_path: Path) -> None:
    from gkdata.camera.model import PRINCIPAL_POINT_MARGIN

    # 10 % of 640 outside the image spanning [-0.5, 639.5]: cx from -64.5 to 703.5 (hand: 0.1 * 640 = 64)
    assert PRINCIPAL_POINT_MARGIN == 0.10
    for cx, ok in ((-64.0, True), (703.0, True), (-65.0, False), (704.0, False)):
        text = CALIBRATION_YAML.replace(K_ROWS, f"[612.5, 0, {cx}, 0, 611.75, 238.5, 0, 0, 1]")
        if ok:
            assert read_camera(write(tmp_path, "c.yaml", text)).cx == cx
        else:
            with pytest.raises(CameraFileError, match="principal point cx"):
                read_camera(write(tmp_path, "c.yaml", text))
    # float noise in the skew (1e-7 fx) is no skew
    text = CALIBRATION_YAML.replace(K_ROWS, "[612.5, 6.1e-05, 321.25, 0, 611.75, 238.5, 0, 0, 1]")
    assert read_camera(write(tmp_path, "c.yaml", text)).fx == 612.5
    # P is checked the same way when it gives the intrinsics
    p_only = CALIBRATION_YAML.replace(K_ROWS, "[0, 0, 0, 0, 0, 0, 0, 0, 0]")
    bad_p = p_only.replace(
        "data: [600, 0, 320, 0, 0, 600, 240, 0, 0, 0, 1, 0]",
        "data: [600, 0, 0, 0, 0, 600, 0, 0, 320, 240, 1, 0]",
    )
    with pytest.raises(CameraFileError, match="projection_matrix.data: the bottom row must be 0 0 1 0"):
        read_camera(write(tmp_path, "p.yaml", bad_p))


def test_transposed_k_would_have_moved_the_pose(tmp_path: Path) -> None:
    """Why a transposed K must be refused: read as cx = cy = 0, a pixel's point moves by
    (cx z / fx, cy z / fy) (hand: 321.25 * 1.0 / 612.5 = 0.524 m, 238.5 / 611.75 = 0.390 m; 0.65 m)."""
    cam = read_camera(
        write(
            tmp_path,
            "k.yaml",
            CALIBRATION_YAML.replace("plumb_bob", "plumb_bob").replace(
                "[-0.12, 0.031, 0.0005, -0.0007, 0]", "[0, 0, 0, 0, 0]"
            ),
        )
    )
    right = cam.deproject([[100.0, 50.0]], [1.0])[0]
    wrong = Camera(612.5, 611.75, 0.0, 0.0).deproject([[100.0, 50.0]], [1.0])[0]
    assert np.allclose(wrong - right, [321.25 / 612.5, 238.5 / 611.75, 0.0])
    assert np.linalg.norm(wrong - right) > 0.5


@pytest.mark.parametrize(
    "model, coeffs",
    [
        ("rational_polynomial", "[0, 0, 0, 0, 0, 30, 300, 3000]"),  # the denominator: points go to infinity
        ("rational_polynomial", "[25, 120, 0, 0, 400, -30, -20, -10]"),
        ("plumb_bob", "[-5, 0, 0, 0, 0]"),  # barrel so strong that the image folds over
    ],
)
def test_distortion_that_cannot_be_inverted_is_refused(tmp_path: Path, model: str, coeffs: str) -> None:
    text = CALIBRATION_YAML.replace("plumb_bob", model).replace("[-0.12, 0.031, 0.0005, -0.0007, 0]", coeffs)
    with pytest.raises(CameraFileError) as exc:
        read_camera(write(tmp_path, "d.yaml", text))
    msg = str(exc.value)
    assert msg.startswith(f"{tmp_path / 'd.yaml'}: distortion_coefficients.data: the distortion "), msg
    assert "cannot be inverted over the 640x480 image" in msg and "limit 0.1 px" in msg, msg
    # the same camera without a size in the file is checked against the depth image (gknet pick / predict)
    from gknet.pick.pose import PoseSetup

    d = [float(x) for x in coeffs.strip("[]").split(",")]
    setup = PoseSetup(Camera(612.5, 611.75, 321.25, 238.5, dist=tuple(d), source="simple.json"))
    with pytest.raises(ValueError, match="cannot be inverted over the 640x480 image"):
        setup.check_image((480, 640), "depth.npy")


def test_accepted_distortion_round_trips_within_the_tolerance(tmp_path: Path) -> None:
    """Property: for every camera file accepted, undistort (deproject) then distort (project) returns
    the pixel within 0.1 px anywhere in the image, corners included."""
    rng = np.random.default_rng(25)
    for coeffs in ("[-0.12, 0.031, 0.0005, -0.0007, 0]", "[-0.4, 0.2, 0.001, 0.001, -0.05]"):
        cam = read_camera(
            write(tmp_path, "c.yaml", CALIBRATION_YAML.replace("[-0.12, 0.031, 0.0005, -0.0007, 0]", coeffs))
        )
        uv = np.concatenate(
            [rng.uniform([0, 0], [639, 479], size=(2000, 2)), [[0, 0], [639, 0], [0, 479], [639, 479]]]
        )
        assert np.abs(cam.project(cam.deproject(uv, np.ones(len(uv)))) - uv).max() < 0.1


def test_numbers_typed_as_text_by_yaml_are_read(tmp_path: Path) -> None:
    import yaml

    assert yaml.safe_load("[1e-5]") == ["1e-5"]  # why: YAML 1.1 wants a dot in a float
    text = CALIBRATION_YAML.replace("[-0.12, 0.031, 0.0005, -0.0007, 0]", "[1e-5, 0, 0, 0, 0]")
    assert read_camera(write(tmp_path, "c.yaml", text)).dist == (1e-5, 0.0, 0.0, 0.0, 0.0)
    simple = "fx: 5.8e2\nfy: '581'\ncx: 3.195E+2\ncy: 239.5\nwidth: '640'\nheight: 480\n"
    cam = read_camera(write(tmp_path, "s.yaml", simple))
    assert (cam.fx, cam.fy, cam.cx, cam.width) == (580.0, 581.0, 319.5, 640)
    ext = "translation: [1e-3, 0, 2E-1]\nrotation: [0, 0, 0, 1]\n"
    assert np.allclose(read_extrinsics(write(tmp_path, "t.yaml", ext))[:3, 3], [0.001, 0, 0.2])


def test_binned_or_roi_camera_info_and_non_unit_quaternions_are_refused(tmp_path: Path) -> None:
    """More of the same kind: intrinsics that describe another image than the depth's, and a
    quaternion typo that normalising would have turned into another rotation (hand: [0, 0, 7.071,
    0.7071] normalised is a turn of 2 atan(10) = 168.6 deg about z, not the 90 deg meant)."""
    binned = MESSAGE_YAML.replace("binning_x: 0", "binning_x: 2")
    with pytest.raises(CameraFileError, match="binning_x = 2: a binned image is not supported"):
        read_camera(write(tmp_path, "b.yaml", binned))
    roi = MESSAGE_YAML.replace(
        "roi: {x_offset: 0, y_offset: 0, height: 0, width: 0",
        "roi: {x_offset: 8, y_offset: 0, height: 240, width: 320",
    )
    with pytest.raises(CameraFileError, match="a region of interest is not supported"):
        read_camera(write(tmp_path, "r.yaml", roi))
    typo = "translation: [0, 0, 1]\nrotation: [0, 0, 7.071, 0.7071]\n"
    with pytest.raises(CameraFileError, match=r"not a unit quaternion \(\|q\| = 7.106"):
        read_extrinsics(write(tmp_path, "q.yaml", typo))
    # rounding in a file (4 decimals) is within tf2's tolerance
    t = read_extrinsics(
        write(tmp_path, "q2.yaml", "translation: [0, 0, 1]\nrotation: [0, 0, 0.7071, 0.7071]\n")
    )
    assert np.allclose(t[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-4)


def test_extrinsics_and_gripper_lengths_in_millimetres_are_refused(tmp_path: Path) -> None:
    """Units again: a translation of [500, -200, 1100] (mm) read as metres puts the camera 1.2 km
    from the base (hand: sqrt(500^2 + 200^2 + 1100^2) = 1224.7); a gripper opening of 85 (mm) as
    metres would take every grasp."""
    from gknet.pick.gripper import GripperFileError, read_gripper

    for text, field in (
        ("translation: [500, -200, 1100]\nrotation: [0, 0, 0, 1]\n", "translation"),
        ("[[1, 0, 0, 500], [0, 1, 0, -200], [0, 0, 1, 1100], [0, 0, 0, 1]]", "the matrix"),
    ):
        with pytest.raises(CameraFileError) as exc:
            read_extrinsics(write(tmp_path, "mm.yaml", text))
        msg = str(exc.value)
        assert f"{field}: the camera is 1225 m from the robot base" in msg and "millimetres" in msg, msg
    # 19.9 m away is still accepted (the bound is 20 m, stated)
    assert (
        read_extrinsics(write(tmp_path, "far.yaml", "translation: [0, 0, 19.9]\nrotation: [0, 0, 0, 1]\n"))[
            2, 3
        ]
        == 19.9
    )
    g = write(tmp_path, "g.yaml", "fx: 600\nfinger_width_m: 0.01\nmax_opening_m: 85\n")
    with pytest.raises(
        GripperFileError, match=r"g.yaml:3: max_opening_m = 85 m: more than 1 m is no gripper"
    ):
        read_gripper(g)
    assert read_gripper(write(tmp_path, "g2.yaml", "fx: 600\nmax_opening_m: 0.14\n")).max_opening == 0.14
