"""The oracle ceiling of a grasp keypoint representation, with the reasons it loses grasps.

For every image: letterbox its annotations to the network input (one affine,
:func:`gkdata.geometry.letterbox_matrix`), make the representation's ground truth at stride ``R``
(:meth:`gkdata.representations.Representation.encode`; LmRm: :func:`gkdata.render.render_targets`
itself), turn it into network-shaped maps (the oracle: peaks at the kept keypoint pixels, exact
float32 offsets, one embedding per kept grasp; LmRm: :func:`gknet.oracle.oracle_outputs`), decode
them with the representation's decoder (LmRm: :func:`gknet.decode.decode` with the preset's
thresholds; the others: :meth:`~gkdata.representations.Representation.decode` with the preset's
``rho_embed`` and, for LeRe, its ``tau_orient``), and score with CONVENTIONS' rectangle metric
(:func:`gkdata.geometry.grasps_correct`): angle within 30 deg and IoU > 0.25. The metric's ``h``
is the evaluation height (mean annotated ``h`` of the evaluated images, scaled to the input) for the
representations that hold no jaw size (LmRm, LeRe); TlBr, TlBrOri and TlBlBr are scored with the
``h`` they rebuild.

Per annotated grasp, one fate (:data:`FATES`): ``recovered`` (the decoded rectangle that stands for
it -- its own, or that of the earlier grasp whose keypoints it repeats -- is correct against it),
else lost to ``outside`` (keypoint off the map), ``collision`` (a keypoint pixel taken by an earlier
kept grasp: CONVENTIONS' collision-free mapping), ``no_edge`` (LeRe: the closing line misses the
mask), ``top_k`` (more kept grasps than the decoder's ``k`` peaks), ``grouping`` (on the map, but no
decoded group is exactly its keypoints: with the oracle's embeddings this never happens; grouping by
geometry alone, it is TlBlBr's grouping ambiguity), ``quantisation`` (it repeats the keypoint pixels and class of an earlier kept grasp -- a
duplicate -- and that grasp's rectangle is not correct against it, while its own exact keypoints
would be: the stride-``R`` pixel cannot tell the two apart; a duplicate its own keypoints would not
give back either is lost to the representation's rebuild loss), ``angle_class`` (TlBr: the class-centre slope),
``angle_offset`` (TlBrOri), ``fixed_jaw`` (LmRm, whose rebuild is exact but for ``h``: correct
with the annotation's ``h``, not with the fixed one), ``opening`` (LeRe: what the edge points do not
give -- the opening, taken as the minimum opening plus the mean margin, the centre along the line,
and the jaw, fixed), ``rebuild`` (any other failure of the rebuilt rectangle).

``coverage`` = recovered / annotated grasps (the ceiling, comparable across representations: every
one is over the same annotations); ``round_trip`` = recovered among the kept grasps / kept (what
the decoder loses of what the ground truth holds); ``top1`` = the CONVENTIONS accuracy (the first
decoded grasp correct against any annotation; all oracle scores tie, so the first is the decoder's
stable order).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from gkdata.geometry import affine_grasps, grasp_correct, grasps_correct, letterbox_matrix
from gkdata.render import RenderSettings
from gkdata.representations import (
    Encoded,
    KeypointDecoded,
    MaskRequiredError,
    Representation,
    get_representation,
    mean_clearance,
)
from gknet.decode import PRESETS
from gknet.representations import lmrm as lmrm_torch

__all__ = ["CeilingSample", "FATES", "representation_ceiling", "samples_from_store", "synthetic_samples"]

FATES = (
    "recovered",
    "outside",
    "collision",
    "no_edge",
    "top_k",
    "grouping",
    "quantisation",
    "angle_class",
    "angle_offset",
    "fixed_jaw",
    "opening",
    "rebuild",
)


@dataclass
class CeilingSample:
    """One image: ``grasps`` (N, 5) source pixels, ``size`` (width, height) of the source image,
    ``mask`` (H, W) object mask or None."""

    key: str
    grasps: np.ndarray
    size: tuple[int, int]
    mask: np.ndarray | None = None


def samples_from_store(store: Any) -> list[CeilingSample]:
    """Every sample of a store with grasps, as :class:`CeilingSample` (mask when stored)."""
    out = []
    for k in store.keys:
        s = store[k]
        if s.grasps is None or len(s.grasps) == 0 or s.rgb is None:
            continue
        h, w = s.rgb.shape[:2]
        out.append(CeilingSample(k, np.asarray(s.grasps, np.float32), (w, h), s.mask))
    return out


def synthetic_samples(n: int, *, size: int = 128, seed: int = 0) -> list[CeilingSample]:
    """``n`` synthetic Jacquard-camera scenes of ``size`` px (:func:`gkdata.synth.make_scene`, the
    object kinds in turn, 40 grasp candidates, maximum opening 0.2 of the width as ``gkdata synth``;
    the analytic grasps without the written files' jaw-size repeats), with their masks; scene ``i``
    from the generator seeded ``[seed, i]``, scenes without a grasp skipped until ``n`` have one."""
    from gkdata.synth import OBJECT_KINDS, make_scene

    out: list[CeilingSample] = []
    i = 0
    while len(out) < n:  # scenes where the sampler found no grasp are skipped
        rng = np.random.default_rng([seed, i])
        _, _, mask, good, _ = make_scene(
            OBJECT_KINDS[i % len(OBJECT_KINDS)], size=(size, size), rng=rng, grasp_count=40, max_opening=0.2
        )
        if len(good):
            out.append(CeilingSample(f"synth{i:05d}", np.asarray(good, np.float32), (size, size), mask))
        i += 1
    return out


def _own(dec: KeypointDecoded, enc: Encoded) -> np.ndarray:
    """(K,) for each kept grasp the index of the decoded grasp made of exactly its keypoints, -1."""
    Wo = enc.settings.output_size[0]
    flat = enc.pixels[..., 1] * Wo + enc.pixels[..., 0]
    where = {tuple(r): i for i, r in reversed(list(enumerate(dec.pixels.tolist())))}
    return np.asarray([where.get(tuple(r), -1) for r in flat.tolist()], np.int64)


def _beyond_top_k(enc: Encoded, k: int) -> np.ndarray:
    """(K,) whether some keypoint of each kept grasp is not among its map's ``k`` peaks. Oracle
    peaks all tie, and the decoders take ties in flat ``(class, y, x)`` order (the numpy decoder's
    stable sort; torch's topk on CPU in practice), so a keypoint is beyond when ``k`` or more kept
    keypoints of its name come before it in that order."""
    Wo, Ho = enc.settings.output_size
    flat = enc.classes[:, None] * (Wo * Ho) + enc.pixels[..., 1] * Wo + enc.pixels[..., 0]  # (K, P)
    rank = np.argsort(np.argsort(flat, axis=0, kind="stable"), axis=0, kind="stable")
    return (rank >= k).any(axis=1)


def _decode(
    rep: Representation, encs: list[Encoded], params: Any, h_in: list[float], group: str
) -> list[KeypointDecoded]:
    if rep.name == "lmrm" and group == "tags":
        out = []
        for e, h in zip(encs, h_in):
            with torch.no_grad():
                d = lmrm_torch.decode(lmrm_torch.oracle_maps([e.targets]), params, h=h)
            out.append(lmrm_torch.decoded_to_keypoints(d, 0, e))
        return out
    C, R = params.num_classes, params.stride
    return [
        rep.decode(
            rep.oracle_maps(e, tags=group == "tags"),
            num_classes=C,
            stride=R,
            h=h,
            rho_embed=params.rho_embed,
            k=params.k,
            num_out=params.num_out,
            exclusive=group == "geometry",
        )
        for e, h in zip(encs, h_in)
    ]


def representation_ceiling(
    samples: Sequence[CeilingSample],
    name: str,
    *,
    preset: str,
    input_size: int | None = None,
    height: float | None = None,
    group: str = "tags",
) -> dict[str, Any]:
    """The oracle ceiling of representation ``name`` over ``samples`` (module docstring).

    Args:
        samples: the images (:func:`samples_from_store`, or synthetic ones).
        name: ``lmrm``, ``tlbr``, ``tlbrori``, ``tlblbr`` or ``lere``.
        preset: ``cornell`` or ``ajd`` (classes, stride, decoder thresholds, default input size).
        input_size: side of the square network input, pixels (default: the preset's).
        height: the metric's fixed ``h``, source pixels (default: mean annotated h of ``samples``).
        group: ``tags`` (the oracle's embeddings) or ``geometry`` (embeddings all 0, each peak in one
            group, groups by the representation's constraints: grouping ambiguity).

    Raises:
        MaskRequiredError: ``name`` needs masks and a sample has none (the paper's N/A).
        RepresentationError: an unknown representation.
    """
    t0 = time.perf_counter()
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    if group not in ("tags", "geometry"):
        raise ValueError(f"group must be 'tags' or 'geometry', got {group!r}")
    params = PRESETS[preset]
    rep = get_representation(name, **({"tau_orient": params.tau_orient} if name in ("lmrm", "lere") else {}))
    from gkdata.presets import DATASET_PRESETS

    size = input_size or DATASET_PRESETS[preset].input_size
    settings = RenderSettings((size, size), params.num_classes, params.stride)
    if not samples:
        raise ValueError("no samples to measure the ceiling on")
    if rep.needs_mask:
        missing = [s.key for s in samples if s.mask is None]
        if missing:
            raise MaskRequiredError(
                f"{rep.title} needs object masks and {len(missing)} of {len(samples)} samples have none "
                f"(first: {missing[0]}): N/A, as the paper's Cornell entry"
            )
    if height is None:
        height = float(np.concatenate([s.grasps[:, 3] for s in samples]).mean())
    mats = [letterbox_matrix(s.size, (size, size)) for s in samples]
    g_in = [affine_grasps(s.grasps, m) for s, m in zip(samples, mats)]
    h_in = [float(height) * float(m[0, 0]) for m in mats]
    encs = [rep.encode(g, settings, mask=s.mask, mask_matrix=m) for g, s, m in zip(g_in, samples, mats)]
    if rep.name == "lere":
        rep.margin = mean_clearance(g_in, encs)
    decs = _decode(rep, encs, replace(params), h_in, group)
    fates = dict.fromkeys(FATES, 0)
    kept = kept_ok = top1 = 0
    false_groups = 0
    for g, e, d, h, smp, m in zip(g_in, encs, decs, h_in, samples, mats):
        own = _own(d, e)
        beyond = _beyond_top_k(e, params.k)
        # a kept grasp whose own keypoints rebuild no valid rectangle (TlBr: no rectangle of the
        # class) is lost to the rebuild, not to the grouping
        buildable = rep.rebuild(e.points, e.classes, e.extras, num_classes=params.num_classes, h=h)[1]
        false_groups += int(len(d.grasps) - np.count_nonzero(np.isin(np.arange(len(d.grasps)), own)))
        h_metric = None if rep.recovers_h else h
        kept_at = {int(i): j for j, i in enumerate(e.grasp_index.tolist())}
        fate = np.array(["" for _ in range(len(g))], dtype=object)
        stand = np.full(len(g), -1, np.int64)  # decoded index standing for each annotation
        for i, reason in enumerate(e.reasons.tolist()):
            if reason in ("outside", "no_edge", "collision"):
                fate[i] = reason
                continue
            r = int(e.representative[i])
            if r < 0:  # repeats the keypoints of an earlier grasp that collided
                fate[i] = "collision"
                continue
            j = kept_at[r]
            if own[j] < 0:
                fate[i] = "top_k" if beyond[j] else ("grouping" if buildable[j] else rep.rebuild_loss)
                continue
            stand[i] = own[j]
        live = np.flatnonzero(stand >= 0)
        if len(live):
            preds = d.grasps[stand[live]]
            gts = [g[i : i + 1] for i in live]
            ok = grasps_correct(preds, gts, h=h_metric)
            own_h = ok
            if rep.rebuild_loss == "fixed_jaw":  # exact but for h: correct with the annotation's h?
                with_h = preds.copy()
                with_h[:, 3] = g[live, 3]
                own_h = grasps_correct(with_h, gts)
            # a failing duplicate: would its own exact keypoints have given it back? then the pixel
            # merged it into the earlier grasp (quantisation); else the rebuild cannot (its loss)
            dups = [i for n, i in enumerate(live.tolist()) if not ok[n] and e.reasons[i] == "duplicate"]
            self_ok = dict.fromkeys(dups, False)
            if dups:
                pts, _, ex = rep.keypoint_points(g[dups], params.num_classes, mask=smp.mask, mask_matrix=m)
                cls = e.classes[[kept_at[int(e.representative[i])] for i in dups]]
                rg, valid = rep.rebuild(pts, cls, ex, num_classes=params.num_classes, h=h)
                good = grasps_correct(rg, [g[i : i + 1] for i in dups], h=h_metric) & valid
                self_ok = dict(zip(dups, good.tolist()))
            for n, i in enumerate(live.tolist()):
                if ok[n]:
                    fate[i] = "recovered"
                elif i in self_ok:
                    fate[i] = "quantisation" if self_ok[i] else rep.rebuild_loss
                else:
                    fate[i] = "fixed_jaw" if own_h[n] else rep.rebuild_loss
        for f in fate.tolist():
            fates[f] += 1
        kept += e.num_kept
        kept_ok += int(sum(fate[i] == "recovered" for i in e.grasp_index.tolist()))
        top1 += bool(len(d.grasps)) and grasp_correct(d.grasps[0], g, h=h_metric)
    annotated = sum(len(g) for g in g_in)
    return {
        "representation": rep.name,
        "title": rep.title,
        "preset": preset,
        "input_size": size,
        "num_classes": params.num_classes,
        "stride": params.stride,
        "group": group,
        "images": len(samples),
        "annotated": annotated,
        "kept": kept,
        "coverage": fates["recovered"] / max(1, annotated),
        "round_trip": kept_ok / max(1, kept),
        "top1": top1 / len(samples),
        "fates": fates,
        "false_groups": false_groups,
        "height": float(height),
        "margin": getattr(rep, "margin", None) if rep.name == "lere" else None,
        "seconds": round(time.perf_counter() - t0, 3),
    }


def ceiling_table(
    samples: Sequence[CeilingSample], names: Iterable[str], **kwargs: Any
) -> list[dict[str, Any]]:
    """:func:`representation_ceiling` for each of ``names``; a representation that needs masks
    the samples lack gives a row with ``na`` set to the reason (the paper's N/A)."""
    rows = []
    for n in names:
        try:
            rows.append(representation_ceiling(samples, n, **kwargs))
        except MaskRequiredError as exc:
            rows.append({"representation": n, "na": str(exc), "kind": exc.kind})
    return rows


__all__ += ["ceiling_table"]
