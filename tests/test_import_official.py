"""gknet import-official: the release's checkpoints as gknet checkpoints (gknet/models/release_import.py).

The architectures are full size; each test builds at most one (AlexNet, the smallest release
network), and forwards run at 64-256 px."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from gkcli.gknet_cli import cli
from gknet.checkpoint import load_checkpoint
from gknet.decode import PRESETS, decode
from gknet.models import build_model
from gknet.models.release_import import (
    RELEASE_DATASETS,
    ReleaseImportError,
    convert_release_state_dict,
    release_angle,
    release_channel,
    release_class,
)


@pytest.fixture(scope="module")
def alexnet_state() -> dict[str, torch.Tensor]:
    """A release-layout AlexNet (Cornell, 18 classes) with random weights and non-trivial BN buffers."""
    torch.manual_seed(0)
    model = build_model("alexnet", 18)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if name.endswith(("running_mean", "bias")):
                t.copy_(torch.randn(t.shape, generator=g) * 0.1)
            elif name.endswith("running_var"):
                t.copy_(torch.rand(t.shape, generator=g) + 0.5)
    return {k: v.clone() for k, v in model.state_dict().items()}


def _release_file(
    path: Path, state: dict[str, torch.Tensor], *, wrapped: bool = True, prefix: str = "module."
) -> Path:
    sd = {prefix + k: v for k, v in state.items()}
    torch.save({"epoch": 15, "state_dict": sd} if wrapped else sd, path)
    return path


def _import(src: Path, out: Path, dataset: str = "cornell", arch: str = "alexnet") -> tuple[int, str]:
    r = CliRunner().invoke(
        cli, ["import-official", str(src), "--arch", arch, "--dataset", dataset, "-o", str(out), "--json"]
    )
    return r.exit_code, r.output


# -- the class mappings ---------------------------------------------------------------------


@pytest.mark.parametrize("dataset", ["ajd", "cornell"])
def test_class_map_is_a_bijection_and_matches_the_release_angles(dataset: str) -> None:
    n = RELEASE_DATASETS[dataset]["num_classes"]
    assert sorted(release_class(dataset, j) for j in range(n)) == list(range(n))
    for j in range(n):
        c = release_class(dataset, j)
        assert release_channel(dataset, c) == j
        ours = c * math.pi / n - math.pi / 2  # CONVENTIONS: theta1(c)
        d = abs((ours - release_angle(dataset, j) + math.pi / 2) % math.pi - math.pi / 2)
        assert d < 1e-9, (dataset, j, c)
    # hand-computed cases: AJD channel 0 is -85 deg = our class 1; channel 35 is +90 deg = class 0;
    # Cornell channel 0 is +10 deg counter-clockwise = -10 deg here = class 8; channel 17 is 90 deg = class 0
    if dataset == "ajd":
        assert (release_class("ajd", 0), release_class("ajd", 35)) == (1, 0)
    else:
        assert (release_class("cornell", 0), release_class("cornell", 8), release_class("cornell", 17)) == (
            17,
            9,
            0,
        )
        assert release_angle("cornell", 0) == pytest.approx(math.radians(80.0))


def _release_filter_angle(dataset: str, j: int, lm: np.ndarray, rm: np.ndarray) -> float:
    """|quantised - continuous| as the release's post_process computes it (post_process.py lines
    41-55 AJD, 98-112 Cornell), in radians."""
    dx, dy = rm[0] - lm[0], rm[1] - lm[1]
    if dataset == "ajd":
        quant, cont = (
            math.radians(5.0 * j - 85.0),
            math.atan(dy / dx) if dx else math.copysign(math.pi / 2, dy),
        )
    else:
        quant, cont = (
            math.radians(10.0 * (j + 1) - 90.0),
            math.atan(-dy / dx) if dx else -math.copysign(math.pi / 2, dy),
        )
    dist = abs(quant - cont)
    return math.pi - dist if dist > math.pi / 2 else dist


@pytest.mark.parametrize("dataset", ["ajd", "cornell"])
def test_maps_peaked_at_a_release_channel_decode_to_the_release_angle(dataset: str) -> None:
    """Release-layout maps peaked at channel j (keypoints placed along the angle the release reads
    for j, passing its own orientation filter), permuted as the importer permutes the heads, decode
    with gknet.decode (orientation filter on) to class release_class(j) and that same angle."""
    spec = RELEASE_DATASETS[dataset]
    n, size = spec["num_classes"], 48
    perm = torch.tensor([release_channel(dataset, c) for c in range(n)])
    params = PRESETS[dataset]
    for j in range(n):
        a = release_angle(dataset, j)  # ours: clockwise-positive, image y down
        ctr = np.array([24.0, 24.0])
        u = np.array([math.cos(a), math.sin(a)])
        lm, rm = np.floor(ctr - 9 * u), np.floor(ctr + 9 * u)
        assert _release_filter_angle(dataset, j, lm, rm) < math.radians(14)  # the release keeps this pair
        out = {
            k: torch.zeros(1, c, size, size)
            for k, c in (("lm_tag", 1), ("rm_tag", 1), ("lm_reg", 2), ("rm_reg", 2), ("ct_reg", 2))
        }
        for head, p in (("lm", lm), ("rm", rm)):
            m = torch.full((1, n, size, size), -8.0)
            m[0, j, int(p[1]), int(p[0])] = 6.0  # release channel j
            out[head] = m.index_select(1, perm)  # what the imported head computes
        ct = torch.full((1, 1, size, size), -8.0)
        mid = np.floor((lm + rm) / 2).astype(int)
        ct[0, 0, mid[1], mid[0]] = 6.0
        out["ct"] = ct
        d = decode(out, params, h=20.0)
        assert bool(d.valid[0, 0]), (dataset, j)
        assert int(d.classes[0, 0]) == release_class(dataset, j)
        theta = float(d.grasps[0, 0, 4])
        cls_angle = release_class(dataset, j) * math.pi / n - math.pi / 2
        assert abs((cls_angle - a + math.pi / 2) % math.pi - math.pi / 2) < 1e-6
        assert abs((theta - a + math.pi / 2) % math.pi - math.pi / 2) < math.radians(14)


# -- accounting -------------------------------------------------------------------------------


def test_round_trip_both_layouts_and_prefixes_rename_keys_and_permute_the_orientation_channels(
    alexnet_state, tmp_path: Path
) -> None:
    """gknet's alexnet saved in the release's layouts and imported gives the same model with the
    lm / rm channels permuted to our classes. Both sides are gknet's code: what this checks is the
    key renaming and the channel permutation; the release's own network code is compared in
    benchmarks/bench_release_parity.py."""
    from gknet.predict import load_model

    release = build_model("alexnet", 18).eval()
    release.load_state_dict(alexnet_state)
    x = torch.randn(1, 3, 64, 64, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        want = release(x)
    perm = torch.tensor([release_channel("cornell", c) for c in range(18)])
    states = []
    for i, (wrapped, prefix) in enumerate(((True, "module."), (False, ""), (False, "module."), (True, ""))):
        out = tmp_path / f"ours{i}.pt"
        code, text = _import(
            _release_file(tmp_path / f"r{i}.pth", alexnet_state, wrapped=wrapped, prefix=prefix), out
        )
        assert code == 0, text
        rep = json.loads(text)
        assert rep["tensors"] == len(alexnet_state) and rep["dropped"] == {} and len(rep["permuted"]) == 4
        assert rep["epoch"] == (15 if wrapped else None) and rep["class_map"][0] == 17
        states.append(load_checkpoint(out)["model"])
    assert all(torch.equal(states[0][k], s[k]) for s in states[1:] for k in states[0])
    model, ck = load_model(tmp_path / "ours0.pt")
    assert ck["input_size"] == 256 and ck["height"] == 23.33 and ck["preset"] == "cornell"
    assert (
        ck["normalization"]["mean"] == [0.850092, 0.805317, 0.247344]
        and ck["preprocess"]["channels"] == "DGR"
    )
    with torch.no_grad():
        got = model(x)
    assert set(got) == set(want)
    for k in want:
        ref = want[k].index_select(1, perm) if k in ("lm", "rm") else want[k]
        assert torch.allclose(got[k], ref, atol=1e-6), k


def test_missing_wrong_shape_and_unknown_tensors_are_refused_and_nothing_is_written(
    alexnet_state, tmp_path: Path
) -> None:
    keys = list(alexnet_state)
    cases = {}
    missing = dict(alexnet_state)
    del missing[keys[5]]
    cases["missing"] = (missing, keys[5])
    buffers = dict(alexnet_state)
    bn = next(k for k in keys if k.endswith("num_batches_tracked"))
    del buffers[bn]
    cases["buffer"] = (buffers, bn)
    shape = dict(alexnet_state)
    shape["lm.2.weight"] = torch.zeros(36, *alexnet_state["lm.2.weight"].shape[1:])  # an AJD head
    cases["shape"] = (shape, "lm.2.weight")
    extra = {**alexnet_state, "hm.2.weight": torch.zeros(3)}  # CenterNet's head: not GKNet's
    cases["unknown"] = (extra, "hm.2.weight")
    nan = dict(alexnet_state)
    nan[keys[0]] = torch.full_like(alexnet_state[keys[0]], float("nan"))
    cases["nan"] = (nan, keys[0])
    for name, (state, key) in cases.items():
        out = tmp_path / f"{name}.pt"
        code, text = _import(_release_file(tmp_path / f"{name}.pth", state), out)
        assert code == 3, (name, text)
        assert key in text and text.count("\n") == 1 and "Traceback" not in text, (name, text)
        assert not out.exists() and not out.with_name(out.name + ".tmp").exists()
    with pytest.raises(ReleaseImportError, match="no counterpart"):
        convert_release_state_dict("alexnet", "cornell", {"module.base.fc.weight": torch.zeros(1)})


def test_dropped_never_used_keys_are_only_dla34s(alexnet_state) -> None:
    """``base.fc.*`` is documented as never used for DLA-34 only: in AlexNet it is an unknown tensor."""
    with pytest.raises(ReleaseImportError, match="base.fc.weight"):
        convert_release_state_dict("alexnet", "cornell", {**alexnet_state, "base.fc.weight": torch.zeros(2)})


def test_random_and_pickled_code_files_are_one_error_line(tmp_path: Path) -> None:
    rnd = tmp_path / "random.pth"
    rnd.write_bytes(np.random.default_rng(0).bytes(4096))
    code, text = _import(rnd, tmp_path / "o.pt")
    assert code == 3 and text.count("\n") == 1 and "not a torch weights file" in text
    assert "weights_only=False" not in text
    evil = tmp_path / "evil.pth"
    torch.save(
        {"state_dict": {"x": torch.zeros(1)}, "code": Path("x")}, evil
    )  # an arbitrary object: refused by weights_only
    code, text = _import(evil, tmp_path / "o.pt")
    assert code == 3 and text.count("\n") == 1 and not (tmp_path / "o.pt").exists()
    code, text = _import(rnd, rnd)  # -o is the input
    assert code == 2 and rnd.stat().st_size == 4096


# -- the release's input ----------------------------------------------------------------------


def _centernet_matrix(w: int, h: int, size: int) -> np.ndarray:
    """CenterNet's get_affine_transform(c=(w/2, h/2), s=max(w, h), rot 0, (size, size)), from its
    definition: the centre to the output centre, a point s/2 above it to size/2 above that."""
    c, s = np.array([w / 2.0, h / 2.0]), float(max(w, h))
    src = np.float32([c, c + [0, -s / 2], c + [-s / 2, -s / 2]])
    dst = np.float32([[size / 2, size / 2], [size / 2, 0], [0, 0]])
    return cv2.getAffineTransform(src, dst)


def test_imported_transform_builds_the_release_input_tensor(tmp_path: Path) -> None:
    """gknet's transform with an imported checkpoint's preprocess = the release's pre_process on an
    RG-D array in its channel order: [depth, G, R], warpAffine INTER_LINEAR zero border, index-wise
    (v / 255 - mean) / std."""
    from gkdata.rgd import DepthOptions, depth_to_uint8
    from gknet.data import GraspTransform, transform_options
    from gknet.models.release_import import RELEASE_DEPTH

    rng = np.random.default_rng(3)
    h, w, size = 90, 160, 64
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 0.9, (h, w)).astype(np.float32)
    depth[3:6, 7:9] = np.nan
    spec = RELEASE_DATASETS["ajd"]
    pre = {"channels": "DGR", "antialias": False, "depth_border": 0, "depth": dict(RELEASE_DEPTH)}
    tf = GraspTransform(
        input_size=size,
        num_classes=36,
        norm=(spec["mean"], spec["std"]),
        max_grasps=1,
        **transform_options(pre),
    )
    m = tf.matrix((w, h), None)
    assert np.allclose(m, _centernet_matrix(w, h, size), atol=1e-4)
    ours = tf.whiten(tf.rgd_input(rgb, depth, m))
    d8 = depth_to_uint8(depth, DepthOptions(clip=0.0, fill=0))
    assert d8[4, 8] == 0 and d8.max() == 255
    bgr_like = np.dstack([d8, rgb[:, :, 1], rgb[:, :, 0]])  # what cv2.imread gives of the release's RG-D PNG
    warped = cv2.warpAffine(bgr_like, _centernet_matrix(w, h, size), (size, size), flags=cv2.INTER_LINEAR)
    release = (
        ((warped / 255.0 - np.float32(spec["mean"])) / np.float32(spec["std"]))
        .astype(np.float32)
        .transpose(2, 0, 1)
    )
    assert np.abs(ours - release).max() < 1e-4
    pad = -np.float32(spec["mean"]) / np.float32(spec["std"])  # the padding: zero in every channel
    assert np.allclose(ours[:, 0, 0], pad, atol=1e-5) and np.allclose(release[:, 0, 0], pad, atol=1e-5)


@pytest.fixture(scope="module")
def small_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.synth import SynthOptions, synth_dataset

    root = tmp_path_factory.mktemp("import_store")
    synth_dataset(SynthOptions("jacquard", 3, str(root / "src"), seed=4, size=96, views=1))
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "s.h5")))
    return root / "s.h5"


def test_gknet_eval_runs_on_an_imported_checkpoint(alexnet_state, small_store: Path, tmp_path: Path) -> None:
    ck = tmp_path / "imported.pt"
    code, text = _import(_release_file(tmp_path / "model_alexnet_cornell.pth", alexnet_state), ck)
    assert code == 0, text
    r = CliRunner().invoke(
        cli,
        [
            "eval",
            "--checkpoint",
            str(ck),
            "--store",
            str(small_store),
            "--split",
            "all",
            "--speed-runs",
            "0",
            "--device",
            "cpu",
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    rep = json.loads(r.output)
    assert rep["height"] == 23.33 and 0 <= rep["top1_accuracy"] <= 1 and rep["samples"] >= 1


def test_train_init_refuses_a_partial_init_unless_asked(tmp_path: Path) -> None:
    from gknet.models import PartialInitError, load_init_weights

    model = build_model("dla34-tiny", 36)
    sd = model.state_dict()
    part = {k: v for i, (k, v) in enumerate(sd.items()) if i % 2 == 0}
    torch.save({"state_dict": part, "epoch": 1}, tmp_path / "part.pth")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(PartialInitError, match="--init-partial"):
        load_init_weights(model, tmp_path / "part.pth", key_map="release", partial=False)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # untouched
    rep = load_init_weights(model, tmp_path / "part.pth", key_map="release", partial=True)
    assert len(rep.loaded) == len(part) and len(rep.missing) == len(sd) - len(part)
    torch.save(sd, tmp_path / "full.pth")
    assert load_init_weights(model, tmp_path / "full.pth", key_map="release", partial=False).missing == []


def test_gknet_train_init_is_complete_or_partial_by_name(small_store: Path, tmp_path: Path) -> None:
    model = build_model("dla34-tiny", 36)
    part = {k: v for i, (k, v) in enumerate(model.state_dict().items()) if i % 3 == 0}
    torch.save({"state_dict": part}, tmp_path / "part.pth")
    args = [
        "train",
        "--store",
        str(small_store),
        "--arch",
        "dla34-tiny",
        "--input-size",
        "64",
        "--batch-size",
        "2",
        "--epochs",
        "1",
        "--init",
        str(tmp_path / "part.pth"),
        "--json",
    ]
    r = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "refused")])
    assert r.exit_code == 3 and "--init-partial" in r.output and "partial init" in r.output
    assert not (tmp_path / "refused" / "last.pt").exists()
    r = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "partial"), "--init-partial"])
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "partial" / "summary.json").read_text())
    assert summary["init"]["partial"] and summary["init"]["loaded"] == len(part)
    assert len(summary["init"]["missing"]) == len(model.state_dict()) - len(part)
    assert json.loads((tmp_path / "partial" / "config.json").read_text())["init_partial"] is True
    from gkdata.schemas import load_schema, validate

    validate(summary, load_schema("train-summary"))
