"""The grouping decoder: network maps -> ranked grasps (paper Algorithm 1 + orientation filter).

Batched and vectorised in torch (no Python loop over keypoints or pairs); runs on whatever
device the maps are on.

Input: a dict of tensors (B = batch, C = orientation classes, H x W = heatmap size):
``lm``, ``rm`` (B, C, H, W) logits; ``lm_tag``, ``rm_tag`` (B, 1, H, W) embeddings;
``lm_reg``, ``rm_reg`` (B, 2, H, W) sub-pixel offsets (channel 0 = x, 1 = y, in heatmap pixels);
``ct`` (B, 1, H, W) centre logits.

Steps: sigmoid; 3x3 max-pool suppression on lm and rm; the top-k (k = 100) keypoints of each map
over C x H x W; all k x k pairs; a pair is kept when (1) both classes agree, (2)
``|e_lm - e_rm| < rho_embed``, (3) the centre score at the pair's midpoint is at least
``rho_center``, (4) both keypoint scores are at least ``min_keypoint_score`` (0.1, as GKNet's
released decoder), and (5) with the orientation filter on, the class angle
``theta1 = c pi / C - pi / 2`` and the keypoint angle ``theta2 = angle(rm - lm)`` differ (folded
mod pi) by less than ``tau_orient``. The midpoint is that of the offset-refined keypoints, floored
to a heatmap pixel: exactly the pixel the ground truth puts the centre peak on.

Ranking score (documented choice, GKNet's released one): ``(s_lm + s_rm + 0.5 s_ct) / 2.5``.

Output grasps are in input-image coordinates per CONVENTIONS.md: ``c = (lm + rm) / 2``,
``w = |rm - lm|``, ``theta = theta2`` folded into [-pi/2, pi/2), ``h`` the given evaluation height.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from gkdata.presets import DATASET_PRESETS

__all__ = ["DecodeParams", "Decoded", "PRESETS", "decode"]


@dataclass(frozen=True)
class DecodeParams:
    """Decoder thresholds (paper "Parameters"; presets in :data:`PRESETS`)."""

    num_classes: int
    rho_embed: float
    rho_center: float
    tau_orient: float
    orientation_filter: bool = True
    k: int = 100
    num_out: int = 100
    stride: int = 4
    min_keypoint_score: float = 0.1


#: Thresholds per preset; classes and stride from the one dataset table, :data:`gkdata.presets.DATASET_PRESETS`.
PRESETS: dict[str, DecodeParams] = {
    name: DecodeParams(
        num_classes=DATASET_PRESETS[name].num_classes, stride=DATASET_PRESETS[name].stride, **thresholds
    )
    for name, thresholds in {
        "cornell": {"rho_embed": 1.0, "rho_center": 0.05, "tau_orient": 0.24},
        "ajd": {"rho_embed": 0.65, "rho_center": 0.15, "tau_orient": 0.1745},
    }.items()
}


@dataclass
class Decoded:
    """Decoder output, best first. ``valid`` (B, K) marks real grasps; invalid rows are NaN.

    grasps (B, K, 5) ``(cx, cy, w, h, theta)`` input pixels; scores (B, K); lm, rm (B, K, 2)
    input pixels; classes (B, K) int64 (-1 where invalid).
    """

    grasps: torch.Tensor
    scores: torch.Tensor
    valid: torch.Tensor
    lm: torch.Tensor
    rm: torch.Tensor
    classes: torch.Tensor


def _topk(heat: torch.Tensor, k: int) -> tuple[torch.Tensor, ...]:
    b, c, h, w = heat.shape
    k = min(k, c * h * w)
    scores, inds = heat.reshape(b, -1).topk(k, dim=1)
    cls = torch.div(inds, h * w, rounding_mode="floor")
    pix = inds - cls * (h * w)
    y = torch.div(pix, w, rounding_mode="floor")
    x = pix - y * w
    return scores, cls, pix, x, y


def _gather(fmap: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    """fmap (B, D, H, W), pix (B, k) flat indices -> (B, k, D)."""
    b, d = fmap.shape[:2]
    flat = fmap.reshape(b, d, -1)
    return flat.gather(2, pix[:, None, :].expand(b, d, pix.shape[1])).transpose(1, 2)


def _fold(theta: torch.Tensor) -> torch.Tensor:
    return torch.remainder(theta + math.pi / 2, math.pi) - math.pi / 2


def decode(outputs: dict[str, torch.Tensor], params: DecodeParams, *, h: float) -> Decoded:
    """Group keypoints into grasps. ``h``: the fixed grasp height to report (input pixels)."""
    lm = torch.sigmoid(outputs["lm"].float())
    rm = torch.sigmoid(outputs["rm"].float())
    ct = torch.sigmoid(outputs["ct"].float())
    B, C, H, W = lm.shape
    if C != params.num_classes:
        raise ValueError(f"lm has {C} class channels, the decoder expects {params.num_classes}")
    lm = lm * (F.max_pool2d(lm, 3, stride=1, padding=1) == lm)
    rm = rm * (F.max_pool2d(rm, 3, stride=1, padding=1) == rm)
    sl, cl, pl, xl, yl = _topk(lm, params.k)
    sr, cr, pr, xr, yr = _topk(rm, params.k)
    el = _gather(outputs["lm_tag"].float(), pl)[..., 0]
    er = _gather(outputs["rm_tag"].float(), pr)[..., 0]
    ol = _gather(outputs["lm_reg"].float(), pl)
    orr = _gather(outputs["rm_reg"].float(), pr)
    pts_l = torch.stack([xl, yl], -1).float() + ol  # (B, k, 2) heatmap coords
    pts_r = torch.stack([xr, yr], -1).float() + orr
    kl, kr = pts_l.shape[1], pts_r.shape[1]
    pl2 = pts_l[:, :, None, :].expand(B, kl, kr, 2)
    pr2 = pts_r[:, None, :, :].expand(B, kl, kr, 2)
    mid = torch.floor((pl2 + pr2) / 2)
    mx = mid[..., 0].clamp(0, W - 1).long()
    my = mid[..., 1].clamp(0, H - 1).long()
    s_ct = ct.reshape(B, -1).gather(1, (my * W + mx).reshape(B, -1)).reshape(B, kl, kr)
    d = pr2 - pl2
    theta2 = _fold(torch.atan2(d[..., 1], d[..., 0]))
    theta1 = cl.float() * (math.pi / C) - math.pi / 2
    diff = torch.abs(_fold(theta1[:, :, None] - theta2))
    ok = cl[:, :, None] == cr[:, None, :]
    ok &= torch.abs(el[:, :, None] - er[:, None, :]) < params.rho_embed
    ok &= s_ct >= params.rho_center
    ok &= (sl[:, :, None] >= params.min_keypoint_score) & (sr[:, None, :] >= params.min_keypoint_score)
    ok &= (d[..., 0] != 0) | (d[..., 1] != 0)
    if params.orientation_filter:
        ok &= diff < params.tau_orient
    score = (sl[:, :, None] + sr[:, None, :] + 0.5 * s_ct) / 2.5
    score = torch.where(ok, score, torch.full_like(score, -1.0))
    n = min(params.num_out, kl * kr)
    best, order = score.reshape(B, -1).topk(n, dim=1)
    valid = best >= 0
    R = float(params.stride)
    lm_in = pl2.reshape(B, -1, 2).gather(1, order[..., None].expand(B, n, 2)) * R
    rm_in = pr2.reshape(B, -1, 2).gather(1, order[..., None].expand(B, n, 2)) * R
    cls = cl[:, :, None].expand(B, kl, kr).reshape(B, -1).gather(1, order)
    centre = (lm_in + rm_in) / 2
    width = torch.linalg.norm(rm_in - lm_in, dim=-1)
    theta = theta2.reshape(B, -1).gather(1, order)
    grasps = torch.stack([centre[..., 0], centre[..., 1], width, torch.full_like(width, float(h)), theta], -1)
    nan = torch.tensor(float("nan"), device=grasps.device)
    grasps = torch.where(valid[..., None], grasps, nan)
    return Decoded(
        grasps=grasps,
        scores=torch.where(valid, best, nan),
        valid=valid,
        lm=torch.where(valid[..., None], lm_in, nan),
        rm=torch.where(valid[..., None], rm_in, nan),
        classes=torch.where(valid, cls, torch.full_like(cls, -1)),
    )
