"""Heads and loss terms of a representation (paper eq. "training_loss" generalised to P keypoints).

Heads: :meth:`gkdata.representations.Representation.channels` (per keypoint C class channels, a
2-channel offset, a 1-channel embedding, any extra channel; LmRm adds ``ct``), so
``representation_heads("lmrm", C)`` equals :func:`gknet.models.heads.gknet_heads` (C).

Loss: for each keypoint ``name`` the focal loss of its heatmap and the smooth-L1 offset loss at its
kept pixels (:func:`gknet.losses.focal_loss`, :func:`gknet.losses.offset_loss`); pull / push of the
associative embeddings over the P keypoints of each grasp (pull = (1/N) sum_k sum_p (e_pk - e_k)^2
with e_k the mean of the grasp's P embeddings; push = 1/(N(N-1)) sum_{k != j} max(0, 1 - |e_k -
e_j|); for P = 2 exactly :func:`gknet.losses.embedding_losses`); and for each extra channel
(TlBrOri's ``ori``) the smooth-L1 loss at the keypoint pixels, divided by the valid keypoints. Weights
1, as the paper's. ``targets``: :func:`gkdata.representations.targets.representation_targets`
stacked along a batch axis (as tensors).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F

from gkdata.representations import Representation, get_representation
from gknet.losses import focal_loss, offset_loss

__all__ = ["representation_heads", "representation_loss", "embedding_losses_p"]


def representation_heads(name: str, num_classes: int) -> dict[str, int]:
    """The heads of representation ``name``: map name -> channels."""
    return get_representation(name).channels(num_classes)


def _gather(fmap: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    b, d, h, w = fmap.shape
    idx = index.long().clamp(0, h * w - 1)
    return fmap.reshape(b, d, h * w).gather(2, idx[:, None, :].expand(b, d, idx.shape[1])).transpose(1, 2)


def embedding_losses_p(
    tags: list[torch.Tensor], indices: list[torch.Tensor], mask: torch.Tensor, *, margin: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pull and push over P keypoints (module docstring): ``tags`` P maps (B, 1, H, W),
    ``indices`` P (B, K) flat indices, ``mask`` (B, K). Mean over the images that contribute."""
    e = torch.stack([_gather(t.float(), i)[..., 0] for t, i in zip(tags, indices)], -1)  # (B, K, P)
    m = mask.bool()
    mf = m.to(e.dtype)
    n = mf.sum(1)
    mean = e.mean(-1)
    pull_img = (((e - mean[..., None]) ** 2).sum(-1) * mf).sum(1) / n.clamp(min=1)
    pair = m[:, :, None] & m[:, None, :] & ~torch.eye(m.shape[1], dtype=torch.bool, device=m.device)[None]
    hinge = F.relu(margin - (mean[:, :, None] - mean[:, None, :]).abs())
    push_img = (hinge * pair.to(hinge.dtype)).sum((1, 2)) / (n * (n - 1)).clamp(min=1)
    has_pull, has_push = (n >= 1).to(e.dtype), (n >= 2).to(e.dtype)
    pull = (pull_img * has_pull).sum() / has_pull.sum().clamp(min=1)
    push = (push_img * has_push).sum() / has_push.sum().clamp(min=1)
    return pull, push


def representation_loss(
    rep: Representation | str, outputs: Mapping[str, torch.Tensor], targets: Mapping[str, torch.Tensor]
) -> tuple[torch.Tensor, dict[str, float]]:
    """The total loss of representation ``rep`` and its components (module docstring)."""
    r = get_representation(rep) if isinstance(rep, str) else rep
    mask = targets["mask"]
    parts: dict[str, torch.Tensor] = {}
    for kp in r.keypoints:
        n = kp.name
        parts[f"det_{n}"] = focal_loss(outputs[n], targets[n])
        parts[f"off_{n}"] = offset_loss(
            outputs[f"{n}_reg"], targets[f"{n}_index"], targets[f"{n}_offset"], mask
        )
        for e in kp.extras:
            pred = _gather(outputs[f"{n}_{e}"].float(), targets[f"{n}_index"])[..., 0]
            per = F.smooth_l1_loss(pred, targets[f"{n}_{e}"].to(pred.dtype), reduction="none", beta=1.0)
            parts[f"{e}_{n}"] = (per * mask.to(pred.dtype)).sum() / mask.sum().clamp(min=1).to(pred.dtype)
    pull, push = embedding_losses_p(
        [outputs[f"{k.name}_tag"] for k in r.keypoints],
        [targets[f"{k.name}_index"] for k in r.keypoints],
        mask,
    )
    parts["pull"], parts["push"] = pull, push
    total = torch.stack(list(parts.values())).sum()
    return total, {k: float(v.detach()) for k, v in parts.items()}
