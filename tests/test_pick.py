"""``gknet pick`` (cli/pick_cli.py) with --candidates on a constructed depth scene, its --gripper
parser, its errors and exit codes, the rerun recording, and the network path (slow)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from gkcli.pick_cli import pick
from gkdata.schemas import load_schema, validate
from gknet.pick.gripper import GRIPPER_KEYS, GripperFileError, parse_gripper_text, read_gripper


def write_scene(folder: Path) -> dict[str, Path]:
    """Depth: table at 1 m; object A (x 40..59, y 40..59, 5 cm); neighbour B (x 65..94, 8 cm).
    Candidates in `gknet predict --json` form: 0 hits B with a finger (network's favourite),
    1 the same grasp turned 90 deg (free), 2 on bare table, 3 too wide for the gripper."""
    d = np.full((120, 160), 1.0, np.float32)
    d[40:60, 40:60] = 0.95
    d[30:70, 65:95] = 0.92
    d[100:103, 5:8] = np.nan
    np.save(folder / "depth.npy", d)
    grasps = [
        [49.5, 49.5, 30, 10, 0.0],
        [49.5, 49.5, 30, 10, -math.pi / 2],
        [130, 100, 30, 10, 0.0],
        [49.5, 49.5, 150, 10, 0.0],
    ]
    pred = {
        "format": "gknet-prediction",
        "format_version": "1.0",
        "image": "rgb.png",
        "depth": "depth.npy",
        "checkpoint": "x.pt",
        "image_size": [160, 120],
        "grasps": grasps,
        "scores": [0.9, 0.5, 0.8, 0.7],
        "lm": [[0, 0]] * 4,
        "rm": [[0, 0]] * 4,
        "classes": [0] * 4,
        "input_size": 64,
        "height": 10.0,
        "orientation_filter": True,
        "seconds": 0.1,
    }
    (folder / "pred.json").write_text(json.dumps(pred))
    (folder / "list.json").write_text(json.dumps(grasps))
    (folder / "g.yaml").write_bytes(
        b"# a small gripper\r\nfinger_width_px: 6   # along the opening\r\n\r\n"
        b"finger_depth_px: 10\r\nmax_opening_px: 100\r\n"
    )
    return {
        "depth": folder / "depth.npy",
        "pred": folder / "pred.json",
        "list": folder / "list.json",
        "gripper": folder / "g.yaml",
    }


@pytest.fixture()
def files(tmp_path: Path) -> dict[str, Path]:
    return write_scene(tmp_path)


def run(args: list[str]) -> object:
    return CliRunner().invoke(pick, [str(a) for a in args])


def test_pick_with_predict_output_chooses_the_collision_free_grasp(files: dict[str, Path]) -> None:
    res = run(
        ["--candidates", files["pred"], "--depth", files["depth"], "--gripper", files["gripper"], "--json"]
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert validate(doc, load_schema("pick")) == []
    assert doc["chosen"]["index"] == 1 and doc["chosen"]["s_c"] == 1.0  # not the network's top-1 (index 0)
    by_index = {c["index"]: c for c in doc["candidates"]}
    assert by_index[0]["s_c"] == pytest.approx(0.5) and by_index[2]["s_o"] == 0.0
    assert by_index[3]["reason"] == "opening_exceeds_gripper" and doc["candidates"][-1]["index"] == 3
    assert doc["rejected"] == {"opening_exceeds_gripper": 1} and doc["valid"] == 3
    assert [c["rank"] for c in doc["candidates"]] == [1, 2, 3, 4]
    assert doc["support"]["kind"] == "plane" and doc["support"]["c"] == pytest.approx(
        1.0, abs=1e-6
    )  # 1 / (1 m)
    assert doc["support"]["model"] == "inverse_depth"
    lin = run(
        [
            "--candidates",
            files["pred"],
            "--depth",
            files["depth"],
            "--gripper",
            files["gripper"],
            "--support-model",
            "depth",
            "--json",
        ]
    )
    lin_doc = json.loads(lin.stdout)
    assert validate(lin_doc, load_schema("pick")) == [] and lin_doc["support"]["model"] == "depth"
    assert (
        lin_doc["support"]["c"] == pytest.approx(1.0, abs=1e-6) and lin_doc["chosen"]["index"] == 1
    )  # a level table: the same
    assert doc["gripper"] == {
        "finger_width": 6.0,
        "finger_depth": 10.0,
        "max_opening": 100.0,
        "fx": None,
        "unit": "px",
    }
    left = np.asarray(
        doc["chosen"]["fingers"]["left"]
    )  # vertical grasp: the left finger lies below (lm side)
    assert left[:, 1].min() == pytest.approx(64.5) and left[:, 1].max() == pytest.approx(70.5)
    assert by_index[1]["network_score"] == 0.5


def test_pick_with_a_bare_list_table_depth_top_and_text_output(files: dict[str, Path]) -> None:
    res = run(
        [
            "--candidates",
            files["list"],
            "--depth",
            files["depth"],
            "--table-depth",
            "1.0",
            "--top",
            "2",
            "--json",
        ]
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert validate(doc, load_schema("pick")) == []
    assert sorted(c["index"] for c in doc["candidates"]) == [0, 1]  # the file's first two
    assert doc["support"] == {"kind": "table", "depth": 1.0} and doc["candidates"][0]["network_score"] is None
    # default gripper: finger depth = each grasp's h, 10 px fingers
    assert doc["gripper"]["finger_depth"] is None and doc["chosen"]["fingers"]["finger_depth_px"] == 10.0
    txt = run(["--candidates", files["pred"], "--depth", files["depth"], "--gripper", files["gripper"]])
    assert txt.exit_code == 0, txt.output
    flat = " ".join(txt.stdout.split())
    assert "chosen: #1 at (49.5, 49.5), w 30.0 px, theta -90.0 deg" in flat and "s_c 1.000" in flat
    assert "4 candidates, 3 valid" in flat


def test_pick_save_writes_a_recording_with_the_layout(files: dict[str, Path], tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    rrd = tmp_path / "pick.rrd"
    res = run(
        [
            "--candidates",
            files["pred"],
            "--depth",
            files["depth"],
            "--gripper",
            files["gripper"],
            "--save",
            rrd,
            "--json",
        ]
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["recording"] == str(rrd)
    paths = {str(c.entity_path) for c in RrdReader(str(rrd)).stream()}
    nowhere = run(
        ["--candidates", files["pred"], "--depth", files["depth"], "--save", tmp_path / "no" / "p.rrd"]
    )
    assert nowhere.exit_code == 3 and "does not exist" in nowhere.stderr
    for p in (
        "/pick/depth",
        "/pick/support",
        "/pick/candidates",
        "/pick/candidates/centres",
        "/pick/chosen",
        "/pick/chosen/fingers",
        "/pick/chosen/interior",
        "/pick/chosen/regions",
        "/pick/scores/s_c",
        "/pick/scores/s_o",
        "/pick/scores/s_h",
        "/pick/scores/s_g",
        "/pick/info",
    ):
        assert p in paths, (p, sorted(paths))


@pytest.mark.parametrize(
    "text, line, fragment",
    [
        (
            "finger_width_px: 6\n  max_opening_px: 90\n",
            2,
            "not valid YAML (mapping values are not allowed here)",
        ),
        ("finger_width_px: 6\nmax_opening_px: '90'\n", 2, "must be a plain number, got \"'90'\""),
        ("finger_width_px: 6\r\nfinger_width_px: 7\r\n", 2, "given twice (first on line 1)"),
        ("# c\ngrip_force: 20\n", 2, "unknown key 'grip_force'"),
        ("max_opening_px: -5\n", 1, "finite number > 0, got '-5'"),
        ("max_opening_px: .inf\n", 1, "plain number, got '.inf'"),
        ("fingers:\n", 1, "fingers"),
        ("max_opening_px:\n", 1, "has no value"),
        ("- 1\n", 1, "expected 'key: number', got '- 1'"),
        ("max_opening_px: yes\n", 1, "plain number, got 'yes'"),
        ("a: 1\n---\nb: 2\n", 2, "not valid YAML"),
        ("max_opening_px: [1, 2]\n", 1, "plain number, got '[1, 2]'"),
    ],
)
def test_gripper_parser_refuses_what_is_not_flat_key_number(text: str, line: int, fragment: str) -> None:
    with pytest.raises(GripperFileError) as exc:
        parse_gripper_text(text, "g.yaml")
    assert str(exc.value).startswith(f"g.yaml:{line}: ") and fragment in str(exc.value)


def test_gripper_files_are_yaml() -> None:
    """What YAML allows and a gripper can mean is read: document markers, flow style, comments, CRLF."""
    assert parse_gripper_text("---\nmax_opening_px: 90\n...\n", "g.yaml") == {"max_opening_px": (90.0, 2)}
    assert parse_gripper_text("{finger_width_px: 6, max_opening_px: 1e2}", "g.yaml") == {
        "finger_width_px": (6.0, 1),
        "max_opening_px": (100.0, 1),
    }
    assert parse_gripper_text("# only a comment\r\n", "g.yaml") == {}


def test_gripper_files_units_and_cli_exit_code(tmp_path: Path, files: dict[str, Path]) -> None:
    p = tmp_path / "m.yaml"
    p.write_bytes(
        b"\xef\xbb\xbf# metres\r\nfx: 580\r\nfinger_width_m: 0.012 # 12 mm\r\nmax_opening_m: 0.085\r\n"
    )
    g = read_gripper(p)
    assert (g.finger_width, g.finger_depth, g.max_opening, g.fx, g.unit) == (0.012, None, 0.085, 580.0, "m")
    p.write_text("fx: 600\n")
    assert read_gripper(p).max_opening == 0.085 and read_gripper(p).finger_width == 0.01  # metre defaults
    g = read_gripper(files["gripper"])
    assert (g.finger_width, g.finger_depth, g.max_opening, g.fx) == (6.0, 10.0, 100.0, None)
    for text, fragment in (
        (
            "finger_width_px: 5\nmax_opening_m: 0.08\nfx: 500\n",
            ":2: max_opening_m mixes units with finger_width_px",
        ),
        ("finger_width_m: 0.01\n", ":1: finger_width_m is in metres; fx"),
        ("finger_width_px: 5\nfx: 500\n", ":2: fx = 500 is only used with lengths in metres"),
    ):
        p.write_text(text)
        with pytest.raises(GripperFileError, match="m.yaml" + fragment.replace("(", r"\(")):
            read_gripper(p)
    p.write_bytes(b"finger_width_px: 5\nmax_opening_px: 1e2\nfinger_depth_px: x\n")
    res = run(["--candidates", files["pred"], "--depth", files["depth"], "--gripper", p])
    assert res.exit_code == 2 and f"{p}:3: finger_depth_px must be a plain number, got 'x'" in res.stderr
    p.write_bytes(b"\xff\xfe")
    res = run(["--candidates", files["pred"], "--depth", files["depth"], "--gripper", p])
    assert res.exit_code == 2 and "not UTF-8" in res.stderr


@pytest.mark.parametrize(
    "content, fragment",
    [
        ("{not json", "not JSON (Expecting property name enclosed in double quotes at line 1 column 2)"),
        (
            "[[1, 2, 3, 4, 5], [1, 2, 3, 4]]",
            "grasps[1]: expected 5 finite numbers [cx, cy, w, h, theta], got [1, 2, 3, 4]",
        ),
        (
            '{"grasps": [[1, 2, 3, 4, 5]], "scores": [0.1, 0.2]}',
            "'scores' must be a list of one number per grasp (1), got 2",
        ),
        (
            '{"grasps": [[1, 2, 3, 4, 5]], "image_size": [640, 480]}',
            "image_size [640, 480] differs from the depth image's [160, 120]",
        ),
        ('{"grasps": [[1, 2, 3, 4, 5]], "format_version": "2.0"}', "format_version '2.0' is newer"),
        ('{"rects": []}', "an object needs a 'grasps' list"),
        ("[[1, 2, 0, 4, 5]]", "grasps[0]: need w > 0"),
        ('{"grasps": [[1, 2, 3, 4, 5]], "scores": [null]}', "scores[0]: expected a finite number, got null"),
        ('"grasps"', "expected a list of grasps or an object"),
    ],
)
def test_unusable_candidates_exit_3_naming_file_and_value(
    tmp_path: Path, files: dict[str, Path], content: str, fragment: str
) -> None:
    c = tmp_path / "bad.json"
    c.write_text(content)
    res = run(["--candidates", c, "--depth", files["depth"]])
    assert res.exit_code == 3, res.output
    assert f"gknet: error: {c}: " in res.stderr and fragment in res.stderr, res.stderr


def test_usage_and_input_errors(tmp_path: Path, files: dict[str, Path]) -> None:
    assert run(["--depth", files["depth"]]).exit_code == 2
    both = run(["--candidates", files["pred"], "--checkpoint", files["pred"], "--depth", files["depth"]])
    assert both.exit_code == 2 and "either --checkpoint" in both.stderr
    no_rgb = run(["--checkpoint", files["pred"], "--depth", files["depth"]])
    assert no_rgb.exit_code == 2 and "needs --rgb" in no_rgb.stderr
    w = run(["--candidates", files["pred"], "--depth", files["depth"], "--weights", "1,1"])
    assert w.exit_code == 2 and "'1,1'" in w.stderr
    nan = tmp_path / "nan.npy"
    np.save(nan, np.full((120, 160), np.nan, np.float32))
    res = run(["--candidates", files["list"], "--depth", nan])
    assert res.exit_code == 3 and f"{nan}: fit_support_plane: 0 valid depth pixels" in res.stderr
    bad = tmp_path / "depth.png"
    bad.write_text("not an image")
    res = run(["--candidates", files["list"], "--depth", bad])
    assert res.exit_code == 3 and f"{bad}: not a readable depth image" in res.stderr
    # no valid candidate: exit 0, chosen null, a warning
    wide = tmp_path / "wide.json"
    wide.write_text("[[49.5, 49.5, 150, 10, 0]]")
    res = run(["--candidates", wide, "--depth", files["depth"], "--gripper", files["gripper"]])
    assert res.exit_code == 0 and "no valid candidate" in res.stderr
    res = run(["--candidates", wide, "--depth", files["depth"], "--gripper", files["gripper"], "--json"])
    doc = json.loads(res.stdout)
    assert doc["chosen"] is None and doc["valid"] == 0 and validate(doc, load_schema("pick")) == []


def test_help_explains_every_option_and_the_gripper_keys() -> None:
    res = run(["--help"])
    assert res.exit_code == 0
    flat = " ".join(res.output.split())
    for opt in (
        "--checkpoint",
        "--candidates",
        "--rgb",
        "--depth",
        "--table-depth",
        "--support-model",
        "--gripper",
        "--weights",
        "--top",
        "--device",
        "--show",
        "--save",
        "--json",
    ):
        assert opt in flat
    assert "default: 100" in flat and "default: 1,1,1" in flat and "Exit codes" in flat
    assert all(k in flat for k in GRIPPER_KEYS)


def test_candidates_schema_accepts_both_forms_and_predict_output(files: dict[str, Path]) -> None:
    schema = load_schema("candidates")
    assert validate(json.loads(files["pred"].read_text()), schema) == []
    assert validate(json.loads(files["list"].read_text()), schema) == []
    assert validate({"grasps": [[1, 2, 3, 4, 5]], "scores": [0.3]}, schema) == []
    assert validate([[1, 2, 3, 4]], schema) != []
    assert validate({"scores": []}, schema) != []


@pytest.mark.slow
def test_pick_runs_a_checkpoint(tmp_path: Path) -> None:
    import cv2

    from gkdata.ingest import IngestOptions, ingest
    from gkdata.synth import SynthOptions, synth_dataset
    from gknet.training import TrainConfig, train

    synth_dataset(SynthOptions("jacquard", 2, str(tmp_path / "src"), seed=2, size=96, views=2))
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "j.h5")))
    train(
        TrainConfig(
            store=str(tmp_path / "j.h5"),
            out=str(tmp_path / "run"),
            arch="dla34-tiny",
            input_size=64,
            epochs=1,
            batch_size=2,
            train_split="all",
            val_split="all",
        ),
        stop_after_steps=1,
        progress=False,
        say=lambda m: None,
    )
    key = next((tmp_path / "src").glob("*/*_RGB.png"))
    rgb_path = tmp_path / "rgb.png"
    cv2.imwrite(str(rgb_path), cv2.imread(str(key)))
    depth = cv2.imread(str(key).replace("_RGB.png", "_perfect_depth.tiff"), cv2.IMREAD_UNCHANGED)
    np.save(tmp_path / "d.npy", depth.astype(np.float32))
    res = run(
        [
            "--checkpoint",
            tmp_path / "run" / "last.pt",
            "--rgb",
            rgb_path,
            "--depth",
            tmp_path / "d.npy",
            "--top",
            "7",
            "--device",
            "cpu",
            "--json",
        ]
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert validate(doc, load_schema("pick")) == []
    assert doc["source"]["checkpoint"].endswith("last.pt") and doc["rgb"] == str(rgb_path)
    assert len(doc["candidates"]) <= 7 and all(c["network_score"] is not None for c in doc["candidates"])
    assert (doc["chosen"] is None) == (doc["valid"] == 0)
    from gkdata.synth import jacquard_depth
    from gknet.pick.support import SupportPlane

    sup = doc["support"]
    assert sup["kind"] == "plane" and sup["inlier_share"] > 0.8
    assert sup["model"] == "inverse_depth" and doc["format_version"] == "1.3"  # 1.2: poses with a camera
    plane = SupportPlane(sup["a"], sup["b"], sup["c"], model=sup["model"]).depth_map(depth.shape)
    table = jacquard_depth(np.zeros(depth.shape, np.float32))  # the synthetic table, tilted as the real one
    # exact up to the depth noise (a plane in depth was off by up to 2.3 mm); nearer at the bottom: 1/d grows
    assert np.abs(plane - table).max() < 2e-4 and sup["b"] > 0
    mismatch = tmp_path / "small.npy"
    np.save(mismatch, np.ones((10, 10), np.float32))
    res = run(["--checkpoint", tmp_path / "run" / "last.pt", "--rgb", rgb_path, "--depth", mismatch])
    assert res.exit_code == 3 and "depth is 10x10" in res.stderr


def _bench_binpick():  # type: ignore[no-untyped-def]
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_binpick.py"
    spec = importlib.util.spec_from_file_location("bench_binpick", path)
    mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def test_bench_binpick_rgb_follows_the_depth_z_order_and_tiles_cover() -> None:
    b = _bench_binpick()
    rng = np.random.default_rng([0, 10, 3])
    sc = b.make_bin_scene(10, rng)
    rgb = b.render_rgb(sc, np.random.default_rng(1))
    labels = sc["labels"]
    assert rgb.shape == labels.shape + (3,) and rgb.dtype == np.uint8
    # every visible object pixel has its own object's hue: pixels of one label share a colour direction
    for k in np.unique(labels[labels > 0]):
        px = rgb[labels == k].astype(float)
        d = px / np.maximum(np.linalg.norm(px, axis=1, keepdims=True), 1e-9)
        assert np.median(np.linalg.norm(d - np.median(d, 0), axis=1)) < 0.1
    # an object stacked on another is visible where it lies over it (the label map is the z-order)
    for k, X, Y, base in sc["objects"]:
        if base > 0:
            assert (labels[Y, X] == k).mean() > 0.5
    for tiles in (1, 2, 3):
        cover = np.zeros((b.SIZE, b.SIZE), bool)
        tile = b.SIZE if tiles == 1 else 200
        for ox, oy in b.tile_origins(b.SIZE, tiles, tile):
            cover[oy : oy + tile, ox : ox + tile] = True
        assert cover.all()


def write_camera(folder: Path, fx: float = 200.0) -> Path:
    p = folder / "camera.yaml"  # a ROS calibration file, as camera_calibration writes it
    p.write_text(
        "image_width: 160\nimage_height: 120\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
        f"  data: [{fx}, 0, 79.5, 0, {fx}, 59.5, 0, 0, 1]\ndistortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0, 0, 0, 0, 0]\n"
    )
    return p


def test_pick_with_a_camera_adds_poses_to_valid_candidates(files: dict[str, Path], tmp_path: Path) -> None:
    cam = write_camera(tmp_path)
    res = run(["--candidates", files["pred"], "--depth", files["depth"], "--camera", cam, "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert validate(doc, load_schema("pick")) == [] and doc["format_version"] == "1.3"
    assert doc["pose_setup"]["approach"] == "camera" and doc["pose_setup"]["camera"]["fx"] == 200.0
    for row in doc["candidates"]:
        assert (row["pose"] is not None) == row["valid"]
    chosen = doc["chosen"]
    pose = chosen["pose"]
    assert pose == next(r["pose"] for r in doc["candidates"] if r["rank"] == 1) and pose["frame"] == "camera"
    # the chosen grasp (index 1) stands on A's top at 0.95 m: level, so the pinhole formula holds
    g = chosen["grasp"]
    assert chosen["index"] == 1
    assert pose["position"] == pytest.approx(
        [(g[0] - 79.5) * 0.95 / 200, (g[1] - 59.5) * 0.95 / 200, 0.95], abs=1e-6
    )
    assert pose["opening_m"] == pytest.approx(g[2] * 0.95 / 200, rel=1e-6)
    rot = np.array(pose["rotation"])
    assert np.allclose(rot[:, 2], [0, 0, 1]) and np.allclose(
        rot[:, 0], [math.cos(g[4]), math.sin(g[4]), 0], atol=1e-6
    )


def test_pick_with_camera_takes_metre_gripper_without_fx_and_extrinsics(
    files: dict[str, Path], tmp_path: Path
) -> None:
    cam = write_camera(tmp_path)
    grip = tmp_path / "m.yaml"
    grip.write_text("finger_width_m: 0.01\nmax_opening_m: 0.1\n")
    ext = tmp_path / "ext.json"
    ext.write_text(
        json.dumps({"translation": [0.1, 0.2, 1.0], "rotation": [1, 0, 0, 0]})
    )  # half turn about x
    res = run(
        ["--candidates", files["pred"], "--depth", files["depth"], "--camera", cam, "--gripper", grip]
        + ["--extrinsics", ext, "--approach", "table", "--json"]
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert validate(doc, load_schema("pick")) == []
    assert doc["gripper"]["fx"] == 200.0 and doc["gripper"]["unit"] == "m"
    # 0.1 m at 0.95 m under fx 200 is 21 px: every 30 px candidate is too wide
    assert doc["rejected"].get("opening_exceeds_gripper") == 4 and doc["chosen"] is None
    big = tmp_path / "big.yaml"
    big.write_text("max_opening_m: 0.2\n")
    res = run(
        ["--candidates", files["pred"], "--depth", files["depth"], "--camera", cam, "--gripper", big]
        + ["--extrinsics", ext, "--approach", "table", "--json"]
    )
    doc = json.loads(res.stdout)
    pose = doc["chosen"]["pose"]
    assert pose["frame"] == "base" and doc["pose_setup"]["extrinsics"] == str(ext)
    # the table faces the camera: approach = camera z, which the half turn about x maps to -z
    assert np.allclose(np.array(pose["rotation"])[:, 2], [0, 0, -1], atol=1e-6)
    assert pose["position"][2] == pytest.approx(1.0 - 0.95, abs=1e-6)


def test_pick_camera_errors(files: dict[str, Path], tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("fx: 200\nfy: 200\ncx: 80\n")
    res = run(["--candidates", files["pred"], "--depth", files["depth"], "--camera", bad])
    assert res.exit_code == 2 and f"{bad}: cy is missing" in res.output
    small = write_camera(tmp_path)
    small.write_text(small.read_text().replace("image_width: 160", "image_width: 640"))
    res = run(["--candidates", files["pred"], "--depth", files["depth"], "--camera", small])
    assert res.exit_code == 3 and "the camera" in res.output and "640x120" in res.output
    res = run(["--candidates", files["pred"], "--depth", files["depth"], "--extrinsics", bad])
    assert res.exit_code == 2 and "--extrinsics needs --camera" in res.output
    grip = tmp_path / "m.yaml"
    grip.write_text("finger_width_m: 0.01\n")
    res = run(["--candidates", files["pred"], "--depth", files["depth"], "--gripper", grip])
    assert res.exit_code == 2 and "or a camera file (--camera)" in res.output


def test_pick_recording_with_a_camera_has_the_3d_scene(files: dict[str, Path], tmp_path: Path) -> None:
    import rerun as rr

    rrd = tmp_path / "p.rrd"
    cam = write_camera(tmp_path)
    res = run(
        ["--candidates", files["pred"], "--depth", files["depth"], "--camera", cam, "--save", rrd, "--json"]
    )
    assert res.exit_code == 0, res.output
    ents = {c.entity_path for c in rr.chunk.RrdReader(rrd).stream()}
    assert {"/pick/scene/points", "/pick/scene/gripper", "/pick/scene/gripper/axes", "/pick/chosen"} <= ents
