"""LmRm in gknet: today's ground truth, oracle maps and decoder, called as they are.

Nothing here re-implements GKNet: :func:`ground_truth` is :func:`gkdata.render.render_targets`,
:func:`oracle_maps` is :func:`gknet.oracle.oracle_outputs`, :func:`decode` is
:func:`gknet.decode.decode` (the same objects; a test shows their outputs are equal bit for bit).
:func:`decoded_to_keypoints` ties the torch decoder's output to the interface of
:mod:`gkdata.representations` (which kept grasp each decoded one comes from).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from gkdata.render import RenderSettings, Targets, render_targets
from gkdata.representations import Encoded, KeypointDecoded
from gknet.decode import Decoded, DecodeParams
from gknet.decode import decode as _decode_today
from gknet.oracle import oracle_outputs

__all__ = ["ground_truth", "oracle_maps", "decode", "decoded_to_keypoints", "MATCH_TOL"]

#: input pixels: a decoded (lm, rm) within this of a kept grasp's keypoints is that grasp
MATCH_TOL = 1e-2


def ground_truth(grasps: np.ndarray, settings: RenderSettings) -> Targets:
    """LmRm's ground truth: :func:`gkdata.render.render_targets` unchanged."""
    return render_targets(grasps, settings)


def oracle_maps(targets: Sequence[Targets]) -> dict[str, torch.Tensor]:
    """LmRm's oracle network outputs: :func:`gknet.oracle.oracle_outputs` unchanged."""
    return oracle_outputs(targets)


def decode(outputs: dict[str, torch.Tensor], params: DecodeParams, *, h: float) -> Decoded:
    """LmRm's decoder: :func:`gknet.decode.decode` unchanged."""
    return _decode_today(outputs, params, h=h)


def decoded_to_keypoints(out: Decoded, b: int, enc: Encoded) -> KeypointDecoded:
    """Image ``b`` of ``out`` as a :class:`KeypointDecoded` whose ``pixels`` are the heatmap
    indices of the kept grasp of ``enc`` each decoded grasp's ``lm`` and ``rm`` match (within
    :data:`MATCH_TOL`; -1 where none does, a pair of two grasps' keypoints)."""
    valid = out.valid[b].numpy()
    g = out.grasps[b].numpy()[valid]
    lm = out.lm[b].numpy()[valid].astype(np.float64)
    rm = out.rm[b].numpy()[valid].astype(np.float64)
    Wo = enc.settings.output_size[0]
    flat = enc.pixels[..., 1] * Wo + enc.pixels[..., 0]  # (K, 2)
    pix = np.full((len(g), 2), -1, np.int64)
    if enc.num_kept and len(g):
        dl = np.abs(lm[:, None, :] - enc.points[None, :, 0]).max(-1)
        dr = np.abs(rm[:, None, :] - enc.points[None, :, 1]).max(-1)
        jl, jr = dl.argmin(1), dr.argmin(1)
        okl = dl[np.arange(len(g)), jl] < MATCH_TOL
        okr = dr[np.arange(len(g)), jr] < MATCH_TOL
        pix[okl, 0] = flat[jl[okl], 0]
        pix[okr, 1] = flat[jr[okr], 1]
    return KeypointDecoded(
        grasps=g.astype(np.float32),
        scores=out.scores[b].numpy()[valid].astype(np.float64),
        classes=out.classes[b].numpy()[valid].astype(np.int64),
        pixels=pix,
    )
