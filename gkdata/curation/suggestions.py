"""A trained model's grasp suggestions, stored in the store for the per-grasp review (no torch).

``gknet suggest`` runs a checkpoint over a store (:mod:`gknet.suggest`) and hands each image's
predictions to :func:`match_image` here; :func:`write_suggestions` stores the result, and
:func:`read_suggestions` reads it back, in gkdata alone, for the review.

The match (CONVENTIONS.md's rectangle metric, Jacquard V2's threshold): a prediction ``p`` and an
annotation ``a`` are compared by the exact polygon IoU of their rotated rectangles
(:func:`gkdata.geometry.rectangle_iou`), counted only when their angles differ by less than
``pi/6`` (:func:`gkdata.geometry.angle_diff`; otherwise 0). Each annotation's *best IoU* is its
largest such IoU over the image's predictions, each prediction's over the image's annotations; a
pair *matches* at threshold ``t`` when that IoU is above ``t`` (strictly, as the metric's 0.25).
A prediction's ``h`` is the checkpoint's fixed jaw size in image pixels (as the metric fixes it).

Stored layout (one group, one atomic rewrite of the store: :func:`gkdata.store.write_derived_groups`)::

    /derived/suggestions   keys (S,), status (S,) "" or the reason an image was skipped (bad sample)
                           pred_offsets (S + 1,) int64; grasps (P, 5) float32 (cx, cy, w, h, theta),
                           image pixels, best first per image; scores (P,) float32 (the decoder's
                           ranking score, 0..1); pred_best_iou (P,) float32; pred_best_ann (P,) int32
                           (index of that annotation in the image's stored order, -1: none)
                           ann_offsets (S + 1,) int64; ann_ids (N,) content ids
                           (:mod:`gkdata.grasp_ids`); ann_best_iou (N,) float32 (NaN: image skipped);
                           ann_best_pred (N,) int32 (index of that prediction in the image's, -1: none)
                           attrs: format_version, checkpoint (its identity: sha256, arch, training
                           store, input size...), settings (iou, top, min_score, angle_deg),
                           grasp_id_version, ids_digest (sha1 of ann_ids), summary, seconds

Images and grasps are in store order; image ``i`` holds rows ``offsets[i]:offsets[i + 1]``.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gkdata.geometry import angle_diff, as_grasps, rectangle_iou
from gkdata.grasp_ids import GRASP_ID_VERSION, grasp_ids

__all__ = [
    "SUGGESTIONS_FORMAT",
    "SUGGESTIONS_FORMAT_VERSION",
    "SUGGESTIONS_GROUP",
    "DEFAULT_IOU",
    "DEFAULT_MIN_SCORE",
    "DEFAULT_TOP",
    "ANGLE_THRESHOLD",
    "ImageSuggestions",
    "Suggestions",
    "best_ious",
    "match_image",
    "collect",
    "write_suggestions",
    "read_suggestions",
    "store_grasp_ids",
    "suggestions_json",
    "measure_recovery",
]

SUGGESTIONS_FORMAT = "gkdata-suggestions"
SUGGESTIONS_FORMAT_VERSION = "1.0"
SUGGESTIONS_GROUP = "suggestions"
#: Jacquard V2's match threshold (a prediction supports an annotation above this IoU)
DEFAULT_IOU = 0.2
#: ranking score from which an unmatched prediction is a missing-label candidate: the decoder's
#: score (s_lm + s_rm + 0.5 s_ct) / 2.5 of a demo-trained model lies in 0.12..0.46, its best grasp's
#: median at 0.35 (benchmarks/bench_suggest.py); 0.3 keeps about a third of its predictions
DEFAULT_MIN_SCORE = 0.3
#: predictions kept per image (a demo-trained model gives ~16 distinct grasps per 128 px image;
#: the share of removed grasps recovered grows up to K = 20: bench_suggest)
DEFAULT_TOP = 20
#: the metric's angle bound, radians (CONVENTIONS.md: 30 degrees)
ANGLE_THRESHOLD = math.pi / 6


def best_ious(
    preds: np.ndarray, anns: np.ndarray, *, angle_threshold: float = ANGLE_THRESHOLD
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Best angle-gated IoU of every annotation over the predictions, and of every prediction
    over the annotations (module docstring).

    Only pairs that can overlap are handed to shapely (angles within ``angle_threshold`` and
    circumscribed circles that meet); the others have IoU 0 exactly.

    Args:
        preds: (K, 5) predicted grasps, image pixels. anns: (M, 5) annotations, image pixels.
        angle_threshold: radians.

    Returns:
        ann_best (M,) float32 in [0, 1]; ann_best_pred (M,) int32 (-1 when every IoU is 0);
        pred_best (K,) float32; pred_best_ann (K,) int32 (-1 likewise).
    """
    p = as_grasps(preds, name="preds").astype(np.float64)
    a = as_grasps(anns, name="anns").astype(np.float64)
    iou = np.zeros((len(a), len(p)), np.float64)
    if len(a) and len(p):
        close = np.asarray(angle_diff(a[:, None, 4], p[None, :, 4])) < angle_threshold
        dist = np.hypot(a[:, None, 0] - p[None, :, 0], a[:, None, 1] - p[None, :, 1])
        reach = 0.5 * (np.hypot(a[:, 2], a[:, 3])[:, None] + np.hypot(p[:, 2], p[:, 3])[None, :])
        close &= dist < reach
        ia, ip = np.nonzero(close)
        if len(ia):
            iou[ia, ip] = np.asarray(rectangle_iou(a[ia], p[ip]))

    def best(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if m.shape[1] == 0:
            return np.zeros(len(m), np.float32), np.full(len(m), -1, np.int32)
        j = m.argmax(1)
        v = m[np.arange(len(m)), j]
        return v.astype(np.float32), np.where(v > 0, j, -1).astype(np.int32)

    ab, abp = best(iou)
    pb, pba = best(iou.T)
    return ab, abp, pb, pba


@dataclass
class ImageSuggestions:
    """One image's suggestions. K predictions, M annotations (the store's grasps, stored order).

    ``grasps`` (K, 5) float32 image pixels, best first; ``scores`` (K,) float32;
    ``pred_best_iou`` (K,) float32, ``pred_best_ann`` (K,) int32; ``ann_ids`` M content ids;
    ``ann_best_iou`` (M,) float32 (NaN when the image was skipped), ``ann_best_pred`` (M,) int32;
    ``status``: "" or why the image was skipped (a bad sample: no prediction was made)."""

    key: str
    status: str
    grasps: np.ndarray
    scores: np.ndarray
    pred_best_iou: np.ndarray
    pred_best_ann: np.ndarray
    ann_ids: list[str]
    ann_best_iou: np.ndarray
    ann_best_pred: np.ndarray

    def matched(self, iou: float) -> bool:
        """Jacquard V2's rule: some prediction matches some annotation above ``iou``."""
        return bool(np.any(self.ann_best_iou > iou))

    def unsupported(self, iou: float) -> np.ndarray:
        """(M,) bool: annotations no prediction matches above ``iou`` (False when skipped)."""
        return ~(self.ann_best_iou > iou) & np.isfinite(self.ann_best_iou)

    def candidates(self, iou: float, min_score: float) -> np.ndarray:
        """(K,) bool: predictions scored at least ``min_score`` that no annotation matches above
        ``iou`` (missing-label candidates)."""
        return (self.scores >= min_score) & ~(self.pred_best_iou > iou)


def match_image(
    key: str, anns: np.ndarray, preds: np.ndarray | None, scores: np.ndarray | None, status: str = ""
) -> ImageSuggestions:
    """An image's :class:`ImageSuggestions` from its annotations (M, 5) and the model's
    predictions (K, 5) with their scores (K,), image pixels; ``status`` non-empty (a bad
    sample): no predictions, every annotation's best IoU NaN."""
    a = as_grasps(anns, name=f"{key}: annotations")
    ids = grasp_ids(key, a)
    if status:
        return ImageSuggestions(
            key,
            status,
            np.zeros((0, 5), np.float32),
            np.zeros(0, np.float32),
            np.zeros(0, np.float32),
            np.zeros(0, np.int32),
            ids,
            np.full(len(a), np.nan, np.float32),
            np.full(len(a), -1, np.int32),
        )
    p = as_grasps(preds if preds is not None else np.zeros((0, 5)), name=f"{key}: predictions")
    s = np.asarray(scores if scores is not None else np.zeros(0), np.float32).reshape(-1)
    if len(s) != len(p):
        raise ValueError(f"{key}: {len(p)} predictions but {len(s)} scores")
    ab, abp, pb, pba = best_ious(p, a)
    return ImageSuggestions(key, "", p, s, pb, pba, ids, ab, abp)


@dataclass
class Suggestions:
    """Every image's suggestions (store order), the checkpoint that made them and the settings.

    ``checkpoint``: its identity (``sha256`` of the file, ``path``, ``arch``, ``num_classes``,
    ``input_size``, ``input_height``, ``preset``, ``store`` it was trained on, ``epoch``);
    ``settings``: ``iou``, ``top``, ``min_score``, ``angle_deg``; ``seconds``: the whole run,
    ``network_seconds``: of it, the prediction path (preprocess, forward, decode)."""

    images: list[ImageSuggestions]
    checkpoint: dict[str, Any]
    settings: dict[str, Any]
    store: str = ""
    seconds: float = 0.0
    network_seconds: float = 0.0
    index: dict[str, int] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.index = {im.key: i for i, im in enumerate(self.images)}

    @property
    def keys(self) -> list[str]:
        return [im.key for im in self.images]

    def image(self, key: str) -> ImageSuggestions:
        return self.images[self.index[key]]

    def ids_digest(self) -> str:
        return _digest([i for im in self.images for i in im.ann_ids])

    def summary(self, iou: float | None = None, min_score: float | None = None) -> dict[str, Any]:
        """The counts at ``iou`` / ``min_score`` (default: the run's settings): images, bad
        samples, images no prediction matches (Jacquard V2's rule; of them those without any
        annotation), annotations no prediction supports, missing-label candidates."""
        t = float(self.settings["iou"] if iou is None else iou)
        m = float(self.settings["min_score"] if min_score is None else min_score)
        ok = [im for im in self.images if not im.status]
        unmatched = [im for im in ok if not im.matched(t)]
        return {
            "images": len(self.images),
            "bad_samples": len(self.images) - len(ok),
            "annotations": int(sum(len(im.ann_ids) for im in ok)),
            "predictions": int(sum(len(im.grasps) for im in ok)),
            "images_unmatched": len(unmatched),
            "images_unmatched_without_annotations": sum(1 for im in unmatched if not im.ann_ids),
            "annotations_unsupported": int(sum(int(im.unsupported(t).sum()) for im in ok)),
            "missing_label_candidates": int(sum(int(im.candidates(t, m).sum()) for im in ok)),
            "images_with_candidates": sum(1 for im in ok if im.candidates(t, m).any()),
        }


def _digest(ids: list[str]) -> str:
    return hashlib.sha1("\n".join(ids).encode()).hexdigest()


def collect(images: list[ImageSuggestions], **kwargs: Any) -> Suggestions:
    """A :class:`Suggestions` of ``images`` (keyword arguments as its fields)."""
    return Suggestions(images=images, **kwargs)


def _cat(parts: list[np.ndarray], shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype)


def write_suggestions(path: Any, s: Suggestions) -> None:
    """Store ``s`` as ``/derived/suggestions`` in the store file at ``path`` (module
    docstring), in one atomic rewrite; other derived groups are kept."""
    from gkdata.store import write_derived_groups

    ims = s.images
    arrays = {
        "keys": np.asarray([im.key for im in ims], dtype=object),
        "status": np.asarray([im.status for im in ims], dtype=object),
        "pred_offsets": np.cumsum([0] + [len(im.grasps) for im in ims]).astype(np.int64),
        "grasps": _cat([im.grasps for im in ims], (0, 5), np.float32).reshape(-1, 5),
        "scores": _cat([im.scores for im in ims], (0,), np.float32),
        "pred_best_iou": _cat([im.pred_best_iou for im in ims], (0,), np.float32),
        "pred_best_ann": _cat([im.pred_best_ann for im in ims], (0,), np.int32),
        "ann_offsets": np.cumsum([0] + [len(im.ann_ids) for im in ims]).astype(np.int64),
        "ann_ids": np.asarray([i for im in ims for i in im.ann_ids], dtype=object),
        "ann_best_iou": _cat([im.ann_best_iou for im in ims], (0,), np.float32),
        "ann_best_pred": _cat([im.ann_best_pred for im in ims], (0,), np.int32),
    }
    attrs = {
        "format_version": SUGGESTIONS_FORMAT_VERSION,
        "checkpoint": s.checkpoint,
        "settings": s.settings,
        "grasp_id_version": GRASP_ID_VERSION,
        "ids_digest": s.ids_digest(),
        "summary": s.summary(),
        "seconds": round(s.seconds, 4),
        "network_seconds": round(s.network_seconds, 4),
    }
    write_derived_groups(path, {SUGGESTIONS_GROUP: (arrays, attrs)})


def store_grasp_ids(store: Any) -> tuple[list[str], list[str]]:
    """(keys, the content ids of every grasp of every sample, store order) of ``store`` (a
    :class:`gkdata.store.Store`); reads the grasps only."""
    keys = list(store.keys)
    ids: list[str] = []
    for k in keys:
        g = store.read(k, "grasps", writeable=False)["grasps"]
        ids += grasp_ids(k, g if g is not None else np.zeros((0, 5), np.float32))
    return keys, ids


def read_suggestions(store: Any) -> Suggestions | None:
    """The suggestions :func:`write_suggestions` stored in ``store`` (a :class:`gkdata.store.
    Store`), or None when there are none or they are stale: the store's keys differ from the
    stored ones, or the content ids of its current grasps (recomputed from them,
    :mod:`gkdata.grasp_ids`) differ from those the suggestions were matched against (run
    ``gknet suggest`` again). A newer major format is refused (ValueError)."""
    from gkdata.store import read_derived

    got = read_derived(store, SUGGESTIONS_GROUP)
    if got is None:
        return None
    a, attrs = got
    version = str(attrs.get("format_version", ""))
    if version.split(".")[0] != SUGGESTIONS_FORMAT_VERSION.split(".")[0]:
        raise ValueError(
            f"{getattr(store, 'path', store)}: /derived/{SUGGESTIONS_GROUP} has format {version!r}; "
            f"this gkdata reads {SUGGESTIONS_FORMAT_VERSION.split('.')[0]}.x"
        )
    keys = [str(k) for k in a["keys"]]
    ann_ids = [str(i) for i in a["ann_ids"]]
    if attrs.get("grasp_id_version") != GRASP_ID_VERSION or _digest(ann_ids) != attrs.get("ids_digest"):
        return None
    now_keys, now_ids = store_grasp_ids(store)
    if now_keys != keys or now_ids != ann_ids:
        return None
    po, ao = np.asarray(a["pred_offsets"], np.int64), np.asarray(a["ann_offsets"], np.int64)
    grasps = np.asarray(a["grasps"], np.float32).reshape(-1, 5)
    images = []
    for i, k in enumerate(keys):
        p, q = slice(int(po[i]), int(po[i + 1])), slice(int(ao[i]), int(ao[i + 1]))
        images.append(
            ImageSuggestions(
                key=k,
                status=str(a["status"][i]),
                grasps=grasps[p],
                scores=np.asarray(a["scores"][p], np.float32),
                pred_best_iou=np.asarray(a["pred_best_iou"][p], np.float32),
                pred_best_ann=np.asarray(a["pred_best_ann"][p], np.int32),
                ann_ids=ann_ids[q],
                ann_best_iou=np.asarray(a["ann_best_iou"][q], np.float32),
                ann_best_pred=np.asarray(a["ann_best_pred"][q], np.int32),
            )
        )
    return Suggestions(
        images=images,
        checkpoint=dict(attrs.get("checkpoint") or {}),
        settings=dict(attrs.get("settings") or {}),
        store=str(getattr(store, "path", "")),
        seconds=float(attrs.get("seconds", 0.0)),
        network_seconds=float(attrs.get("network_seconds", 0.0)),
    )


def _num(v: float) -> float | None:
    return round(float(v), 4) if np.isfinite(v) else None


def suggestions_json(s: Suggestions) -> dict[str, Any]:
    """The ``gknet suggest --json`` document (schemas/suggestions.schema.json): the checkpoint,
    the settings, the totals, the bad samples, and every image with its counts and its
    missing-label candidates (each with its index among the image's predictions, score, best
    IoU and grasp)."""
    t, m = float(s.settings["iou"]), float(s.settings["min_score"])
    images = []
    for im in s.images:
        cand = np.nonzero(im.candidates(t, m))[0] if not im.status else np.zeros(0, int)
        images.append(
            {
                "key": im.key,
                "status": im.status or "ok",
                "annotations": len(im.ann_ids),
                "predictions": len(im.grasps),
                "matched": None if im.status else im.matched(t),
                "best_iou": None
                if im.status or not len(im.ann_ids)
                else _num(float(np.max(im.ann_best_iou))),
                "unsupported": int(im.unsupported(t).sum()),
                "candidates": [
                    {
                        "index": int(j),
                        "score": _num(im.scores[j]),
                        "best_iou": _num(im.pred_best_iou[j]),
                        "grasp": [round(float(v), 4) for v in im.grasps[j]],
                    }
                    for j in cand
                ],
            }
        )
    tot = s.summary()
    tot["seconds"] = round(s.seconds, 4)
    tot["network_seconds"] = round(s.network_seconds, 4)
    tot["images_per_second"] = round(len(s.images) / s.seconds, 2) if s.seconds > 0 and s.images else None
    return {
        "format": SUGGESTIONS_FORMAT,
        "format_version": SUGGESTIONS_FORMAT_VERSION,
        "store": s.store,
        "checkpoint": s.checkpoint,
        "settings": s.settings,
        "grasp_id_version": GRASP_ID_VERSION,
        "totals": tot,
        "bad_samples": [{"key": im.key, "reason": im.status} for im in s.images if im.status],
        "images": images,
    }


def measure_recovery(
    manifest: dict[str, Any],
    s: Suggestions,
    *,
    annotations: dict[str, np.ndarray] | None = None,
    iou: float | None = None,
    tops: tuple[int, ...] = (1, 5, 10),
    keys: list[str] | None = None,
) -> dict[str, Any]:
    """The share of the grasps a synthetic dataset removed (``gkdata synth --grasp-defects``,
    the manifest's ``missing_grasps``) that the suggestions recover: a removed grasp is recovered
    at K when one of its image's first K suggestions matches it (angle within 30 degrees, IoU
    above ``iou``; default the run's). With ``annotations`` (key -> the store's (M, 5) grasps)
    also over the *uncovered* removed grasps, those no remaining annotation matches (the
    annotation really lacks them; a removed line whose jaw-size variant was kept is covered).
    ``keys``: only these images (a split). A skipped image's removed grasps are not recovered.

    Returns ``{"iou", "images", "removed", "recovered": {K: share}, "uncovered",
    "recovered_uncovered": {K: share}}`` (K as a string; a share is None when nothing counts)."""
    t = float(s.settings["iou"] if iou is None else iou)
    wanted = None if keys is None else set(keys)
    ranks: list[float] = []
    uncovered: list[bool] = []
    n_images = 0
    for img in manifest["images"]:
        key = img["key"]
        if (wanted is not None and key not in wanted) or key not in s.index:
            continue
        n_images += 1
        miss = img.get("missing_grasps") or []
        if not miss:
            continue
        im = s.image(key)
        g = np.asarray([m["grasp"] for m in miss], np.float32).reshape(-1, 5)
        for r in g:  # the rank of the first suggestion that matches the removed grasp (inf: none)
            each = best_ious(r[None], im.grasps)[0]  # (K,): each suggestion's IoU with it
            hit = np.nonzero(each > t)[0]
            ranks.append(float(hit[0] + 1) if len(hit) else math.inf)
        if annotations is not None:
            left = annotations.get(key, np.zeros((0, 5), np.float32))
            uncovered += (~(best_ious(left, g)[0] > t)).tolist()
    rk = np.asarray(ranks, np.float64)
    unc = np.asarray(uncovered, bool)

    def shares(sel: np.ndarray) -> dict[str, float | None]:
        return {str(k): (float((rk[sel] <= k).mean()) if sel.any() else None) for k in tops}

    every = np.ones(len(rk), bool)
    out: dict[str, Any] = {"iou": t, "images": n_images, "removed": len(rk), "recovered": shares(every)}
    if annotations is not None:
        out["uncovered"] = int(unc.sum())
        out["recovered_uncovered"] = shares(unc)
    return out
