"""GKNet's training objective (paper eq. "training_loss", weights alpha = beta = gamma = 1):

    L = L_det(lm) + L_det(rm) + L_det(ct) + alpha L_pull + beta L_push + gamma (L_off(lm) + L_off(rm))

Inputs
------
``outputs``: the network's dict (:mod:`gknet.models`): ``lm``, ``rm`` (B, C, H, W) and ``ct``
(B, 1, H, W) logits; ``lm_tag``, ``rm_tag`` (B, 1, H, W); ``lm_reg``, ``rm_reg`` (B, 2, H, W)
offsets, channel 0 = x, 1 = y (heatmap pixels). An optional ``ct_reg`` (B, 2, H, W) adds a centre
offset term (GKNet's release trains one; the decoder never reads it).

``targets``: :func:`gkdata.render.pad_targets` outputs stacked along a batch axis (see
:func:`stack_targets`), K = ``max_grasps``: heatmaps ``lm``, ``rm`` (B, C, H, W), ``ct``
(B, 1, H, W) in [0, 1] with peaks of exactly 1; ``lm_offset``, ``rm_offset``, ``ct_offset``
(B, K, 2) float, (x, y) in [0, 1); ``lm_index``, ``rm_index``, ``ct_index`` (B, K) int64 flat
spatial index ``y * W + x``; ``mask`` (B, K) bool, the valid slots (a kept grasp each). Slot k of
``lm_*`` and ``rm_*`` is the same grasp: that pairing is what the embedding losses use.

Terms
-----
* Focal loss (CornerNet's variant, alpha 2, beta 4), per heatmap, summed over the batch and
  divided by the batch's number of positives (pixels whose target is exactly 1); with no positive
  the negative term alone (CenterNet). Computed from logits with ``logsigmoid``: stable, with
  gradients everywhere (CenterNet clamps the sigmoid to [1e-4, 1 - 1e-4] instead, which stops the
  gradient of confident pixels; below the clamp the two agree).
* Pull / push (associative embedding, CornerNet, margin 1), per image as the paper writes them:
  pull = (1/N) sum_k [(e_lk - e_k)^2 + (e_rk - e_k)^2] with e_k the pair mean; push =
  1/(N(N-1)) sum_{k != j} max(0, 1 - |e_k - e_j|). An image contributes to pull when N >= 1 and to
  push when N >= 2; the batch value is the mean over contributing images (``embedding_reduction=
  "mean"``) or their sum (``"sum"``, CornerNet's code, which scales with the batch size).
* Offsets: smooth L1 (beta 1) between the offset map read at each valid keypoint's flat index and
  its target, summed over x and y and divided by the batch's number of valid keypoints (CornerNet).

Everything is finite for batch size 1, for images whose ground truth kept no grasp (all terms but
the negative focal part are exactly 0) and for one-grasp images (push 0).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["LossWeights", "focal_loss", "embedding_losses", "offset_loss", "gknet_loss", "stack_targets"]

#: the batch fields the loss reads (the training step moves these to the device)
TARGET_KEYS = (
    "lm",
    "rm",
    "ct",
    "lm_offset",
    "rm_offset",
    "ct_offset",
    "lm_index",
    "rm_index",
    "ct_index",
    "mask",
)


@dataclass(frozen=True)
class LossWeights:
    """Weights of eq. training_loss; the paper uses 1 for all (raising them did not help)."""

    det: float = 1.0
    center: float = 1.0
    pull: float = 1.0
    push: float = 1.0
    offset: float = 1.0


def focal_loss(
    logits: torch.Tensor, target: torch.Tensor, *, alpha: float = 2.0, beta: float = 4.0
) -> torch.Tensor:
    """CornerNet's penalty-reduced focal loss on a heatmap.

    Args:
        logits: (B, C, H, W) raw network output.
        target: (B, C, H, W) ground truth in [0, 1]; positives are pixels equal to 1.
    Returns:
        scalar: -(sum of the positive and negative terms) / max(1, number of positives).
    """
    if logits.shape != target.shape:
        raise ValueError(
            f"heatmap logits {tuple(logits.shape)} and target {tuple(target.shape)} differ in shape"
        )
    x = logits.float()
    y = target.to(x.dtype)
    pos = y.eq(1)
    p = torch.sigmoid(x)
    log_p = F.logsigmoid(x)
    log_1mp = F.logsigmoid(-x)
    pos_term = torch.where(pos, (1 - p) ** alpha * log_p, torch.zeros_like(x))
    neg_term = torch.where(pos, torch.zeros_like(x), (1 - y) ** beta * p**alpha * log_1mp)
    num_pos = pos.sum().clamp(min=1).to(x.dtype)
    return -(pos_term.sum() + neg_term.sum()) / num_pos


def _gather_flat(fmap: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """fmap (B, D, H, W), index (B, K) flat y * W + x -> (B, K, D)."""
    b, d, h, w = fmap.shape
    idx = index.long().clamp(0, h * w - 1)  # padded slots hold 0; masked out by the callers
    return fmap.reshape(b, d, h * w).gather(2, idx[:, None, :].expand(b, d, idx.shape[1])).transpose(1, 2)


def embedding_losses(
    lm_tag: torch.Tensor,
    rm_tag: torch.Tensor,
    lm_index: torch.Tensor,
    rm_index: torch.Tensor,
    mask: torch.Tensor,
    *,
    margin: float = 1.0,
    reduction: str = "mean",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Associative-embedding pull and push losses (paper eqs. loss_pull, loss_push).

    Args:
        lm_tag, rm_tag: (B, 1, H, W) embedding maps.
        lm_index, rm_index: (B, K) flat indices of each grasp's keypoints; mask (B, K) valid slots.
        margin: the push margin (1).
        reduction: ``mean`` over contributing images (default) or ``sum`` (CornerNet's code).
    Returns:
        (pull, push) scalars.
    """
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
    el = _gather_flat(lm_tag.float(), lm_index)[..., 0]  # (B, K)
    er = _gather_flat(rm_tag.float(), rm_index)[..., 0]
    m = mask.bool()
    mf = m.to(el.dtype)
    n = mf.sum(1)  # (B,) grasps per image
    mean = (el + er) / 2
    pull_img = (((el - mean) ** 2 + (er - mean) ** 2) * mf).sum(1) / n.clamp(min=1)
    pair = m[:, :, None] & m[:, None, :] & ~torch.eye(m.shape[1], dtype=torch.bool, device=m.device)[None]
    hinge = F.relu(margin - (mean[:, :, None] - mean[:, None, :]).abs())
    push_img = (hinge * pair.to(hinge.dtype)).sum((1, 2)) / (n * (n - 1)).clamp(min=1)
    if reduction == "sum":
        return pull_img.sum(), push_img.sum()
    has_pull = (n >= 1).to(el.dtype)
    has_push = (n >= 2).to(el.dtype)
    pull = (pull_img * has_pull).sum() / has_pull.sum().clamp(min=1)
    push = (push_img * has_push).sum() / has_push.sum().clamp(min=1)
    return pull, push


def offset_loss(
    reg: torch.Tensor, index: torch.Tensor, target: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """Smooth-L1 offset loss (paper eq. loss_offset) at the valid keypoints.

    Args:
        reg: (B, 2, H, W) predicted offsets (x, y); index (B, K) flat indices; target (B, K, 2)
            offsets (x, y); mask (B, K) valid slots.
    Returns:
        scalar: sum over valid keypoints and both coordinates / max(1, valid keypoints).
    """
    pred = _gather_flat(reg.float(), index)  # (B, K, 2)
    mf = mask.to(pred.dtype)[..., None]
    per = F.smooth_l1_loss(pred, target.to(pred.dtype), reduction="none", beta=1.0) * mf
    return per.sum() / mask.sum().clamp(min=1).to(pred.dtype)


def _check(outputs: Mapping[str, torch.Tensor], targets: Mapping[str, torch.Tensor]) -> None:
    missing_o = [k for k in ("lm", "rm", "ct", "lm_tag", "rm_tag", "lm_reg", "rm_reg") if k not in outputs]
    needed = [k for k in TARGET_KEYS if not k.startswith("ct_")] + (
        ["ct_offset", "ct_index"] if "ct_reg" in outputs else []
    )
    missing_t = [k for k in needed if k not in targets]
    if missing_o or missing_t:
        raise KeyError(f"gknet_loss: missing outputs {missing_o} / targets {missing_t}")
    for k in ("lm", "rm", "ct"):
        if tuple(outputs[k].shape) != tuple(targets[k].shape):
            raise ValueError(
                f"gknet_loss: output {k!r} has shape {tuple(outputs[k].shape)}, its target "
                f"{tuple(targets[k].shape)} (same num_classes, input size and stride?)"
            )
    b, kk = targets["mask"].shape
    for k in ("lm_index", "rm_index"):
        if tuple(targets[k].shape) != (b, kk):
            raise ValueError(
                f"gknet_loss: target {k!r} has shape {tuple(targets[k].shape)}, expected {(b, kk)}"
            )


def gknet_loss(
    outputs: Mapping[str, torch.Tensor] | Sequence[Mapping[str, torch.Tensor]],
    targets: Mapping[str, torch.Tensor],
    *,
    weights: LossWeights = LossWeights(),
    embedding_reduction: str = "mean",
) -> tuple[torch.Tensor, dict[str, float]]:
    """The total training loss and its components.

    Args:
        outputs: the network's maps (module docstring), or a list of them, one per stack of a
            stacked hourglass in training mode: then every term is the mean over the stacks (the
            release's ``loss / num_stacks`` summed over stacks).
        targets: stacked :func:`gkdata.render.pad_targets` arrays as tensors (:func:`stack_targets`),
            on the outputs' device.
        weights: term weights (all 1, the paper's).
        embedding_reduction: see :func:`embedding_losses`.
    Returns:
        ``(total, parts)``: the scalar to back-propagate and a dict of detached floats
        ``focal_lm``, ``focal_rm``, ``focal_ct``, ``pull``, ``push``, ``offset_lm``, ``offset_rm``
        (``offset_ct`` when ``outputs`` has ``ct_reg``) and ``total``.
    """
    if not isinstance(outputs, Mapping):
        per_stack = [
            gknet_loss(o, targets, weights=weights, embedding_reduction=embedding_reduction) for o in outputs
        ]
        if not per_stack:
            raise ValueError("gknet_loss: an empty list of stack outputs")
        n = len(per_stack)
        return (
            sum(t for t, _ in per_stack) / n,  # type: ignore[return-value]
            {k: sum(p[k] for _, p in per_stack) / n for k in per_stack[0][1]},
        )
    _check(outputs, targets)
    mask = targets["mask"].bool()
    parts: dict[str, torch.Tensor] = {
        "focal_lm": focal_loss(outputs["lm"], targets["lm"]),
        "focal_rm": focal_loss(outputs["rm"], targets["rm"]),
        "focal_ct": focal_loss(outputs["ct"], targets["ct"]),
    }
    parts["pull"], parts["push"] = embedding_losses(
        outputs["lm_tag"],
        outputs["rm_tag"],
        targets["lm_index"],
        targets["rm_index"],
        mask,
        reduction=embedding_reduction,
    )
    parts["offset_lm"] = offset_loss(outputs["lm_reg"], targets["lm_index"], targets["lm_offset"], mask)
    parts["offset_rm"] = offset_loss(outputs["rm_reg"], targets["rm_index"], targets["rm_offset"], mask)
    total = (
        weights.det * (parts["focal_lm"] + parts["focal_rm"])
        + weights.center * parts["focal_ct"]
        + weights.pull * parts["pull"]
        + weights.push * parts["push"]
        + weights.offset * (parts["offset_lm"] + parts["offset_rm"])
    )
    if "ct_reg" in outputs:
        parts["offset_ct"] = offset_loss(outputs["ct_reg"], targets["ct_index"], targets["ct_offset"], mask)
        total = total + weights.offset * parts["offset_ct"]
    floats = {k: float(v.detach()) for k, v in parts.items()}
    floats["total"] = float(total.detach())
    return total, floats


def stack_targets(
    padded: Sequence[Mapping[str, np.ndarray]],
    *,
    device: torch.device | str | None = None,
) -> dict[str, torch.Tensor]:
    """Batch :func:`gkdata.render.pad_targets` outputs (equal settings and ``max_grasps``) into
    tensors: heatmaps and offsets float32, indices int64, ``mask`` bool."""
    if not padded:
        raise ValueError("stack_targets: no targets")
    out: dict[str, torch.Tensor] = {}
    for k in padded[0]:
        arr = np.stack([np.asarray(p[k]) for p in padded])
        t = torch.from_numpy(arr)
        if k == "mask":
            t = t.bool()
        elif t.dtype.is_floating_point:
            t = t.float()
        else:
            t = t.long()
        out[k] = t.to(device) if device is not None else t
    return out
