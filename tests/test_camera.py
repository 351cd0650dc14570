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
        ("fx: '500'\nfy: 500\ncx: 1\ncy: 2\n", "fx must be a finite number, got '500'"),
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
