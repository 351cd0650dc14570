"""gknet export (gknet.deploy): the file holds network + decoder, equals gknet.decode.decode on the
in-package model's outputs, carries its preprocessing, and runs in a fresh interpreter where
importing gkdata or gknet fails: examples/deploy_loop.py there gives the grasps (and, on a level
scene, the poses) of `gknet predict`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from gkcli.gknet_cli import cli
from gkdata.schemas import load_schema, validate
from gknet.checkpoint import save_checkpoint
from gknet.decode import decode
from gknet.deploy import DeployedGKNet, export_model, load_deployed
from gknet.models import build_model
from gknet.predict import _transform, decode_params, load_model

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "deploy_loop.py"

#: installed first in the child interpreter: any import of our packages fails
BLOCKER = """
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("gkdata", "gknet", "gkcli"):
            raise ImportError(f"{name} is blocked: the deployed model must run without it")
sys.meta_path.insert(0, _Block())
"""


def tiny_checkpoint(path: Path, size: int = 64, preprocess: dict | None = None) -> Path:
    """A dla34-tiny with random weights whose heads are biased so that the decoder finds grasps."""
    torch.manual_seed(0)
    model = build_model("dla34-tiny", 36)
    sd = model.state_dict()
    sd["heads.ct.2.bias"].fill_(3.0)  # centre everywhere
    for k in ("lm", "rm"):  # one class (18: theta 0) stands out; equal embeddings
        sd[f"heads.{k}.2.bias"].fill_(-4.0)
        sd[f"heads.{k}.2.bias"][18] = 1.0
        sd[f"heads.{k}_tag.2.weight"].zero_()
    save_checkpoint(
        path,
        {
            "model": sd,
            "arch": {"arch": "dla34-tiny", "num_classes": 36},
            "normalization": {"mean": [0.45, 0.42, 0.5], "std": [0.27, 0.26, 0.3]},
            "input_size": size,
            "num_classes": 36,
            "height": 18.5,
            "preset": "ajd",
            **({"preprocess": preprocess} if preprocess else {}),
        },
    )
    return path


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 200 x 160 RGB image (3x the input: the letterbox takes its INTER_AREA path) and a level
    scene: a table at 0.70 m, a box top at 0.65 m (a step, no visible walls), a few invalid
    pixels; a pinhole camera."""
    root = tmp_path_factory.mktemp("deploy")
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (160, 200, 3), dtype=np.uint8)
    rgb[50:115, 65:150] = (200, 60, 40)
    cv2.imwrite(str(root / "rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    depth = np.full((160, 200), 0.70, np.float32)
    depth[50:115, 65:150] = 0.65
    depth[0:3, 0:5] = np.nan
    np.save(root / "depth.npy", depth)
    (root / "camera.json").write_text(json.dumps({"fx": 250.0, "fy": 250.0, "cx": 99.5, "cy": 79.5}))
    ck = tiny_checkpoint(root / "tiny.pt")
    return {
        "root": root,
        "rgb": root / "rgb.png",
        "depth": root / "depth.npy",
        "camera": root / "camera.json",
        "ck": ck,
    }


@pytest.fixture(scope="module")
def exported(scene: dict[str, Path]) -> Path:
    out = scene["root"] / "tiny.ts"
    res = CliRunner().invoke(cli, ["export", "--checkpoint", str(scene["ck"]), "-o", str(out), "--json"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert rep["method"] == "torchscript" and rep["max_abs_diff"] <= 1e-4 and rep["input_size"] == 64
    return out


def test_exported_model_equals_decode_on_the_model_outputs(scene: dict[str, Path], exported: Path) -> None:
    deployed, meta = load_deployed(exported)
    assert validate(meta, load_schema("deployed-model")) == []
    model, ck = load_model(scene["ck"])
    params = decode_params(ck, True)
    gen = torch.Generator().manual_seed(5)
    for batch in (1, 2):
        x = torch.randn(batch, 3, 64, 64, generator=gen)
        with torch.no_grad():
            ref = decode(model(x), params, h=ck["height"])
            grasps, scores = deployed(x)
        assert grasps.shape == (batch, 100, 5) and scores.shape == (batch, 100)
        assert torch.equal(torch.isnan(scores), ~ref.valid)
        assert ref.valid.any()
        assert torch.allclose(torch.nan_to_num(grasps), torch.nan_to_num(ref.grasps), atol=1e-5)
        assert torch.allclose(torch.nan_to_num(scores), torch.nan_to_num(ref.scores), atol=1e-6)
    # the metadata is the checkpoint's preprocessing
    tf = _transform(ck)
    assert meta["input_size"] == tf.input_size and meta["mean"] == ck["normalization"]["mean"]
    assert meta["height"] == 18.5 and meta["decode"]["num_classes"] == 36 and meta["channels"] == "RGD"


#: an imported release checkpoint's input (gknet import-official): DGR, plain bilinear letterbox
#: with a zero border, a fixed depth range
RELEASE_PREPROCESS = {
    "channels": "DGR",
    "antialias": False,
    "depth_border": 0,
    "depth": {"fixed_range": [0.5, 1.0]},
}


@pytest.mark.parametrize("preprocess", [None, RELEASE_PREPROCESS], ids=["gknet", "release"])
def test_example_loop_without_gkdata_and_gknet_matches_gknet_predict(
    scene: dict[str, Path], exported: Path, preprocess: dict | None, tmp_path: Path
) -> None:
    if preprocess is not None:
        ck = tiny_checkpoint(tmp_path / "release.pt", preprocess=preprocess)
        exported = tmp_path / "release.ts"
        export_model(ck, exported)
        scene = {**scene, "ck": ck}
    code = BLOCKER + (
        "import runpy, sys\n"
        "try:\n    import gknet\nexcept ImportError:\n    pass\nelse:\n    raise SystemExit('blocker failed')\n"
        f"sys.argv = [{str(EXAMPLE)!r}] + sys.argv[1:]\n"
        f"runpy.run_path({str(EXAMPLE)!r}, run_name='__main__')\n"
    )
    args = [str(exported), str(scene["camera"]), str(scene["rgb"]), str(scene["depth"])]
    res = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=scene["root"], timeout=300
    )
    assert res.returncode == 0, res.stderr[-3000:]
    loop = json.loads(res.stdout.strip().splitlines()[-1])
    pred = CliRunner().invoke(
        cli,
        [
            "predict",
            "--checkpoint",
            str(scene["ck"]),
            str(scene["rgb"]),
            "--depth",
            str(scene["depth"]),
            "--camera",
            str(scene["camera"]),
            "--top",
            "100",
            "--device",
            "cpu",
            "--json",
        ],
    )
    assert pred.exit_code == 0, pred.output
    doc = json.loads(pred.stdout)
    assert validate(doc, load_schema("prediction")) == []
    assert len(doc["grasps"]) == len(loop["grasps"]) > 3
    assert np.allclose(loop["grasps"], doc["grasps"], atol=1e-3)
    assert np.allclose(loop["scores"], doc["scores"], atol=1e-5)
    # on a level scene the example's simple pose rule is the library's
    assert sum(p is not None for p in doc["poses"]) >= 3
    for mine, theirs in zip(loop["poses"], doc["poses"]):
        assert (mine is None) == (theirs is None)
        if mine is not None:
            assert np.allclose(mine["position"], theirs["position"], atol=1e-4)
            assert np.allclose(mine["rotation"], theirs["rotation"], atol=1e-4)
            assert abs(mine["opening_m"] - theirs["opening_m"]) < 1e-4


def test_export_refuses_bad_options_and_inputs(scene: dict[str, Path], tmp_path: Path) -> None:
    res = CliRunner().invoke(
        cli, ["export", "--checkpoint", str(scene["ck"]), "-o", str(tmp_path / "m"), "--input-size", "50"]
    )
    assert res.exit_code == 2 and "multiple of 32" in res.output
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"junk")
    res = CliRunner().invoke(cli, ["export", "--checkpoint", str(bad), "-o", str(tmp_path / "m")])
    assert res.exit_code == 3 and str(bad) in res.output and not (tmp_path / "m").exists()
    res = CliRunner().invoke(cli, ["export", "--checkpoint", str(scene["ck"]), "-o", str(scene["ck"])])
    assert res.exit_code == 2


def test_export_at_another_input_size(scene: dict[str, Path], tmp_path: Path) -> None:
    rep = export_model(scene["ck"], tmp_path / "m96.ts", input_size=96)
    deployed, meta = load_deployed(tmp_path / "m96.ts")
    assert meta["input_size"] == 96 == rep["input_size"]
    model, ck = load_model(scene["ck"])
    x = torch.randn(1, 3, 96, 96, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ref = DeployedGKNet(model, decode_params(ck, True), 18.5 * 96 / 64)(x)  # the jaw size at 96 px
        assert meta["height"] == pytest.approx(18.5 * 1.5)
        got = deployed(x)
    assert all(torch.allclose(torch.nan_to_num(a), torch.nan_to_num(b), atol=1e-5) for a, b in zip(ref, got))


@pytest.mark.slow
def test_torch_export_format_loads_and_matches(scene: dict[str, Path], tmp_path: Path) -> None:
    rep = export_model(scene["ck"], tmp_path / "m.pt2", method="export")
    assert rep["method"] == "export" and rep["max_abs_diff"] <= 1e-4
    code = BLOCKER + (
        "import json, torch\n"
        "extra = {'gknet.json': ''}\n"
        f"m = torch.export.load({str(tmp_path / 'm.pt2')!r}, extra_files=extra).module()\n"
        "torch.manual_seed(0)\n"
        "g, s = m(torch.randn(2, 3, 64, 64))\n"
        "print(json.dumps({'shape': list(g.shape), 'valid': int(torch.isfinite(s).sum()), 'meta': json.loads(extra['gknet.json'])['method']}))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["shape"] == [2, 100, 5] and out["meta"] == "export"


def test_predict_with_camera_saves_the_3d_scene_and_refuses_without_depth(
    scene: dict[str, Path], tmp_path: Path
) -> None:
    import rerun as rr

    rrd = tmp_path / "p.rrd"
    base = ["predict", "--checkpoint", str(scene["ck"]), str(scene["rgb"]), "--device", "cpu"]
    res = CliRunner().invoke(cli, base + ["--camera", str(scene["camera"])])
    assert res.exit_code == 2 and "--camera needs --depth" in res.output
    bad = tmp_path / "cam.json"
    bad.write_text('{"fx": 100, "fy": 100, "cx": 50, "cy": 40, "dist": [0.1]}')
    res = CliRunner().invoke(cli, base + ["--depth", str(scene["depth"]), "--camera", str(bad)])
    assert res.exit_code == 2 and f"{bad}: dist must be a list of 4 or 5 or 8 numbers" in res.output
    res = CliRunner().invoke(
        cli,
        base
        + [
            "--depth",
            str(scene["depth"]),
            "--camera",
            str(scene["camera"]),
            "--approach",
            "table",
            "--top",
            "100",
            "--save",
            str(rrd),
        ],
    )
    assert res.exit_code == 0, res.output
    ents = {c.entity_path for c in rr.chunk.RrdReader(rrd).stream()}
    assert {"/predict/rgb", "/predict/grasps", "/predict/scene/points", "/predict/scene/gripper"} <= ents


def _batch_against_single_images(deployed, x: torch.Tensor) -> None:
    """A batch called inside and outside torch.no_grad() equals its images run one at a time."""
    with torch.no_grad():
        singles = [deployed(x[i : i + 1]) for i in range(len(x))]
        quiet = deployed(x)
    loud = deployed(x)  # as a user calls it, without no_grad
    for grasps, scores in (quiet, loud):
        assert not grasps.requires_grad and grasps.shape == (len(x), 100, 5)
        for i, (g1, s1) in enumerate(singles):
            assert torch.equal(torch.isnan(scores[i]), torch.isnan(s1[0]))
            assert torch.allclose(torch.nan_to_num(grasps[i]), torch.nan_to_num(g1[0]), atol=1e-4)
            assert torch.allclose(torch.nan_to_num(scores[i]), torch.nan_to_num(s1[0]), atol=1e-6)
    assert all(torch.isfinite(s1[0]).sum() >= 3 for _, s1 in singles)  # grasps to compare


def test_exported_model_takes_a_batch_of_4_with_and_without_no_grad(exported: Path) -> None:
    deployed, meta = load_deployed(exported)
    assert meta["max_batch"] == 32
    _batch_against_single_images(
        deployed, torch.randn(4, 3, 64, 64, generator=torch.Generator().manual_seed(8))
    )


@pytest.mark.slow
def test_dla34_with_deformable_convolutions_exports_for_any_batch(tmp_path: Path) -> None:
    """dla34's 16 deformable convolutions compute each image of a batch on its own: the file traced
    at batch 1 takes up to 32 images, a batch of 4 equals four batch-1 runs (and the in-package
    model), inside and outside torch.no_grad()."""
    torch.manual_seed(0)
    model = build_model("dla34", 36)
    sd = model.state_dict()
    for name, tensor in sd.items():  # heads biased as in tiny_checkpoint, so that grasps decode
        if name.endswith("ct.2.bias"):
            tensor.fill_(3.0)
        elif name.endswith(("lm.2.bias", "rm.2.bias")):
            tensor.fill_(-4.0)
            tensor[18] = 1.0
        elif name.endswith(("lm_tag.2.weight", "rm_tag.2.weight")):
            tensor.zero_()
        elif "conv_offset_mask" in name:  # non-zero offsets: the samples move off the grid
            tensor.copy_(torch.randn_like(tensor) * 0.05)
    ck = tmp_path / "dla34.pt"
    save_checkpoint(
        ck,
        {
            "model": sd,
            "arch": {"arch": "dla34", "num_classes": 36},
            "normalization": {"mean": [0.5] * 3, "std": [0.25] * 3},
            "input_size": 64,
            "num_classes": 36,
            "height": 20.0,
            "preset": "ajd",
        },
    )
    rep = export_model(ck, tmp_path / "dla34.ts")
    assert rep["metadata"]["max_batch"] == 32 and rep["max_abs_diff"] <= 1e-4
    deployed, _ = load_deployed(tmp_path / "dla34.ts")
    x = torch.randn(4, 3, 64, 64, generator=torch.Generator().manual_seed(9))
    _batch_against_single_images(deployed, x)
    model, ck_dict = load_model(ck)
    with torch.no_grad():
        ref = decode(model(x), decode_params(ck_dict, True), h=20.0)
        _, scores = deployed(x)
    assert torch.equal(torch.isnan(scores), ~ref.valid)
    assert torch.allclose(torch.nan_to_num(scores), torch.nan_to_num(ref.scores), atol=1e-5)
