"""The grouping decoder: hand-built maps, each rejection rule, batching, and render -> decode."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gkdata.geometry import angle_diff
from gkdata.render import RenderSettings, render_targets
from gknet.decode import PRESETS, DecodeParams, decode
from gknet.oracle import oracle_outputs

C, H, W = 18, 32, 32
P = DecodeParams(num_classes=C, rho_embed=1.0, rho_center=0.05, tau_orient=0.24)
NEG = -9.0  # logit of ~1e-4


def empty(b: int = 1) -> dict[str, torch.Tensor]:
    return {
        "lm": torch.full((b, C, H, W), NEG),
        "rm": torch.full((b, C, H, W), NEG),
        "ct": torch.full((b, 1, H, W), NEG),
        "lm_tag": torch.zeros(b, 1, H, W),
        "rm_tag": torch.zeros(b, 1, H, W),
        "lm_reg": torch.zeros(b, 2, H, W),
        "rm_reg": torch.zeros(b, 2, H, W),
    }


def put(
    out, *, lm, rm, cls, tag, cls_r=None, tag_r=None, ct=True, b=0, off_l=(0.0, 0.0), off_r=(0.0, 0.0)
) -> None:
    """A keypoint pair at heatmap pixels lm=(x, y), rm=(x, y) with class cls and tag."""
    out["lm"][b, cls, lm[1], lm[0]] = 5.0
    out["rm"][b, cls if cls_r is None else cls_r, rm[1], rm[0]] = 5.0
    out["lm_tag"][b, 0, lm[1], lm[0]] = tag
    out["rm_tag"][b, 0, rm[1], rm[0]] = tag if tag_r is None else tag_r
    out["lm_reg"][b, :, lm[1], lm[0]] = torch.tensor(off_l)
    out["rm_reg"][b, :, rm[1], rm[0]] = torch.tensor(off_r)
    if ct:
        mx = math.floor((lm[0] + off_l[0] + rm[0] + off_r[0]) / 2)
        my = math.floor((lm[1] + off_l[1] + rm[1] + off_r[1]) / 2)
        out["ct"][b, 0, my, mx] = 5.0


def valid_grasps(d, b: int = 0) -> np.ndarray:
    return d.grasps[b][d.valid[b]].numpy()


def test_two_separate_grasps() -> None:
    out = empty()
    put(out, lm=(4, 5), rm=(10, 5), cls=9, tag=1.0)  # horizontal: class 9 of 18 is theta 0
    put(
        out, lm=(20, 10), rm=(20, 20), cls=0, tag=5.0, off_l=(0.5, 0.25), off_r=(0.5, 0.25)
    )  # vertical: class 0
    d = decode(out, P, h=12.0)
    g = valid_grasps(d)
    assert len(g) == 2
    got = sorted(g.tolist())
    assert np.allclose(got[0], [28.0, 20.0, 24.0, 12.0, 0.0], atol=1e-5)
    assert (
        np.allclose(got[1][:4], [82.0, 61.0, 40.0, 12.0], atol=1e-5)
        and angle_diff(got[1][4], -math.pi / 2) < 1e-6
    )
    assert d.classes[0][d.valid[0]].sort().values.tolist() == [0, 9]
    assert torch.isnan(d.grasps[0][~d.valid[0]]).all()  # never padded with fake grasps
    assert (d.lm[0][d.valid[0]][:, 0] <= d.rm[0][d.valid[0]][:, 0] + 1e-6).all()


def test_two_crossing_grasps_share_a_centre() -> None:
    out = empty()
    put(out, lm=(10, 16), rm=(22, 16), cls=9, tag=1.0)
    put(out, lm=(16, 10), rm=(16, 22), cls=0, tag=4.0)
    g = valid_grasps(decode(out, P, h=10.0))
    assert len(g) == 2 and np.allclose(g[:, :2], [[64.0, 64.0]] * 2)


def test_rejected_by_class() -> None:
    out = empty()
    put(out, lm=(4, 5), rm=(10, 5), cls=9, cls_r=8, tag=1.0)
    assert decode(out, P, h=10.0).valid.sum() == 0


def test_rejected_by_embedding() -> None:
    out = empty()
    put(out, lm=(4, 5), rm=(10, 5), cls=9, tag=1.0, tag_r=2.5)
    assert decode(out, P, h=10.0).valid.sum() == 0
    assert decode(out, replace(P, rho_embed=2.0), h=10.0).valid.sum() == 1


def test_rejected_by_centre_score() -> None:
    out = empty()
    put(out, lm=(4, 5), rm=(10, 5), cls=9, tag=1.0, ct=False)
    assert decode(out, P, h=10.0).valid.sum() == 0
    out["ct"][0, 0, 5, 7] = math.log(0.06 / 0.94)  # just above rho_center 0.05
    assert decode(out, P, h=10.0).valid.sum() == 1


def test_rejected_by_orientation_filter_and_ablation() -> None:
    out = empty()
    put(out, lm=(4, 5), rm=(10, 9), cls=9, tag=1.0)  # class angle 0, keypoint angle atan(4/6) = 0.59 rad
    assert decode(out, P, h=10.0).valid.sum() == 0
    d = decode(out, replace(P, orientation_filter=False), h=10.0)
    assert d.valid.sum() == 1 and abs(float(d.grasps[0, 0, 4]) - math.atan2(4, 6)) < 1e-5


def test_batch_equals_single_images() -> None:
    out = empty(2)
    put(out, lm=(4, 5), rm=(10, 5), cls=9, tag=1.0, b=0)
    put(out, lm=(20, 10), rm=(20, 20), cls=0, tag=5.0, b=1)
    d = decode(out, P, h=10.0)
    for b in range(2):
        single = decode({k: v[b : b + 1] for k, v in out.items()}, P, h=10.0)
        assert torch.equal(d.valid[b], single.valid[0])
        assert np.allclose(valid_grasps(d, b), valid_grasps(single), equal_nan=True)


def test_presets_match_the_paper() -> None:
    assert (
        PRESETS["cornell"].num_classes,
        PRESETS["cornell"].rho_embed,
        PRESETS["cornell"].rho_center,
        PRESETS["cornell"].tau_orient,
    ) == (18, 1.0, 0.05, 0.24)
    assert (
        PRESETS["ajd"].num_classes,
        PRESETS["ajd"].rho_embed,
        PRESETS["ajd"].rho_center,
        PRESETS["ajd"].tau_orient,
    ) == (36, 0.65, 0.15, 0.1745)
    assert PRESETS["ajd"].k == 100 and PRESETS["ajd"].num_out == 100


@st.composite
def scenes(draw):
    n = draw(st.integers(1, 12))
    rows = [
        draw(
            st.tuples(
                st.floats(30, 226),
                st.floats(30, 226),
                st.floats(12, 60),
                st.floats(4, 30),
                st.floats(-math.pi / 2, math.pi / 2 - 1e-3),
            )
        )
        for _ in range(n)
    ]
    return np.asarray(rows, np.float32)


@settings(derandomize=True, max_examples=80, deadline=None, database=None)
@given(scenes(), st.sampled_from(["cornell", "ajd"]))
def test_render_oracle_decode_recovers_kept_grasps(g: np.ndarray, preset: str) -> None:
    """Every kept grasp comes back within one heatmap pixel (R input pixels), and nothing else."""
    p = PRESETS[preset]
    t = render_targets(g, RenderSettings((256, 256), p.num_classes, p.stride))
    d = decode(oracle_outputs([t]), p, h=20.0)
    pred = valid_grasps(d)
    kept = g[t.kept]
    assert len(pred) == len(kept)
    for k in kept:
        # exact offsets: centre, width and the continuous angle come back (well within a heatmap pixel)
        close = (
            (np.linalg.norm(pred[:, :2] - k[:2], axis=1) <= p.stride)
            & (np.abs(pred[:, 2] - k[2]) <= 2 * p.stride)
            & (angle_diff(pred[:, 4], k[4]) < 0.05)
        )
        assert close.any(), k


def test_same_results_on_cpu_and_cuda() -> None:
    import pytest

    if not torch.cuda.is_available():
        pytest.skip("no CUDA device here: the CPU/CUDA comparison runs where one is")
    g = np.array([[60, 60, 40, 10, 0.3], [150, 120, 30, 8, -1.0], [100, 200, 50, 12, 1.2]], np.float32)
    t = render_targets(g, RenderSettings((256, 256), 36, 4))
    out = oracle_outputs([t, t])
    p = PRESETS["ajd"]
    a = decode(out, p, h=20.0)
    b = decode({k: v.cuda() for k, v in out.items()}, p, h=20.0)
    assert torch.equal(a.valid, b.valid.cpu())
    assert torch.allclose(a.grasps[a.valid], b.grasps.cpu()[a.valid], atol=1e-4)
