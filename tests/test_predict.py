"""``gknet predict`` (gknet/predict.py): every value in the image's pixels (h included) and one row
per distinct grasp, on a network whose output maps are set by hand, so the expected grasps come
from the decoder's rules worked out on paper, not from the code under test."""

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
from gkdata.schemas import load_schema, validate
from gknet.predict import distinct_grasps, input_height, mean_input_height, predict

C, S, R = 36, 64, 4  # classes, input size, stride: a 16 x 16 heatmap
H = S // R


def _sig(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


class HandMaps(torch.nn.Module):
    """A "network" whose maps ignore the input: keypoint peaks put by hand (logits), tags 0,
    offsets 0, the centre logit 4 everywhere. ``peaks``: (map, class, x, y, logit)."""

    def __init__(self, peaks: list[tuple[str, int, int, int, float]]) -> None:
        super().__init__()
        self.maps = {
            "lm": torch.full((1, C, H, H), -10.0),
            "rm": torch.full((1, C, H, H), -10.0),
            "ct": torch.full((1, 1, H, H), 4.0),
            "lm_tag": torch.zeros(1, 1, H, H),
            "rm_tag": torch.zeros(1, 1, H, H),
            "lm_reg": torch.zeros(1, 2, H, H),
            "rm_reg": torch.zeros(1, 2, H, H),
        }
        for name, c, x, y, logit in peaks:
            self.maps[name][0, c, y, x] = logit

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: v.clone() for k, v in self.maps.items()}


def _ck(**extra: object) -> dict:
    return {
        "input_size": S,
        "num_classes": C,
        "preset": "ajd",
        "normalization": {"mean": [0.5, 0.5, 0.5], "std": [0.25, 0.25, 0.25]},
        "height": 5.0,
        **extra,
    }


# grasp A: lm peak at heatmap (4, 8), rm at (10, 8): horizontal (theta 0), decoded under classes
# 17, 18, 19 (-5, 0, +5 deg: all within the AJD orientation filter's 10 deg) with different logits;
# grasp B: lm (3, 2), rm (9, 2), class 18 only, weaker
PEAKS = [
    ("lm", 17, 4, 8, 1.0),
    ("rm", 17, 10, 8, 1.0),
    ("lm", 18, 4, 8, 3.0),
    ("rm", 18, 10, 8, 2.0),
    ("lm", 19, 4, 8, 0.0),
    ("rm", 19, 10, 8, 0.5),
    ("lm", 18, 3, 2, -1.0),
    ("rm", 18, 9, 2, -1.0),
]


def _score(a: float, b: float) -> float:  # (s_lm + s_rm + 0.5 s_ct) / 2.5
    return (_sig(a) + _sig(b) + 0.5 * _sig(4.0)) / 2.5


@pytest.mark.parametrize("n", [1, 4])
def test_every_value_is_in_image_pixels_h_too(n: int) -> None:
    """An image N times the input size: the letterbox scale is 1/N, so the keypoints, w and h
    come back N times their input-pixel values; h = N * the training jaw size."""
    rgb = np.zeros((S * n, S * n, 3), np.uint8)
    res = predict(HandMaps(PEAKS), _ck(), rgb, None, top=5)
    assert res["letterbox_scale"] == pytest.approx(1 / n) and res["input_height"] == 5.0
    g = np.asarray(res["grasps"])
    # input pixels: lm (16, 32), rm (40, 32) -> centre (28, 32), w 24; the letterbox of a square
    # image is x' = x / N (no padding, CONVENTIONS' pixel-centre grid), so image pixel = N p
    assert g[0] == pytest.approx([n * 28, n * 32, 24 * n, 5.0 * n, 0.0], abs=1e-4)
    assert res["lm"][0] == pytest.approx([n * 16, n * 32], abs=1e-4)
    assert res["rm"][0] == pytest.approx([n * 40, n * 32], abs=1e-4)
    # a recorded input_height wins over the store-pixel height
    res = predict(HandMaps(PEAKS), _ck(input_height=3.0), rgb, None, top=5)
    assert np.asarray(res["grasps"])[:, 3] == pytest.approx(3.0 * n)


def test_a_non_square_image_maps_h_by_the_letterbox_scale() -> None:
    rgb = np.zeros((100, 256, 3), np.uint8)  # the long side 256 fits 64: scale 1/4
    res = predict(HandMaps(PEAKS), _ck(), rgb, None, top=1)
    assert res["letterbox_scale"] == 0.25
    g = res["grasps"][0]
    assert g[2] == pytest.approx(96.0) and g[3] == pytest.approx(20.0)


def test_one_grasp_decoded_under_three_classes_is_listed_once_with_its_best_score() -> None:
    res = predict(HandMaps(PEAKS), _ck(), np.zeros((S, S, 3), np.uint8), None, top=5)
    assert len(res["grasps"]) == 2  # A (three classes) once, B once
    assert res["scores"] == pytest.approx([_score(3.0, 2.0), _score(-1.0, -1.0)], abs=1e-6)
    assert res["classes"] == [18, 18]
    assert res["grasps"][1] == pytest.approx([24.0, 8.0, 24.0, 5.0, 0.0], abs=1e-4)
    # without the rule the decoder itself lists A three times (the duplicates the rule removes)
    from gknet.decode import decode
    from gknet.predict import decode_params

    d = decode(HandMaps(PEAKS)(torch.zeros(1)), decode_params(_ck(), True), h=5.0)
    assert int(d.valid.sum()) == 4


def test_distinct_grasps_rule() -> None:
    # same lm and rm cells (4 px): one grasp; swapping which end is "left" changes nothing since
    # lm / rm come from (c, w, theta); a keypoint one cell over is another grasp
    g = np.array(
        [
            [28.0, 32.0, 24.0, 5.0, 0.0],  # lm (16, 32), rm (40, 32)
            [28.5, 32.5, 24.0, 9.0, 0.0],  # lm (16.5, 32.5), rm (40.5, 32.5): same cells
            [32.0, 32.0, 24.0, 5.0, 0.0],  # lm (20, 32), rm (44, 32): both one cell over
            [28.0, 32.0, 24.0, 5.0, -math.pi / 2],  # vertical: other cells
        ]
    )
    assert distinct_grasps(g).tolist() == [0, 2, 3]
    assert distinct_grasps(np.zeros((0, 5))).tolist() == []


def test_input_height_of_a_store_is_its_mean_h_times_the_letterbox_scale(tmp_path: Path) -> None:
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.store import open_store
    from gkdata.synth import SynthOptions, synth_dataset

    synth_dataset(SynthOptions("jacquard", 3, str(tmp_path / "src"), seed=1, size=96, views=1))
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "j.h5")))
    s = open_store(tmp_path / "j.h5")
    hs = np.concatenate([s[k].grasps[:, 3] for k in s.keys])
    assert mean_input_height(s, s.keys, 64) == pytest.approx(float(hs.mean()) * 64 / 96, rel=1e-6)
    s.close()
    assert input_height({"height": 7.0}) == 7.0 and input_height({"height": 7.0, "input_height": 2.5}) == 2.5


def test_cli_predict_on_a_real_jacquard_image(tmp_path: Path, samples: Path) -> None:
    """A 128 px checkpoint on a 1024 px Jacquard RGB: h is 8 times the jaw size in input pixels."""
    rgbs = sorted((samples / "jacquard").glob("**/*_RGB.png"))
    rgbs = [p for p in rgbs if cv2.imread(str(p)).shape[:2] == (1024, 1024)]
    if not rgbs:
        pytest.skip(f"no 1024 px Jacquard RGB under {samples}")
    from gknet.checkpoint import save_checkpoint
    from gknet.models import build_model

    torch.manual_seed(0)
    model = build_model("dla34-tiny", C)
    sd = model.state_dict()
    sd["heads.ct.2.bias"].fill_(3.0)
    for k in ("lm", "rm"):
        sd[f"heads.{k}.2.bias"].fill_(-4.0)
        sd[f"heads.{k}.2.bias"][18] = 1.0
        sd[f"heads.{k}_tag.2.weight"].zero_()
    ck = tmp_path / "tiny.pt"
    save_checkpoint(
        ck,
        {
            "model": sd,
            "arch": {"arch": "dla34-tiny", "num_classes": C},
            "normalization": {"mean": [0.45, 0.42, 0.5], "std": [0.27, 0.26, 0.3]},
            "input_size": 128,
            "num_classes": C,
            "height": 4.0,
            "preset": "ajd",
        },
    )
    res = CliRunner().invoke(
        cli, ["predict", "--checkpoint", str(ck), str(rgbs[0]), "--top", "5", "--device", "cpu", "--json"]
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert validate(doc, load_schema("prediction")) == []
    g = np.asarray(doc["grasps"])
    assert len(g) >= 1 and g[:, 3] == pytest.approx(4.0 * 1024 / 128)
    lm, rm = np.asarray(doc["lm"]), np.asarray(doc["rm"])
    assert g[:, 2] == pytest.approx(np.linalg.norm(rm - lm, axis=1), rel=1e-4)
    assert len({tuple(np.round(r, 3)) for r in g.tolist()}) == len(g)  # distinct rows
