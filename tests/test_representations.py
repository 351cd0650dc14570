"""The five grasp keypoint representations: definitions (hand-computed), LmRm's parity with today's
code, round trips through each decoder, the reasons grasps are lost, and LeRe without masks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

import gkdata
from gkdata.geometry import angle_to_class
from gkdata.ingest import IngestOptions, ingest
from gkdata.render import RenderSettings, render_targets
from gkdata.representations import (
    REPRESENTATIONS,
    LeRe,
    LmRm,
    MaskRequiredError,
    RepresentationError,
    TlBr,
    get_representation,
)
from gkdata.representations.base import collision_free
from gkdata.representations.corners import class_corners
from gkdata.representations.lere import edge_points
from gknet.decode import PRESETS, decode
from gknet.evaluate import evaluate_oracle
from gknet.oracle import oracle_outputs
from gknet.representations import lmrm as lmrm_torch
from gknet.representations.ceiling import (
    CeilingSample,
    representation_ceiling,
    samples_from_store,
    synthetic_samples,
)

S = RenderSettings((256, 256), 36, 4)


def _dense(rng: np.random.Generator, n: int) -> np.ndarray:
    g = np.empty((n, 5), np.float32)
    g[:, 0:2] = rng.uniform(60, 196, (n, 2))
    g[:, 2] = rng.uniform(8, 60, n)
    g[:, 3] = rng.uniform(4, 30, n)
    g[:, 4] = rng.uniform(-math.pi / 2, math.pi / 2, n)
    g[n // 2 :: 3] = g[: len(g[n // 2 :: 3])]  # exact repeats: duplicates
    g[n // 2 + 1 :: 3, 3] += 3  # jaw-size variants of ... themselves shifted: new rows
    return g


# --- definitions, by hand -------------------------------------------------------------------------


def test_corners_of_a_horizontal_grasp_are_the_screen_corners() -> None:
    cs, _, cls = class_corners(np.array([[50, 40, 20, 10, 0.0]]), 36)
    assert cls[0] == 18  # theta 0: class C/2
    assert np.allclose(cs["tl"][0], [40, 35]) and np.allclose(cs["bl"][0], [40, 45])
    assert np.allclose(cs["br"][0], [60, 45])


def test_top_left_of_class_zero_does_not_jump_at_the_fold() -> None:
    # both angles are class 0 (vertical); the normalised angle jumps from -pi/2 + e to pi/2 - e,
    # CONVENTIONS' p0 jumps to the opposite corner, top-left stays at the screen's bottom-left
    e = 1e-3
    g = np.array([[50, 40, 20, 10, -math.pi / 2 + e], [50, 40, 20, 10, math.pi / 2 - e]])
    cs, _, cls = class_corners(g, 36)
    assert cls.tolist() == [0, 0]
    assert np.allclose(cs["tl"], [[45, 50], [45, 50]], atol=0.05)  # (cx - h/2, cy + w/2)
    assert np.allclose(cs["br"], [[55, 30], [55, 30]], atol=0.05)


def test_tlbr_takes_the_slope_from_the_class() -> None:
    # theta = theta1 + e: w' = w cos e - h sin e, h' = w sin e + h cos e (d = w u' + h v' on u1, v1)
    C, e = 36, math.radians(2.0)
    t1 = 20 * math.pi / C - math.pi / 2
    g = np.array([[128, 128, 60, 20, t1 + e]], np.float32)
    rep = TlBr()
    enc = rep.encode(g, S)
    dec = rep.decode(rep.oracle_maps(enc), num_classes=C, stride=4, h=1.0)
    w, h, th = dec.grasps[0, 2:]
    assert math.isclose(th, t1, abs_tol=1e-6)
    assert math.isclose(w, 60 * math.cos(e) - 20 * math.sin(e), abs_tol=1e-3)
    assert math.isclose(h, 60 * math.sin(e) + 20 * math.cos(e), abs_tol=1e-3)


def test_lere_edge_points_and_rebuild_by_hand() -> None:
    mask = np.zeros((100, 100), np.uint8)
    mask[:, 45:56] = 1  # object columns 45..55
    # walking 30 -> 70 in 1/4 px: first x whose nearest pixel (rint, half to even) is 45 is 44.75;
    # from 70 back, the first whose nearest is 55 is 55.25
    le, re, found = edge_points(np.array([[30.0, 50]]), np.array([[70.0, 50]]), mask)
    assert found.tolist() == [True]
    assert np.allclose(le, [[44.75, 50]]) and np.allclose(re, [[55.25, 50]])
    g, ok = LeRe(margin=3.0).rebuild(np.stack([le, re], 1), np.array([18]), {}, num_classes=36, h=12.0)
    assert ok.tolist() == [True]
    assert np.allclose(g[0], [50, 50, 10.5 + 6, 12, 0])
    # a closing segment that misses the object: no edge points
    _, _, found = edge_points(np.array([[0.0, 10]]), np.array([[20.0, 10]]), mask)
    assert found.tolist() == [False]
    enc = LeRe().encode(np.array([[10, 10, 20, 5, 0]], np.float32), S, mask=mask)
    assert enc.reasons.tolist() == ["no_edge"]


def test_registry_and_channels() -> None:
    assert list(REPRESENTATIONS) == ["tlblbr", "tlbr", "tlbrori", "lere", "lmrm"]
    assert get_representation("tlbrori").channels(36) == {
        "tl": 36,
        "tl_reg": 2,
        "tl_tag": 1,
        "tl_ori": 1,
        "br": 36,
        "br_reg": 2,
        "br_tag": 1,
        "br_ori": 1,
    }
    assert LmRm().channels(18)["ct"] == 1 and LmRm().channels(18)["lm"] == 18
    with pytest.raises(RepresentationError) as exc:
        get_representation("corners")
    assert exc.value.kind == "unknown"


# --- LmRm is today's code, bit for bit --------------------------------------------------------------


def test_lmrm_wrappers_are_todays_functions_exactly() -> None:
    rng = np.random.default_rng(3)
    gs = [_dense(rng, 60) for _ in range(2)]
    for g in gs:
        a, b, c = lmrm_torch.ground_truth(g, S), render_targets(g, S), LmRm().encode(g, S).targets
        for f in ("lm", "rm", "ct", "lm_offset", "rm_offset", "lm_index", "rm_index", "classes", "kept"):
            assert np.array_equal(getattr(a, f), getattr(b, f)) and np.array_equal(
                getattr(c, f), getattr(b, f)
            )
        assert (a.dropped_collision, a.duplicate_keypoints) == (b.dropped_collision, b.duplicate_keypoints)
    targets = [render_targets(g, S) for g in gs]
    mine, today = lmrm_torch.oracle_maps(targets), oracle_outputs(targets)
    assert mine.keys() == today.keys() and all(torch.equal(mine[k], today[k]) for k in today)
    p = PRESETS["ajd"]
    x, y = lmrm_torch.decode(today, p, h=12.0), decode(today, p, h=12.0)
    for f in ("grasps", "scores", "valid", "lm", "rm", "classes"):
        torch.testing.assert_close(getattr(x, f), getattr(y, f), rtol=0, atol=0, equal_nan=True)


def test_generic_collision_rule_is_render_targets_rule() -> None:
    rng = np.random.default_rng(5)
    for _ in range(5):
        g = _dense(rng, 120)
        t = render_targets(g, S)
        enc = LmRm().encode(g, S)
        assert np.array_equal(enc.reasons == "kept", t.kept)
        assert int((enc.reasons == "duplicate").sum()) == t.duplicate_keypoints
        # what render_targets counts as collisions: the rest on the map (no grasp is off it here)
        assert int((enc.reasons == "collision").sum()) == t.dropped_collision


def test_collision_free_by_hand() -> None:
    pix = np.array([[1, 2], [1, 3], [4, 5], [4, 5], [6, 2]])  # lm pixel, rm pixel
    kept, dup, rep = collision_free(pix, np.array([0, 0, 1, 1, 2]), np.ones(5, bool))
    # 1 shares lm with 0; 3 repeats 2's key; 4 shares rm with 0
    assert kept.tolist() == [True, False, True, False, False]
    assert dup.tolist() == [False, False, False, True, False]
    assert rep.tolist() == [0, -1, 2, 2, -1]


# --- round trips and losses -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def synth() -> list[CeilingSample]:
    return synthetic_samples(20, size=128, seed=7)


@pytest.mark.parametrize("name", ["tlblbr", "tlbr", "tlbrori", "lere", "lmrm"])
def test_every_representation_round_trips_synthetic_ground_truth(synth, name: str) -> None:
    r = representation_ceiling(synth, name, preset="ajd", input_size=128)
    assert r["images"] == 20 and r["kept"] > 0
    assert r["round_trip"] >= 0.99, r["fates"]
    assert sum(r["fates"].values()) == r["annotated"] == sum(len(s.grasps) for s in synth)
    assert r["top1"] == 1.0


@pytest.mark.parametrize("name", ["tlblbr", "tlbrori"])
def test_exact_representations_give_back_the_annotation(synth, name: str) -> None:
    rep = get_representation(name)
    s = RenderSettings((128, 128), 36, 4)
    n = 0
    for smp in synth:
        enc = rep.encode(smp.grasps, s)
        dec = rep.decode(rep.oracle_maps(enc), num_classes=36, stride=4, h=1.0)
        assert len(dec.grasps) == enc.num_kept
        got = dec.grasps[np.argsort(dec.pixels[:, 0])]
        Wo = s.output_size[0]
        want = smp.grasps[enc.grasp_index[np.argsort(enc.pixels[:, 0, 1] * Wo + enc.pixels[:, 0, 0])]]
        assert np.allclose(got[:, :4], want[:, :4], atol=2e-3)
        assert np.allclose(np.cos(2 * got[:, 4]), np.cos(2 * want[:, 4]), atol=1e-5)
        n += enc.num_kept
    assert n > 50


def _one(grasps: list[list[float]], size: int = 128) -> list[CeilingSample]:
    return [
        CeilingSample("hand", np.array(grasps, np.float32), (size, size), np.ones((size, size), np.uint8))
    ]


def test_hand_built_collision_is_counted_as_such() -> None:
    # the second grasp's lm (28.5, 50.4) and tl (28.5, 44.4) fall on the first's pixels (7, 12) and
    # (7, 11) (lm (30, 50), tl (30, 45)); its rm (72.5, 50.4) does not ((18, 12) against (17, 12)):
    # another key, so a collision, not a duplicate
    g = [[50, 50, 40, 10, 0], [50.5, 50.4, 44, 12, 0]]
    for name in ("lmrm", "tlbr", "lere"):
        r = representation_ceiling(_one(g), name, preset="ajd", input_size=128)
        assert (r["fates"]["recovered"], r["fates"]["collision"]) == (1, 1), (name, r["fates"])
        assert r["coverage"] == 0.5 and r["round_trip"] == 1.0


def test_tlbr_loses_a_long_jaw_grasp_to_the_class_slope() -> None:
    # Cornell: 18 classes, bins of 10 deg; theta 4.9 deg off its class angle 0:
    # w' = 6 cos e - 120 sin e < 0, no rectangle of that class -> lost to angle_class; TlBrOri's
    # offset gives it back exactly
    g = [[128, 128, 6, 120, math.radians(4.9)]]
    assert angle_to_class(np.float64(g[0][4]), 18) == 9
    r = representation_ceiling(_one(g, 256), "tlbr", preset="cornell", input_size=256)
    assert r["fates"]["angle_class"] == 1 and r["coverage"] == 0.0
    r = representation_ceiling(_one(g, 256), "tlbrori", preset="cornell", input_size=256)
    assert r["fates"]["recovered"] == 1


def test_tlblbr_grouping_ambiguity_without_embeddings() -> None:
    # a: tl (40,45) bl (40,55) br (80,55); b: tl (50,45) bl (50,55) br (70,55). Without embeddings
    # (tl_a, bl_a, br_b) is a right-angled triplet of the class too, and comes first in peak order:
    # greedy grouping takes it and (tl_b, bl_b, br_a); neither grasp's own triplet is decoded
    g = [[60, 50, 40, 10, 0], [60, 50, 20, 10, 0]]
    r = representation_ceiling(_one(g), "tlblbr", preset="ajd", input_size=128, group="geometry")
    assert r["fates"]["grouping"] == 2 and r["false_groups"] == 2
    r = representation_ceiling(_one(g), "tlblbr", preset="ajd", input_size=128)
    assert r["fates"]["recovered"] == 2 and r["false_groups"] == 0


def test_lere_without_masks_is_a_typed_error() -> None:
    smp = [CeilingSample("m", np.array([[50, 50, 20, 10, 0]], np.float32), (128, 128), None)]
    with pytest.raises(MaskRequiredError) as exc:
        representation_ceiling(smp, "lere", preset="ajd", input_size=128)
    assert exc.value.kind == "mask_required" and "N/A" in str(exc.value)
    with pytest.raises(MaskRequiredError):
        LeRe().encode(smp[0].grasps, S)


# --- real samples -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real(samples: Path, tmp_path_factory) -> dict[str, list[CeilingSample]]:
    d = tmp_path_factory.mktemp("real_reps")
    out = {}
    for fmt in ("cornell", "jacquard"):
        ingest(IngestOptions(fmt, str(samples / fmt), str(d / f"{fmt}.h5")))
        out[fmt] = d / f"{fmt}.h5"
    return out


@pytest.mark.slow
def test_lmrm_ceiling_on_real_jacquard_is_gknet_eval_oracle(real) -> None:
    store = gkdata.open_store(real["jacquard"])
    smp = samples_from_store(store)
    mine = representation_ceiling(smp, "lmrm", preset="ajd")
    today = evaluate_oracle(store, height=mine["height"])
    assert mine["top1"] == today["top1_accuracy"]
    assert mine["kept"] == today["kept_grasps"] == 263  # tests/test_oracle.py's measured count
    # every annotation is recovered but the 5 distinct collisions and their 13 jaw-size repeats
    assert mine["fates"]["collision"] == 18 and mine["fates"]["recovered"] == 941 - 18


def test_lere_on_real_cornell_is_not_available(real) -> None:
    smp = samples_from_store(gkdata.open_store(real["cornell"]))
    assert len(smp) == 15 and all(s.mask is None for s in smp)
    with pytest.raises(MaskRequiredError):
        representation_ceiling(smp, "lere", preset="cornell")


# --- gkdata render-gt --representation -------------------------------------------------------------


def test_render_gt_representation_writes_its_own_derived_group(tmp_path: Path) -> None:
    import json

    from click.testing import CliRunner
    from factories import write_jacquard

    from gkcli.gkdata_cli import cli
    from gkdata.geometry import affine_grasps
    from gkdata.store import read_derived, validate_store

    write_jacquard(tmp_path / "src", 2, 2, size=200, seed=51)
    store = tmp_path / "j.h5"
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(store)))
    runner = CliRunner()
    assert runner.invoke(cli, ["render-gt", str(store), "--input-size", "128"]).exit_code == 0
    r = runner.invoke(
        cli, ["render-gt", str(store), "--input-size", "128", "--representation", "tlblbr", "--json"]
    )
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    s = gkdata.open_store(store)
    arrays, attrs = read_derived(s, "targets_tlblbr")
    assert read_derived(s, "targets") is not None  # LmRm's group is still there
    n = sum(len(s[k].grasps) for k in s.keys)
    c = summary
    assert c["grasps"] == n == c["kept"] + c["duplicate"] + c["collision"] + c["outside"] + c["no_edge"]
    assert attrs["keypoints"] == ["tl", "bl", "br"] and len(arrays["grasp_index"]) == c["kept"] > 0
    # the stored keypoints rebuild the letterboxed annotations (pixel + offset, times the stride)
    rep, W = get_representation("tlblbr"), 128 // 4
    for i, k in enumerate(arrays["keys"]):
        a, b = arrays["offsets"][i], arrays["offsets"][i + 1]
        y, x = np.divmod(arrays["pixel_index"][a:b], W)
        pts = (np.stack([x, y], -1) + arrays["keypoint_offset"][a:b]) * 4.0
        g, ok = rep.rebuild(pts, arrays["classes"][a:b], {}, num_classes=36, h=1.0)
        want = affine_grasps(s[str(k)].grasps, arrays["matrix"][i])[arrays["grasp_index"][a:b]]
        assert ok.all() and np.allclose(g[:, :4], want[:, :4], atol=1e-3)
    validate_store(store)


def test_render_gt_lere_on_a_store_without_masks_is_one_line_exit_2(tmp_path: Path) -> None:
    from click.testing import CliRunner
    from factories import write_cornell

    from gkcli.gkdata_cli import cli

    write_cornell(tmp_path / "src", 2)
    store = tmp_path / "c.h5"
    ingest(IngestOptions("cornell", str(tmp_path / "src"), str(store)))
    r = CliRunner().invoke(cli, ["render-gt", str(store), "--representation", "lere"])
    assert r.exit_code == 2, r.output
    assert len(r.stderr.strip().splitlines()) == 1 and "mask" in r.stderr and "N/A" in r.stderr
    assert "Traceback" not in r.output


def test_numpy_lmrm_decoder_agrees_with_gknet_decode_on_oracle_maps(synth) -> None:
    # two implementations of one grouping (the numpy one has no centre check: on oracle maps the
    # centre check rejects no true pair): the same set of (lm, rm) pairs out of the same targets
    s, p = RenderSettings((128, 128), 36, 4), PRESETS["ajd"]
    rep = LmRm(tau_orient=p.tau_orient)
    for smp in synth[:8]:
        enc = rep.encode(smp.grasps, s)
        mine = rep.decode(rep.oracle_maps(enc), num_classes=36, stride=4, h=4.0, rho_embed=p.rho_embed)
        with torch.no_grad():
            out = decode(oracle_outputs([enc.targets]), p, h=4.0)
        theirs = lmrm_torch.decoded_to_keypoints(out, 0, enc)
        assert len(mine.grasps) == len(theirs.grasps) == enc.num_kept
        assert sorted(map(tuple, mine.pixels.tolist())) == sorted(map(tuple, theirs.pixels.tolist()))
        a = mine.grasps[np.lexsort(mine.pixels.T)]
        b = theirs.grasps[np.lexsort(theirs.pixels.T)]
        assert np.allclose(a, b, atol=1e-3)


# --- heads and loss terms -------------------------------------------------------------------------


def test_heads_of_lmrm_are_gknets_heads() -> None:
    from gknet.models.heads import gknet_heads
    from gknet.representations.losses import representation_heads

    assert representation_heads("lmrm", 36) == gknet_heads(36)
    assert set(representation_heads("tlblbr", 18)) == {
        f"{k}{s}" for k in ("tl", "bl", "br") for s in ("", "_reg", "_tag")
    }


def test_p_keypoint_embedding_losses_are_gknets_for_two() -> None:
    from gknet.losses import embedding_losses
    from gknet.representations.losses import embedding_losses_p

    g = torch.Generator().manual_seed(0)
    lt, rt = torch.randn(3, 1, 8, 8, generator=g), torch.randn(3, 1, 8, 8, generator=g)
    li, ri = torch.randint(0, 64, (3, 5), generator=g), torch.randint(0, 64, (3, 5), generator=g)
    mask = torch.tensor([[1, 1, 1, 0, 0], [1, 0, 0, 0, 0], [0, 0, 0, 0, 0]], dtype=torch.bool)
    want = embedding_losses(lt, rt, li, ri, mask)
    got = embedding_losses_p([lt, rt], [li, ri], mask)
    assert torch.allclose(got[0], want[0]) and torch.allclose(got[1], want[1])


def test_representation_loss_vanishes_but_for_the_focal_terms_at_its_own_targets(synth) -> None:
    from gkdata.representations.targets import representation_targets
    from gknet.representations.losses import representation_loss

    rep = get_representation("tlbrori")
    s = RenderSettings((128, 128), 36, 4)
    encs = [rep.encode(smp.grasps, s) for smp in synth[:2]]
    ts = [representation_targets(rep, e, smp.grasps, 16) for e, smp in zip(encs, synth[:2])]
    for e, t in zip(encs, ts):  # one peak of exactly 1 per kept grasp and keypoint (pixels are unique)
        assert all(int((t[k] == 1).sum()) == e.num_kept for k in ("tl", "br"))
    tgt = {k: torch.from_numpy(np.stack([t[k] for t in ts])) for k in ts[0]}
    out: dict[str, torch.Tensor] = {}
    for k in ("tl", "br"):
        p = tgt[k].clamp(1e-4, 1 - 1e-4)
        out[k] = torch.log(p / (1 - p))
        out[f"{k}_reg"] = torch.zeros(2, 2, 32, 32)
        out[f"{k}_tag"] = torch.zeros(2, 1, 32, 32)
        out[f"{k}_ori"] = torch.zeros(2, 1, 32, 32)
        for b in range(2):
            m = tgt["mask"][b]
            y, x = np.divmod(tgt[f"{k}_index"][b][m].numpy(), 32)
            out[f"{k}_reg"][b, :, y, x] = tgt[f"{k}_offset"][b][m].T
            out[f"{k}_tag"][b, 0, y, x] = 10.0 * torch.arange(1, int(m.sum()) + 1, dtype=torch.float32)
            out[f"{k}_ori"][b, 0, y, x] = tgt[f"{k}_ori"][b][m]
    total, parts = representation_loss(rep, out, tgt)
    for k in ("off_tl", "off_br", "ori_tl", "ori_br", "pull", "push"):
        assert parts[k] == pytest.approx(0.0, abs=1e-6), k
    zero = {k: torch.zeros_like(v, requires_grad=True) for k, v in out.items()}
    worse, _ = representation_loss(rep, zero, tgt)
    worse.backward()
    assert float(worse.detach()) > float(total) and all(torch.isfinite(v.grad).all() for v in zero.values())
