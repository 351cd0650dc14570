"""A representation's ground truth for a whole store, in compact form (``gkdata render-gt
--representation R``): the derived group ``/derived/targets_<R>`` beside LmRm's ``/derived/targets``
(which :func:`gkdata.render.render_store` writes, unchanged), so several representations' ground
truth can live in one store.

Arrays (K = kept grasps of all samples, P = keypoints, S = samples): ``keys`` (S,), ``offsets``
(S + 1,) int64 (sample i's kept grasps are rows ``offsets[i]:offsets[i+1]``), ``grasp_index`` (K,)
int64, ``classes`` (K,) int64, ``pixel_index`` (K, P) int64 flat heatmap index ``y * W + x``,
``keypoint_offset`` (K, P, 2) float32, ``<extra>`` (K, P) float32 (TlBrOri: ``ori``), ``matrix``
(S, 2, 3) float64 (the letterbox of each image), and per sample one int32 count per reason
(``outside``, ``duplicate``, ``collision``, ``no_edge``). Attributes: ``representation``,
``keypoints``, ``settings`` (as :class:`gkdata.render.RenderSettings.to_dict`) and ``summary``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from gkdata.geometry import affine_grasps, letterbox_matrix
from gkdata.render import RenderSettings
from gkdata.representations import REASONS, MaskRequiredError, get_representation

__all__ = ["render_store_representation", "derived_name"]


def derived_name(name: str) -> str:
    """The derived group of representation ``name``: ``targets`` for LmRm, ``targets_<name>`` else."""
    return "targets" if name == "lmrm" else f"targets_{name}"


def render_store_representation(
    store: Any, name: str, settings: RenderSettings, *, progress: Callable[[int, int], None] | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The ground truth of representation ``name`` (not ``lmrm``: that is
    :func:`gkdata.render.render_store`) for every sample of ``store`` (module docstring).

    Raises:
        MaskRequiredError: ``name`` needs masks (LeRe) and a sample has none; names the store and
            the sample (the paper's N/A).
        RepresentationError: an unknown name.
    """
    rep = get_representation(name)
    if rep.name == "lmrm":
        raise ValueError("LmRm's ground truth is gkdata.render.render_store (/derived/targets)")
    Wo = settings.output_size[0]
    parts: dict[str, list[np.ndarray]] = {
        "grasp_index": [],
        "classes": [],
        "pixel_index": [],
        "keypoint_offset": [],
    }
    extras = [e for k in rep.keypoints for e in k.extras]
    for e in dict.fromkeys(extras):
        parts[e] = []
    counts: dict[str, list[int]] = {r: [] for r in REASONS if r != "kept"}
    kept, keys, mats, grasps = [], [], [], 0
    for i, key in enumerate(store.keys):
        s = store[key]
        h, w = s.rgb.shape[:2]
        if rep.needs_mask and s.mask is None:
            raise MaskRequiredError(
                f"{store.path}: sample {key} has no object mask; {rep.title} needs one "
                "(N/A on a store without masks, as the paper's Cornell entry)"
            )
        m = letterbox_matrix((w, h), settings.input_size)
        g = np.zeros((0, 5), np.float32) if s.grasps is None else s.grasps
        enc = rep.encode(affine_grasps(g, m), settings, mask=s.mask, mask_matrix=m)
        parts["grasp_index"].append(enc.grasp_index)
        parts["classes"].append(enc.classes)
        parts["pixel_index"].append(enc.pixels[..., 1] * Wo + enc.pixels[..., 0])
        parts["keypoint_offset"].append(enc.offsets)
        for e in dict.fromkeys(extras):
            parts[e].append(enc.extras[e])
        c = enc.counts()
        for r in counts:
            counts[r].append(c[r])
        kept.append(enc.num_kept)
        keys.append(key)
        mats.append(m)
        grasps += len(g)
        if progress:
            progress(i + 1, len(store))
    P = len(rep.keypoints)
    arrays: dict[str, np.ndarray] = {
        "grasp_index": np.concatenate(parts["grasp_index"]).astype(np.int64)
        if keys
        else np.zeros(0, np.int64),
        "classes": np.concatenate(parts["classes"]).astype(np.int64) if keys else np.zeros(0, np.int64),
        "pixel_index": np.concatenate(parts["pixel_index"]).reshape(-1, P).astype(np.int64)
        if keys
        else np.zeros((0, P), np.int64),
        "keypoint_offset": np.concatenate(parts["keypoint_offset"]).reshape(-1, P, 2).astype(np.float32)
        if keys
        else np.zeros((0, P, 2), np.float32),
    }
    for e in dict.fromkeys(extras):
        arrays[e] = np.concatenate(parts[e]).reshape(-1, P).astype(np.float32)
    arrays["keys"] = np.asarray(keys, dtype=object)
    arrays["offsets"] = np.concatenate([[0], np.cumsum(kept)]).astype(np.int64)
    arrays["matrix"] = np.asarray(mats, np.float64).reshape(-1, 2, 3)
    for r, v in counts.items():
        arrays[r] = np.asarray(v, np.int32)
    distinct = int(sum(kept) + sum(counts["collision"]))
    summary = {
        "samples": len(keys),
        "grasps": grasps,
        "kept": int(sum(kept)),
        **{r: int(sum(v)) for r, v in counts.items()},
        "distinct_grasps": distinct,
        "collision_drop_rate": float(sum(counts["collision"]) / max(1, distinct)),
    }
    attrs = {
        "representation": rep.name,
        "keypoints": list(rep.keypoint_names),
        "settings": settings.to_dict(),
        "summary": summary,
    }
    return arrays, attrs
