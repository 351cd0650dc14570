"""Network-shaped outputs built from the ground truth itself: the ceiling of the representation.

Heatmaps become logits (probabilities clipped to [1e-4, 1 - 1e-4], as the focal loss clamps),
offsets are exact at the kept peaks, and each kept grasp gets its own embedding value (10 apart,
far beyond any rho_embed; 0 elsewhere). Decoding these with the real decoder and scoring with the
real metric measures what classes, stride, collisions and thresholds allow before any learning.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from gkdata.render import Targets

__all__ = ["oracle_outputs", "TAG_SPACING"]

TAG_SPACING = 10.0


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-4, 1 - 1e-4)
    return np.log(p / (1 - p)).astype(np.float32)


def oracle_outputs(targets: Sequence[Targets]) -> dict[str, torch.Tensor]:
    """Decoder input (B = len(targets)) from rendered targets of equal settings."""
    if not targets:
        raise ValueError("no targets")
    C, H, W = targets[0].lm.shape
    B = len(targets)
    out = {
        "lm": np.stack([_logit(t.lm) for t in targets]),
        "rm": np.stack([_logit(t.rm) for t in targets]),
        "ct": np.stack([_logit(t.ct) for t in targets]),
        "lm_tag": np.zeros((B, 1, H, W), np.float32),
        "rm_tag": np.zeros((B, 1, H, W), np.float32),
        "lm_reg": np.zeros((B, 2, H, W), np.float32),
        "rm_reg": np.zeros((B, 2, H, W), np.float32),
    }
    for b, t in enumerate(targets):
        if t.lm.shape != (C, H, W):
            raise ValueError("all targets must share one render setting")
        tags = TAG_SPACING * (np.arange(t.num_kept, dtype=np.float32) + 1)
        for side, index, offset in (("lm", t.lm_index, t.lm_offset), ("rm", t.rm_index, t.rm_offset)):
            y, x = np.divmod(index, W)
            out[f"{side}_tag"][b, 0, y, x] = tags
            out[f"{side}_reg"][b, 0, y, x] = offset[:, 0]
            out[f"{side}_reg"][b, 1, y, x] = offset[:, 1]
    return {k: torch.from_numpy(v) for k, v in out.items()}
