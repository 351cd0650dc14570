"""GKNet losses: hand-computed focal / pull / push / offset values, empty and one-grasp images,
consistency with the rendered ground truth, gradients to every head, and a tiny overfit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gkdata.render import RenderSettings, pad_targets, render_targets
from gknet.losses import embedding_losses, focal_loss, gknet_loss, offset_loss, stack_targets
from gknet.models import build_model
from gknet.oracle import oracle_outputs

C = 18


def _logit(p: float) -> float:
    return math.log(p / (1 - p))


# --------------------------------------------------------------------------------------------
# focal loss
# --------------------------------------------------------------------------------------------


def test_focal_loss_hand_computed() -> None:
    # pixels: a positive predicted 0.5, a Gaussian shoulder (y = 0.5) predicted 0.5, a background
    # pixel predicted 0.25
    logits = torch.tensor([0.0, 0.0, _logit(0.25)]).reshape(1, 1, 1, 3)
    target = torch.tensor([1.0, 0.5, 0.0]).reshape(1, 1, 1, 3)
    pos = (1 - 0.5) ** 2 * math.log(0.5)
    neg = (1 - 0.5) ** 4 * 0.5**2 * math.log(0.5) + (1 - 0.0) ** 4 * 0.25**2 * math.log(0.75)
    expected = -(pos + neg) / 1
    assert focal_loss(logits, target).item() == pytest.approx(expected, rel=1e-6)
    assert expected == pytest.approx(0.20210, abs=1e-5)


def test_focal_loss_normalised_by_positives_over_the_batch() -> None:
    logits = torch.zeros(2, 1, 1, 2)
    target = torch.tensor([[1.0, 0.0], [1.0, 0.0]]).reshape(2, 1, 1, 2)
    per_pos = -(0.25 * math.log(0.5))
    per_neg = -(0.25 * math.log(0.5))
    assert focal_loss(logits, target).item() == pytest.approx((2 * per_pos + 2 * per_neg) / 2, rel=1e-6)


def test_focal_loss_without_positives_is_the_negative_term() -> None:
    logits = torch.tensor([_logit(0.1), _logit(0.2)]).reshape(1, 1, 1, 2)
    target = torch.tensor([0.0, 0.75]).reshape(1, 1, 1, 2)
    expected = -(0.1**2 * math.log(0.9) + 0.25**4 * 0.2**2 * math.log(0.8))
    got = focal_loss(logits, target)
    assert torch.isfinite(got)
    assert got.item() == pytest.approx(expected, rel=1e-6)


def test_focal_loss_matches_clamped_sigmoid_form_and_stays_finite() -> None:
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 5, 5) * 2  # inside the clamp range (|logit| < 9.2)
    target = torch.rand(2, 3, 5, 5) * 0.9
    target[0, 1, 2, 2] = 1.0
    target[1, 0, 0, 4] = 1.0
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)  # CenterNet's form, same values in range
    pos = target.eq(1)
    ref = -((1 - p) ** 2 * p.log() * pos).sum() - ((1 - target) ** 4 * p**2 * (1 - p).log() * ~pos).sum()
    assert focal_loss(logits, target).item() == pytest.approx((ref / 2).item(), rel=1e-5)
    extreme = torch.tensor([-200.0, 200.0]).reshape(1, 1, 1, 2)
    loss = focal_loss(extreme.requires_grad_(), torch.tensor([1.0, 0.0]).reshape(1, 1, 1, 2))
    loss.backward()
    assert torch.isfinite(loss) and loss.item() > 100


# --------------------------------------------------------------------------------------------
# embeddings and offsets
# --------------------------------------------------------------------------------------------


def _tag_maps(values_l: list[float], values_r: list[float], w: int = 8) -> tuple[torch.Tensor, ...]:
    """One image; grasp k has lm at flat index k and rm at index w + k."""
    lm_tag = torch.zeros(1, 1, 4, w)
    rm_tag = torch.zeros(1, 1, 4, w)
    k = len(values_l)
    lm_index = torch.arange(k)[None]
    rm_index = (w + torch.arange(k))[None]
    lm_tag.view(-1)[:k] = torch.tensor(values_l)
    rm_tag.view(-1)[w : w + k] = torch.tensor(values_r)
    return lm_tag, rm_tag, lm_index, rm_index, torch.ones(1, k, dtype=torch.bool)


def test_pull_and_push_hand_computed() -> None:
    # grasp A: e_l = 0, e_r = 0.4 (mean 0.2); grasp B: 1.0, 1.0 (mean 1.0)
    pull, push = embedding_losses(*_tag_maps([0.0, 1.0], [0.4, 1.0]))
    assert pull.item() == pytest.approx((0.2**2 + 0.2**2 + 0 + 0) / 2, rel=1e-6)  # 0.04
    assert push.item() == pytest.approx(2 * (1 - 0.8) / (2 * 1), rel=1e-6)  # 0.2
    # means 2 apart: beyond the margin, no push
    _, far = embedding_losses(*_tag_maps([0.0, 2.0], [0.0, 2.0]))
    assert far.item() == 0.0


def test_push_over_three_grasps() -> None:
    # means 0, 0.5, 3: pairs (0, 0.5) -> 0.5 each way, the others 0; N (N - 1) = 6
    _, push = embedding_losses(*_tag_maps([0.0, 0.5, 3.0], [0.0, 0.5, 3.0]))
    assert push.item() == pytest.approx(2 * 0.5 / 6, rel=1e-6)


def test_embedding_losses_one_and_zero_grasps() -> None:
    pull, push = embedding_losses(*_tag_maps([0.0], [1.0]))
    assert pull.item() == pytest.approx(0.5, rel=1e-6)  # (0.5^2 + 0.5^2) / 1
    assert push.item() == 0.0
    lm_tag, rm_tag, li, ri, _ = _tag_maps([0.0], [1.0])
    pull0, push0 = embedding_losses(lm_tag, rm_tag, li, ri, torch.zeros(1, 1, dtype=torch.bool))
    assert pull0.item() == 0.0 and push0.item() == 0.0


def test_embedding_batch_reduction_ignores_empty_images() -> None:
    one = _tag_maps([0.0, 1.0], [0.4, 1.0])
    lm_tag = torch.cat([one[0], torch.randn_like(one[0])])
    rm_tag = torch.cat([one[1], torch.randn_like(one[1])])
    li, ri = one[2].repeat(2, 1), one[3].repeat(2, 1)
    mask = torch.tensor([[True, True], [False, False]])
    pull, push = embedding_losses(lm_tag, rm_tag, li, ri, mask)
    assert pull.item() == pytest.approx(0.04, rel=1e-5) and push.item() == pytest.approx(0.2, rel=1e-5)
    mask2 = torch.tensor([[True, True], [True, True]])
    lm_tag[1], rm_tag[1] = one[0][0], one[1][0]
    pull_s, push_s = embedding_losses(lm_tag, rm_tag, li, ri, mask2, reduction="sum")
    assert pull_s.item() == pytest.approx(0.08, rel=1e-5) and push_s.item() == pytest.approx(0.4, rel=1e-5)


def test_offset_loss_hand_computed() -> None:
    reg = torch.zeros(1, 2, 2, 4)
    reg[0, 0, 1, 2] = 0.5  # x offset at (x=2, y=1): flat 1 * 4 + 2 = 6
    reg[0, 1, 1, 2] = 3.0  # y offset
    index = torch.tensor([[6, 0]])
    target = torch.tensor([[[0.0, 1.0], [0.9, 0.9]]])
    mask = torch.tensor([[True, False]])
    # smooth L1: |0.5| < 1 -> 0.5 * 0.25 = 0.125; |2| -> 2 - 0.5 = 1.5; one valid keypoint
    assert offset_loss(reg, index, target, mask).item() == pytest.approx(1.625, rel=1e-6)
    assert offset_loss(reg, index, target, torch.zeros_like(mask)).item() == 0.0


# --------------------------------------------------------------------------------------------
# the total, with real rendered targets
# --------------------------------------------------------------------------------------------

SIZE = 128
SETTINGS = RenderSettings((SIZE, SIZE), C, 4)


def _grasps() -> np.ndarray:
    return np.array([[40, 50, 30, 10, 0.3], [90, 80, 24, 10, -1.0], [64, 100, 36, 12, 1.2]], np.float32)


def _targets(grasp_sets: list[np.ndarray], max_grasps: int = 8) -> tuple[list, dict[str, torch.Tensor]]:
    rendered = [render_targets(g, SETTINGS) for g in grasp_sets]
    return rendered, stack_targets([pad_targets(t, max_grasps) for t in rendered])


def test_stack_targets_dtypes_and_shapes() -> None:
    _, t = _targets([_grasps(), np.zeros((0, 5), np.float32)])
    assert t["lm"].shape == (2, C, 32, 32) and t["lm"].dtype == torch.float32
    assert t["ct"].shape == (2, 1, 32, 32)
    assert t["lm_index"].shape == (2, 8) and t["lm_index"].dtype == torch.int64
    assert t["lm_offset"].shape == (2, 8, 2)
    assert t["mask"].dtype == torch.bool and t["mask"].sum().item() == 3


def test_oracle_outputs_have_zero_embedding_and_offset_loss() -> None:
    """Outputs built from the ground truth (exact offsets, tags 10 apart) at the rendered indices:
    pins the index convention (y * W + x) and offset channels (x, y) shared with the decoder."""
    rendered, t = _targets([_grasps()])
    out = oracle_outputs(rendered)
    total, parts = gknet_loss(out, t)
    assert rendered[0].num_kept == 3
    assert parts["pull"] == 0.0 and parts["push"] == 0.0
    assert parts["offset_lm"] == pytest.approx(0.0, abs=1e-7) and parts["offset_rm"] == pytest.approx(
        0.0, abs=1e-7
    )
    random = {k: torch.randn_like(v) for k, v in out.items()}
    _, rparts = gknet_loss(random, t)
    assert rparts["offset_lm"] > 0.01 and rparts["focal_lm"] > parts["focal_lm"]
    assert parts["total"] == pytest.approx(sum(v for k, v in parts.items() if k != "total"), rel=1e-6)


def _zero_outputs(b: int, *, requires_grad: bool = False) -> dict[str, torch.Tensor]:
    shapes = {"lm": C, "rm": C, "ct": 1, "lm_tag": 1, "rm_tag": 1, "lm_reg": 2, "rm_reg": 2}
    return {
        k: torch.full((b, c, 32, 32), -2.19 if k in ("lm", "rm", "ct") else 0.0, requires_grad=requires_grad)
        for k, c in shapes.items()
    }


def test_image_without_grasps_batch_size_one() -> None:
    _, t = _targets([np.zeros((0, 5), np.float32)])
    out = _zero_outputs(1, requires_grad=True)
    total, parts = gknet_loss(out, t)
    assert math.isfinite(parts["total"])
    for k in ("pull", "push", "offset_lm", "offset_rm"):
        assert parts[k] == 0.0, k
    p = 1 / (1 + math.exp(2.19))
    neg_pixel = -(p**2) * math.log(1 - p)
    assert parts["focal_lm"] == pytest.approx(C * 32 * 32 * neg_pixel, rel=1e-4)
    assert parts["focal_ct"] == pytest.approx(32 * 32 * neg_pixel, rel=1e-4)
    total.backward()
    assert all(torch.isfinite(v.grad).all() for v in out.values())


def test_one_grasp_and_mixed_batch_are_finite() -> None:
    _, t = _targets([_grasps()[:1], np.zeros((0, 5), np.float32)])
    _, parts = gknet_loss(_zero_outputs(2), t)
    assert parts["push"] == 0.0 and parts["pull"] == 0.0  # equal tags (all 0)
    assert all(math.isfinite(v) for v in parts.values())
    assert parts["offset_lm"] > 0  # targets in [0, 1), predictions 0


def test_ct_offset_term_when_the_network_has_the_head() -> None:
    _, t = _targets([_grasps()])
    out = _zero_outputs(1)
    out["ct_reg"] = torch.zeros(1, 2, 32, 32)
    _, parts = gknet_loss(out, t)
    assert parts["offset_ct"] > 0
    _, without = gknet_loss(_zero_outputs(1), t)
    assert "offset_ct" not in without
    assert parts["total"] == pytest.approx(without["total"] + parts["offset_ct"], rel=1e-6)


def test_shape_mismatch_is_a_clear_error() -> None:
    _, t = _targets([_grasps()])
    out = _zero_outputs(1)
    out["lm"] = torch.zeros(1, 36, 32, 32)
    with pytest.raises(ValueError, match="'lm'"):
        gknet_loss(out, t)


def test_gradient_reaches_every_head_and_the_backbone() -> None:
    torch.manual_seed(0)
    model = build_model("dla34-tiny", C)
    _, t = _targets([_grasps(), _grasps()[1:]])
    total, _ = gknet_loss(model(torch.randn(2, 3, SIZE, SIZE)), t)
    total.backward()
    for name, head in model.heads.items():
        for pname, p in head.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, f"{name}.{pname}"
    assert model.base.base_layer[0].weight.grad.abs().sum() > 0
    assert model.neck.ida_up.up_2.weight.grad.abs().sum() > 0
    assert model.non_local.out_bn.weight.grad.abs().sum() > 0  # starts at zero but learns
    assert all(p.grad is not None for p in model.parameters())  # no dead parameters


def test_tiny_overfit_one_image() -> None:
    torch.manual_seed(0)
    model = build_model("dla34-tiny", C)
    _, t = _targets([_grasps()])
    x = torch.randn(1, 3, SIZE, SIZE)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = last = None
    for _ in range(40):
        total, parts = gknet_loss(model(x), t)
        opt.zero_grad()
        total.backward()
        opt.step()
        first = parts["total"] if first is None else first
        last = parts["total"]
    assert last < first / 4, (first, last)
