"""Curation of the Jacquard dataset into the Abridged Jacquard Dataset (AJD), as in the paper.

The paper (section "Jacquard Dataset") selects images by the ratio of the union of all grasp
rectangles to the object's mask: keep an image whose ratio is larger than 0.8, remove it when the
ratio is less than 0.2, and check the rest by hand, removing those whose annotations are
one-sided, implausible, sparse or orientation dependent. This module computes that ratio, makes
the rule decisions, merges the reviewers' decisions (:mod:`gkdata.journal`) over them, and writes
the AJD store: the kept images letterboxed to a square size through one affine.

The ratio::

    ratio = |union of the image's grasp rectangles  AND  object mask| / |object mask|

Rectangles are the full ``w x h`` rectangles of CONVENTIONS.md (``grasps_to_corners``). Mask
pixels are unit squares centred on integer coordinates: pixel ``(x, y)`` covers
``[x - 0.5, x + 0.5] x [y - 0.5, y + 0.5]``. :func:`coverage_ratio` samples the union at pixel
centres (a mask pixel counts as covered when its centre lies in some rectangle), rasterising each
rectangle on its own with 1/16 px vertex precision; :func:`coverage_ratio_exact` is the exact
polygon computation (shapely), the reference it is tested against.

Images without a mask, with an empty mask or without grasps have no ratio; they are dropped with
that reason (:data:`DROP_REASONS`).

Decisions (:func:`decide`): rule ``keep`` when ``ratio > keep_above``, ``drop`` when
``ratio < drop_below``, ``pending`` otherwise (the thresholds themselves are pending). A reviewer's
``keep`` or ``reject`` in the journal overrides the rule (origin: the reviewer's name); ``skip``
leaves the rule decision in force. Images without a ratio cannot be kept by a reviewer.

Dependencies: numpy, OpenCV and shapely; rerun inside the functions that log to it.
"""

from __future__ import annotations

import csv
import io
import math
import os
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt
import shapely

from gkdata.geometry import affine_grasps, as_grasps, grasps_to_corners, grasps_to_polygons, letterbox_matrix
from gkdata.journal import JournalEntry, journal_path, read_journal, utc_now
from gkdata.sample import Sample

if TYPE_CHECKING:  # pragma: no cover
    import rerun as rr

    from gkdata.store import Store

__all__ = [
    "RATIO_PARAMS",
    "DROP_REASONS",
    "RULE_DECISIONS",
    "PENDING_MODES",
    "REPORT_FORMAT",
    "REPORT_VERSION",
    "RESIZE_VERSION",
    "CurationError",
    "CurationParams",
    "RatioTable",
    "Decision",
    "coverage_ratio",
    "coverage_ratio_exact",
    "grasp_union_mask",
    "sample_ratio",
    "compute_ratios",
    "ratios_for_store",
    "rule_decision",
    "decide",
    "review_queue",
    "ratio_histogram",
    "warp_image",
    "warp_depth",
    "warp_mask",
    "resize_sample",
    "build_ajd",
    "decisions_csv",
    "review_paths",
    "log_review_context",
    "log_review_item",
    "ReviewViewer",
    "open_review_viewer",
]

#: How the ratio is computed; stored with the cached ratios (``/derived/curation_ratios``) so that
#: a cache made another way is recomputed.
RATIO_PARAMS: dict[str, Any] = {
    "method": "fillConvexPoly-centre-sampling",
    "shift": 4,
    "inset_px": 0.5,
    "version": 1,
}

#: Why an image has no ratio (and is dropped).
DROP_REASONS = ("no_mask", "empty_mask", "no_grasps")

#: Decisions of the curation (the journal's ``reject`` is a ``drop`` here).
RULE_DECISIONS = ("keep", "drop", "pending")

#: What build-ajd does with pending images.
PENDING_MODES = ("exclude", "include")

REPORT_FORMAT = "gkdata-ajd-report"
REPORT_VERSION = "1.0"

#: Version of the resizing (prefilter, interpolation, NaN rule); part of the AJD build parameters,
#: so that a change of it re-resizes every sample instead of copying old ones.
RESIZE_VERSION = 1

_SHIFT = 4
_ONE = 1 << _SHIFT
_INSET = 0.5  # px per side, see grasp_union_mask

Progress = Callable[[str, int, int], None]


class CurationError(Exception):
    """A curation that cannot be done as asked (bad output path, unusable store or journal)."""


# --------------------------------------------------------------------------------------------
# the ratio
# --------------------------------------------------------------------------------------------


def _object_mask(mask: npt.ArrayLike) -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be (H, W); got shape {m.shape}")
    return m > 0


def grasp_union_mask(
    grasps: npt.ArrayLike, shape: tuple[int, int], *, origin: tuple[int, int] = (0, 0)
) -> np.ndarray:
    """Pixels whose centre lies in at least one grasp rectangle.

    Each rectangle is rasterised on its own (``cv2.fillConvexPoly``, vertices in fixed point with
    ``shift=4``, i.e. to 1/16 px) and OR-ed into the result, so overlaps never cancel (one
    ``fillPoly`` call over several polygons would XOR them). OpenCV fills, on each row, the pixels
    from ``round(x_left)`` to ``round(x_right)`` inclusive and the rows from the rounded top to the
    rounded bottom vertex: the polygon grown by about half a pixel. Every rectangle is therefore
    inset by 0.5 px per side first (``w - 1``, ``h - 1``, at least 0). The fill is then the pixels
    whose centres lie inside the full rectangle exactly for axis-aligned edges, and up to OpenCV's
    rounding along slanted edges (measured on random rectangles: 1.8 % of the pixels differ, 99 %
    of those within 0.3 px of an edge; the area bias is -0.4 %).

    Args:
        grasps: ``(N, 5)`` grasps ``(cx, cy, w, h, theta)`` in pixels (CONVENTIONS.md), finite.
        shape: ``(H, W)`` of the result.
        origin: ``(x0, y0)``, the image pixel of the result's pixel ``[0, 0]`` (to rasterise only
            a window of the image).

    Returns:
        ``(H, W)`` bool, True where a pixel centre is inside some rectangle.
    """
    return _rasterise(as_grasps(grasps), shape, origin).astype(bool)


def _rasterise(g32: np.ndarray, shape: tuple[int, int], origin: tuple[int, int]) -> np.ndarray:
    """(H, W) uint8 0/1 union of the rectangles of ``g32`` (N, 5); see :func:`grasp_union_mask`."""
    h, w = int(shape[0]), int(shape[1])
    out = np.zeros((h, w), np.uint8)
    if len(g32) == 0 or h == 0 or w == 0:
        return out
    if not np.all(np.isfinite(g32)):
        raise ValueError("grasp_union_mask: grasps must be finite")
    g = g32.copy()
    g[:, 2:4] = np.maximum(g[:, 2:4] - np.float32(2 * _INSET), np.float32(0.0))
    corners = grasps_to_corners(g).astype(np.float64)
    corners -= np.asarray(origin, np.float64)
    lo = corners.min(axis=1)
    hi = corners.max(axis=1)
    inside = (hi[:, 0] >= -0.5) & (hi[:, 1] >= -0.5) & (lo[:, 0] <= w - 0.5) & (lo[:, 1] <= h - 0.5)
    pts = np.round(corners[inside] * _ONE).astype(np.int32)
    for p in pts:
        cv2.fillConvexPoly(out, p, 1, lineType=cv2.LINE_8, shift=_SHIFT)
    return out


def _bbox(obj: np.ndarray) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)`` inclusive bounding box of the True pixels of a non-empty mask."""
    rows = np.flatnonzero(obj.any(axis=1))
    cols = np.flatnonzero(obj.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def coverage_ratio(grasps: npt.ArrayLike, mask: npt.ArrayLike) -> float:
    """Share of the object's pixels covered by the union of the grasp rectangles, in ``[0, 1]``.

    A mask pixel counts when its centre lies in some rectangle (:func:`grasp_union_mask`); only the
    bounding box of the object is rasterised. Agrees with :func:`coverage_ratio_exact` to well
    within 0.01 on Jacquard images (tests/test_curate.py).

    Args:
        grasps: ``(N, 5)`` grasps in pixels of the mask's image; ``N = 0`` gives 0.0.
        mask: ``(H, W)``, object where ``> 0`` (store masks are 0/1, Jacquard files 0/255).

    Raises:
        ValueError: the mask is empty (no ratio is defined) or not 2-D; grasps of a wrong shape.
    """
    obj = _object_mask(mask)
    n = int(np.count_nonzero(obj))
    if n == 0:
        raise ValueError("coverage_ratio: the object mask is empty, the ratio is undefined")
    g = as_grasps(grasps)
    if len(g) == 0:
        return 0.0
    x0, y0, x1, y1 = _bbox(obj)
    union = _rasterise(g, (y1 - y0 + 1, x1 - x0 + 1), (x0, y0))
    covered = cv2.countNonZero(cv2.bitwise_and(union, obj[y0 : y1 + 1, x0 : x1 + 1].view(np.uint8)))
    return float(covered) / n


def _mask_boxes(obj: np.ndarray) -> np.ndarray:
    """The object as disjoint shapely boxes, one per run of object pixels in a row (pixel
    ``(x, y)`` is the square ``[x - 0.5, x + 0.5] x [y - 0.5, y + 0.5]``)."""
    padded = np.zeros((obj.shape[0], obj.shape[1] + 2), np.int8)
    padded[:, 1:-1] = obj
    d = np.diff(padded, axis=1)
    ys, xs = np.nonzero(d == 1)  # run starts: first pixel of the run
    ye, xe = np.nonzero(d == -1)  # run ends: one past the last pixel
    assert np.array_equal(ys, ye)
    return shapely.box(xs - 0.5, ys - 0.5, xe - 0.5, ys + 0.5)


def coverage_ratio_exact(grasps: npt.ArrayLike, mask: npt.ArrayLike) -> float:
    """The exact ratio: area of ``unary_union(rectangles) AND mask`` / mask area (shapely).

    Mask pixels are unit squares (``[x - 0.5, x + 0.5] x [y - 0.5, y + 0.5]``), gathered as one box
    per run of object pixels in a row; the area of the union's intersection with those disjoint
    boxes is summed. The reference for :func:`coverage_ratio`; about 10-100x slower.

    Args / Raises: as :func:`coverage_ratio`.
    """
    obj = _object_mask(mask)
    n = int(np.count_nonzero(obj))
    if n == 0:
        raise ValueError("coverage_ratio_exact: the object mask is empty, the ratio is undefined")
    g = as_grasps(grasps)
    if len(g) == 0:
        return 0.0
    union = shapely.unary_union(grasps_to_polygons(g))
    boxes = _mask_boxes(obj)
    return float(shapely.area(shapely.intersection(boxes, union)).sum()) / n


@dataclass(frozen=True)
class SampleRatio:
    """The ratio of one image, or why it has none (``reason`` in :data:`DROP_REASONS`)."""

    ratio: float | None
    grasps: int
    reason: str | None = None


def sample_ratio(sample: Sample) -> SampleRatio:
    """:func:`coverage_ratio` of a sample, or the reason it has none (no mask, empty mask, no grasps)."""
    n = 0 if sample.grasps is None else len(sample.grasps)
    if sample.mask is None:
        return SampleRatio(None, n, "no_mask")
    if not np.any(sample.mask):
        return SampleRatio(None, n, "empty_mask")
    if n == 0:
        return SampleRatio(None, 0, "no_grasps")
    return SampleRatio(coverage_ratio(sample.grasps, sample.mask), n)


@dataclass
class RatioTable:
    """Ratios of every sample of a store, in store order.

    Attributes:
        keys: sample keys.
        ratio: ``(N,)`` float64 ratio in ``[0, 1]``, NaN when the sample has none.
        grasps: ``(N,)`` int64 grasp count.
        reason: per sample ``""`` or the reason in :data:`DROP_REASONS` it has no ratio.
    """

    keys: list[str]
    ratio: np.ndarray
    grasps: np.ndarray
    reason: list[str]

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "keys": np.asarray(self.keys, dtype=object),
            "ratio": self.ratio.astype(np.float64),
            "grasps": self.grasps.astype(np.int64),
            "reason": np.asarray(self.reason, dtype=object),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> RatioTable:
        return cls(
            [str(k) for k in arrays["keys"]],
            np.asarray(arrays["ratio"], np.float64),
            np.asarray(arrays["grasps"], np.int64),
            [str(r) for r in arrays["reason"]],
        )


def compute_ratios(store: Store, *, progress: Progress | None = None) -> RatioTable:
    """:func:`sample_ratio` of every sample of ``store`` (reads each sample once)."""
    keys = list(store.keys)
    ratio = np.full(len(keys), np.nan)
    grasps = np.zeros(len(keys), np.int64)
    reason = [""] * len(keys)
    for i, key in enumerate(keys):
        r = sample_ratio(store[key])
        grasps[i] = r.grasps
        if r.ratio is None:
            reason[i] = r.reason or ""
        else:
            ratio[i] = r.ratio
        if progress is not None:
            progress("ratios", i + 1, len(keys))
    return RatioTable(keys, ratio, grasps, reason)


def ratios_for_store(
    path: str | os.PathLike[str],
    *,
    progress: Progress | None = None,
    defer: list[Callable[[], None]] | None = None,
) -> tuple[RatioTable, bool]:
    """The ratios of the store at ``path``, from its cache ``/derived/curation_ratios`` when that was
    made with :data:`RATIO_PARAMS` for the same samples, else computed and cached there.

    Caching rewrites the store atomically (:func:`gkdata.store.write_derived`). The cache holds
    ``keys``, ``ratio``, ``grasps``, ``reason`` and attrs ``params`` (:data:`RATIO_PARAMS`),
    ``store_created`` (the store's creation stamp) and ``computed`` (UTC time).

    ``defer``: instead of writing the cache now, append the write (a callable) to this list; a
    command that may still fail (build-ajd) writes it only once it succeeded, so a failed command
    leaves its input store as it was.

    Returns:
        ``(table, cached)``: cached is True when the cache was used.
    """
    from gkdata.store import open_store, read_derived, write_derived

    store = open_store(path)
    try:
        created = str(store.h5.attrs.get("created", ""))
        derived = read_derived(store, "curation_ratios")
        if derived is not None:
            arrays, attrs = derived
            if (
                attrs.get("params") == RATIO_PARAMS
                and attrs.get("store_created") == created
                and [str(k) for k in arrays["keys"]] == list(store.keys)
            ):
                return RatioTable.from_arrays(arrays), True
        table = compute_ratios(store, progress=progress)
    finally:
        store.close()

    def write() -> None:
        write_derived(
            path,
            "curation_ratios",
            table.to_arrays(),
            {"params": RATIO_PARAMS, "store_created": created, "computed": utc_now()},
        )

    if defer is None:
        write()
    else:
        defer.append(write)
    return table, False


# --------------------------------------------------------------------------------------------
# decisions
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CurationParams:
    """Settings of ``gkdata build-ajd`` (the paper's values by default).

    Attributes:
        keep_above: rule keep when ``ratio > keep_above``.
        drop_below: rule drop when ``ratio < drop_below``; between the two: pending.
        size: side of the square AJD images, pixels (the paper remaps to 512 x 512).
        pending: ``exclude`` pending images from the AJD store, or ``include`` them.
    """

    keep_above: float = 0.8
    drop_below: float = 0.2
    size: int = 512
    pending: str = "exclude"

    def __post_init__(self) -> None:
        for name in ("keep_above", "drop_below"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a number in [0, 1]; got {v!r}")
        if self.drop_below > self.keep_above:
            raise ValueError(f"drop_below ({self.drop_below}) must not exceed keep_above ({self.keep_above})")
        if isinstance(self.size, bool) or not isinstance(self.size, int) or not 16 <= self.size <= 8192:
            raise ValueError(f"size must be an integer in [16, 8192]; got {self.size!r}")
        if self.pending not in PENDING_MODES:
            raise ValueError(f"pending must be one of {', '.join(PENDING_MODES)}; got {self.pending!r}")


@dataclass(frozen=True)
class Decision:
    """The curation decision of one image.

    Attributes:
        key: sample key.
        ratio: coverage ratio, None when the image has none.
        grasps: grasp count.
        decision: ``keep``, ``drop`` or ``pending`` (in force: reviewer over rule).
        origin: ``rule`` or the name of the reviewer whose decision is in force.
        rule: what the ratio rules alone decide.
        reason: why it was dropped: a :data:`DROP_REASONS` entry, ``ratio_below`` (rule), or the
            reviewer's reason; None otherwise (a reviewer's keep may carry a note).
        reviewed: the journal's effective decision for the key (``keep``, ``reject``, ``skip``) or None.
    """

    key: str
    ratio: float | None
    grasps: int
    decision: str
    origin: str
    rule: str
    reason: str | None = None
    reviewed: str | None = None


def rule_decision(ratio: float, *, keep_above: float = 0.8, drop_below: float = 0.2) -> str:
    """``keep`` if ``ratio > keep_above``, ``drop`` if ``ratio < drop_below``, else ``pending``."""
    if ratio > keep_above:
        return "keep"
    if ratio < drop_below:
        return "drop"
    return "pending"


def decide(
    table: RatioTable, params: CurationParams, effective: Mapping[str, JournalEntry] | None = None
) -> list[Decision]:
    """Rule decisions for every image of ``table``, with reviewers' keep / reject over them.

    Args:
        table: the store's ratios.
        params: thresholds.
        effective: the journal's effective decision per key (:attr:`JournalState.effective`);
            keys not in ``table`` are ignored.

    Returns:
        One :class:`Decision` per key, in store order.
    """
    effective = effective or {}
    out: list[Decision] = []
    for i, key in enumerate(table.keys):
        n = int(table.grasps[i])
        e = effective.get(key)
        reviewed = e.decision if e is not None else None
        if table.reason[i]:
            out.append(Decision(key, None, n, "drop", "rule", "drop", table.reason[i], reviewed))
            continue
        r = float(table.ratio[i])
        rule = rule_decision(r, keep_above=params.keep_above, drop_below=params.drop_below)
        if e is not None and e.decision == "keep":
            out.append(Decision(key, r, n, "keep", e.reviewer, rule, e.reason, reviewed))
        elif e is not None and e.decision == "reject":
            out.append(Decision(key, r, n, "drop", e.reviewer, rule, e.reason, reviewed))
        else:
            out.append(
                Decision(key, r, n, rule, "rule", rule, "ratio_below" if rule == "drop" else None, reviewed)
            )
    return out


def review_queue(decisions: Sequence[Decision], *, order: str = "ratio") -> list[Decision]:
    """The images a reviewer still has to look at: those whose decision is ``pending``.

    Never-seen images come first, images a reviewer skipped after them (so a new session
    continues where the last one stopped); within each group by ``order``: ``ratio`` (lowest
    coverage first, ties by key) or ``key``.
    """
    if order not in ("ratio", "key"):
        raise ValueError(f"order must be 'ratio' or 'key'; got {order!r}")
    pending = [d for d in decisions if d.decision == "pending"]
    if order == "ratio":

        def sort_key(d: Decision) -> Any:
            return (d.reviewed == "skip", d.ratio if d.ratio is not None else -1.0, d.key)
    else:

        def sort_key(d: Decision) -> Any:
            return (d.reviewed == "skip", d.key)

    return sorted(pending, key=sort_key)


def ratio_histogram(ratios: npt.ArrayLike, bins: int = 10) -> dict[str, list[Any]]:
    """Histogram of ratios over ``[0, 1]`` in ``bins`` equal bins (1.0 in the last); NaN left out.

    Returns ``{"edges": [bins + 1 floats], "counts": [bins ints]}``."""
    r = np.asarray(ratios, np.float64)
    r = r[np.isfinite(r)]
    counts, edges = np.histogram(np.clip(r, 0.0, 1.0), bins=bins, range=(0.0, 1.0))
    return {"edges": [round(float(e), 6) for e in edges], "counts": [int(c) for c in counts]}


# --------------------------------------------------------------------------------------------
# resizing through one affine
# --------------------------------------------------------------------------------------------


def _scale_of(matrix: np.ndarray) -> float:
    return math.sqrt(abs(float(np.linalg.det(np.asarray(matrix, np.float64)[:, :2]))))


def _prefilter(img: np.ndarray, scale: float) -> np.ndarray:
    """Gaussian low-pass before a downscale by ``scale`` < 1 (sigma ``(1/scale - 1) / 2``, odd,
    centred kernel: no shift, so the one affine stays exact); unchanged for ``scale >= 1``."""
    if scale >= 1.0:
        return img
    sigma = (1.0 / scale - 1.0) / 2.0
    return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)


def warp_image(img: np.ndarray, matrix: npt.ArrayLike, size: tuple[int, int]) -> np.ndarray:
    """An RGB (or single-channel) image through a 2x3 affine ``matrix`` to ``size`` (width, height).

    Anti-aliased: a Gaussian prefilter matched to the scale, then ``cv2.warpAffine`` with
    ``INTER_LINEAR`` (``warpAffine`` has no ``INTER_AREA``); padding is 0. Same dtype as ``img``.
    """
    m = np.asarray(matrix, np.float64)
    src = _prefilter(np.ascontiguousarray(img), _scale_of(m))
    return cv2.warpAffine(
        src,
        m,
        (int(size[0]), int(size[1])),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def warp_depth(
    depth: np.ndarray, matrix: npt.ArrayLike, size: tuple[int, int], *, min_valid: float = 0.5
) -> np.ndarray:
    """A depth map (float32 metres, NaN invalid) through ``matrix`` without NaN bleeding.

    Normalised convolution: the depth with invalid pixels set to 0 and the validity (1 / 0) are
    prefiltered and warped alike; the result is their quotient, so a value is a weighted mean of
    valid depths only (never pulled towards 0), and NaN where less than ``min_valid`` of the
    pixel's footprint was valid (holes stay holes, one stray NaN does not grow). Padding is NaN.

    Returns:
        ``(size[1], size[0])`` float32 metres, NaN invalid.
    """
    d = np.asarray(depth, np.float32)
    m = np.asarray(matrix, np.float64)
    valid = np.isfinite(d)
    num = warp_image(np.where(valid, d, np.float32(0.0)).astype(np.float32), m, size)
    den = warp_image(valid.astype(np.float32), m, size)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den
    out[~(den >= min_valid)] = np.nan
    return out.astype(np.float32)


def warp_mask(mask: np.ndarray, matrix: npt.ArrayLike, size: tuple[int, int]) -> np.ndarray:
    """A label mask through ``matrix`` with ``INTER_NEAREST`` (labels never mix); padding 0."""
    return cv2.warpAffine(
        np.ascontiguousarray(mask),
        np.asarray(matrix, np.float64),
        (int(size[0]), int(size[1])),
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def resize_sample(sample: Sample, size: int) -> tuple[Sample, np.ndarray]:
    """The sample letterboxed to ``size x size``: RGB, depths, mask and grasps through ONE affine
    (:func:`gkdata.geometry.letterbox_matrix`); every grasp kept as stored (no dedupe).

    Returns:
        ``(resized sample, matrix)``: matrix 2x3 float64 mapping source pixels to AJD pixels.
    """
    if sample.rgb is None:
        raise ValueError(f"{sample.key}: no RGB image to resize")
    h, w = sample.rgb.shape[:2]
    m = letterbox_matrix((w, h), (size, size))
    dst = (size, size)

    def opt(arr: np.ndarray | None, fn: Callable[..., np.ndarray]) -> np.ndarray | None:
        return None if arr is None else fn(arr, m, dst)

    def grasps(g: np.ndarray | None) -> np.ndarray | None:
        return None if g is None else affine_grasps(g, m)

    out = Sample(
        key=sample.key,
        source=sample.source,
        rgb=warp_image(sample.rgb, m, dst),
        depth=opt(sample.depth, warp_depth),
        stereo_depth=opt(sample.stereo_depth, warp_depth),
        mask=opt(sample.mask, warp_mask),
        grasps=grasps(sample.grasps),
        neg_grasps=grasps(sample.neg_grasps),
        object_id=sample.object_id,
        background=sample.background,
        files=list(sample.files),
        problems=list(sample.problems),
    )
    return out, m


# --------------------------------------------------------------------------------------------
# building the AJD store
# --------------------------------------------------------------------------------------------


def _sample_attr(store: Store, key: str, name: str) -> str | None:
    """A sample group attribute as stored (the provenance ``files`` JSON, say), without reading arrays."""
    a = store.group(key).attrs
    return str(a[name]) if name in a else None


def _extra_of(d: Decision) -> dict[str, Any]:
    return {"ratio": d.ratio, "decision": d.decision, "origin": d.origin, "reason": d.reason}


def decisions_csv(decisions: Sequence[Decision]) -> str:
    """The ``--report`` CSV: header ``key,ratio,grasps,decision,origin``, one row per image in store
    order; ratio with 6 decimals, empty when the image has none."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["key", "ratio", "grasps", "decision", "origin"])
    for d in decisions:
        w.writerow([d.key, "" if d.ratio is None else f"{d.ratio:.6f}", d.grasps, d.decision, d.origin])
    return buf.getvalue()


def _report(
    decisions: Sequence[Decision],
    selected: Sequence[Decision],
    params: CurationParams,
    *,
    source: Path,
    output: Path,
    cached: bool,
    ratio_seconds: float,
    journal: dict[str, Any],
) -> dict[str, Any]:
    counts = Counter(d.decision for d in decisions)
    by_reason: Counter[str] = Counter()
    for d in decisions:
        if d.decision == "drop":
            by_reason["reviewer" if d.origin != "rule" else (d.reason or "ratio_below")] += 1
    total = int(sum(d.grasps for d in decisions))
    g_out = [d.grasps for d in selected]
    return {
        "format": REPORT_FORMAT,
        "format_version": REPORT_VERSION,
        "source": str(source),
        "output": str(output),
        "params": asdict(params),
        "samples": len(decisions),
        "kept": counts.get("keep", 0),
        "dropped": counts.get("drop", 0),
        "pending": counts.get("pending", 0),
        "in_output": len(selected),
        "dropped_by_reason": dict(sorted(by_reason.items())),
        "decided_by": dict(sorted(Counter(d.origin for d in decisions).items())),
        "ratio_histogram": ratio_histogram([d.ratio for d in decisions if d.ratio is not None]),
        "grasps": {
            "total": total,
            "in_output": int(sum(g_out)),
            "share_in_output": (sum(g_out) / total) if total else 0.0,
            "per_image_in_output": {
                "min": int(min(g_out, default=0)),
                "mean": float(np.mean(g_out)) if g_out else 0.0,
                "max": int(max(g_out, default=0)),
            },
            "per_image_all": {
                "min": int(min((d.grasps for d in decisions), default=0)),
                "mean": float(np.mean([d.grasps for d in decisions])) if decisions else 0.0,
                "max": int(max((d.grasps for d in decisions), default=0)),
            },
        },
        "ratios": {"cached": cached, "seconds": round(ratio_seconds, 4)},
        "journal": journal,
    }


def build_ajd(
    source: str | os.PathLike[str],
    out: str | os.PathLike[str],
    params: CurationParams,
    *,
    progress: Progress | None = None,
) -> tuple[dict[str, Any], list[Decision]]:
    """Build (or bring up to date) the AJD store at ``out`` (:func:`_build_ajd` has the steps); the
    ratio cache is written into ``source`` only after the AJD store is complete, so a build that
    fails leaves ``source`` as it was."""
    deferred: list[Callable[[], None]] = []
    result = _build_ajd(source, out, params, progress=progress, defer=deferred)
    for write in deferred:
        write()
    return result


def _build_ajd(
    source: str | os.PathLike[str],
    out: str | os.PathLike[str],
    params: CurationParams,
    *,
    progress: Progress | None,
    defer: list[Callable[[], None]],
) -> tuple[dict[str, Any], list[Decision]]:
    """Build (or bring up to date) the AJD store at ``out`` from the Jacquard store ``source``.

    1. ratios: from the source's cache, else computed and cached (:func:`ratios_for_store`);
    2. decisions: rules, then the reviewers' decisions of the journal ``<source>.review.jsonl``;
    3. the kept images (and the pending ones with ``pending="include"``), in source order, resized
       to ``params.size`` (:func:`resize_sample`) with ``extra = {ratio, decision, origin, reason}``.

    Incremental and idempotent: a sample already in an AJD store at ``out`` that was built with the
    same size and resize version from the same source files is copied as it is stored (no
    re-resizing; only its ``extra`` is updated); only new samples are resized. When nothing at all
    changed the file is left untouched (``report["written"]`` is False). The store is written by
    :class:`gkdata.store.StoreBuilder`: ``out`` is never half-written.

    Returns:
        ``(report, decisions)``: the report (``schemas/ajd-report.schema.json``) and every
        image's decision in source order.

    Raises:
        CurationError: ``out`` is the source, or exists and is not an AJD store built by this
            function; the source or the journal cannot be read.
    """
    from gkdata.journal import JournalError
    from gkdata.store import StoreBuilder, StoreError, open_store, read_derived

    t0 = time.perf_counter()
    src_path = Path(source)
    out_path = Path(out)
    if out_path.resolve() == src_path.resolve():
        raise CurationError(f"{out_path}: the AJD store cannot be the source store itself; choose another -o")
    try:
        with open_store(src_path) as s:
            kind = s.source
    except StoreError as exc:
        raise CurationError(str(exc)) from None
    if kind != "jacquard":
        raise CurationError(
            f"{src_path}: a {kind} store; build-ajd curates a Jacquard store (gkdata ingest jacquard)"
        )
    try:
        table, cached = ratios_for_store(src_path, progress=progress, defer=defer)
    except StoreError as exc:
        raise CurationError(str(exc)) from None
    t_ratio = time.perf_counter() - t0
    try:
        jstate = read_journal(journal_path(src_path))
    except JournalError as exc:
        raise CurationError(str(exc)) from None
    decisions = decide(table, params, jstate.effective)
    selected = [
        d
        for d in decisions
        if d.decision == "keep" or (params.pending == "include" and d.decision == "pending")
    ]
    build = {"size": params.size, "resize_version": RESIZE_VERSION, "ratio_params": RATIO_PARAMS}
    keyset = set(table.keys)
    journal = {
        "path": str(jstate.path),
        "entries": len(jstate.entries),
        "truncated": jstate.truncated,
        "unknown_keys": len({k for k in jstate.effective if k not in keyset}),
    }

    store = open_store(src_path)
    existing: Store | None = None
    derived: tuple[dict[str, np.ndarray], dict[str, Any]] | None = None
    old_extra: dict[str, dict[str, Any]] = {}
    try:
        if out_path.exists():
            try:
                existing = open_store(out_path)
                derived = read_derived(existing, "curation")
            except StoreError as exc:
                raise CurationError(
                    f"{out_path} exists and is not a gkdata store ({exc}); remove it or choose another -o"
                ) from None
            if derived is None or existing.source != "ajd":
                raise CurationError(
                    f"{out_path} exists and is not an AJD store made by build-ajd; remove it or choose another -o"
                )
            old_attrs = derived[1]
            if old_attrs.get("build") != build:
                existing.close()
                existing = None  # other size or resize version: resize everything again
            else:
                old_extra = {k: existing.extra(k) for k in existing.keys}
        reuse: dict[str, bool] = {}
        for d in selected:
            reuse[d.key] = (
                existing is not None
                and d.key in old_extra
                and _sample_attr(existing, d.key, "files") == _sample_attr(store, d.key, "files")
            )
        report = _report(
            decisions,
            selected,
            params,
            source=src_path,
            output=out_path,
            cached=cached,
            ratio_seconds=t_ratio,
            journal=journal,
        )
        up_to_date = (
            existing is not None
            and list(existing.keys) == [d.key for d in selected]
            and all(reuse.values())
            and all(old_extra[d.key] == _extra_of(d) for d in selected)
            and derived is not None
            and derived[1].get("params") == asdict(params)
        )
        report["resized"] = 0 if up_to_date else sum(not r for r in reuse.values())
        report["copied"] = len(selected) if up_to_date else sum(reuse.values())
        report["unchanged_samples"] = sum(
            1 for d in selected if reuse[d.key] and old_extra.get(d.key) == _extra_of(d)
        )
        report["written"] = not up_to_date
        report["finished"] = utc_now()
        report["seconds"] = round(time.perf_counter() - t0, 4)
        if up_to_date:
            return report, decisions
        curation_arrays = {
            "keys": np.asarray([d.key for d in decisions], dtype=object),
            "ratio": np.asarray([np.nan if d.ratio is None else d.ratio for d in decisions], np.float64),
            "grasps": np.asarray([d.grasps for d in decisions], np.int64),
            "decision": np.asarray([d.decision for d in decisions], dtype=object),
            "origin": np.asarray([d.origin for d in decisions], dtype=object),
        }
        with StoreBuilder(
            out_path, source="ajd", codec=str(store.h5.attrs.get("codec", "gzip")), creator="gkdata build-ajd"
        ) as b:
            for i, d in enumerate(selected):
                if reuse[d.key]:
                    assert existing is not None
                    b.copy_sample(existing, d.key, extra=_extra_of(d))
                else:
                    try:
                        resized, _ = resize_sample(store[d.key], params.size)
                    except ValueError as exc:  # a sample the store lost its image of
                        raise CurationError(f"{src_path}: {exc}; the store is damaged") from None
                    b.add_sample(resized, extra=_extra_of(d))
                if progress is not None:
                    progress("build", i + 1, len(selected))
            b.set_derived(
                "curation",
                curation_arrays,
                {
                    "params": asdict(params),
                    "build": build,
                    "source": src_path.name,
                    "journal_entries": len(jstate.entries),
                },
            )
            report["seconds"] = round(time.perf_counter() - t0, 4)
            b.set_report(report)
        return report, decisions
    finally:
        store.close()
        if existing is not None:
            existing.close()


# --------------------------------------------------------------------------------------------
# review: rerun logging
# --------------------------------------------------------------------------------------------

#: Class ids of the review annotation context (logged static at ``review``).
_CLASS_OBJECT, _CLASS_COVERED, _CLASS_UNCOVERED, _CLASS_GRASP = 1, 2, 3, 4
_REVIEW_CLASSES = {
    0: ("background", (0, 0, 0, 0)),
    _CLASS_OBJECT: ("object", (0, 255, 255, 80)),
    _CLASS_COVERED: ("covered", (0, 200, 0, 110)),
    _CLASS_UNCOVERED: ("uncovered", (255, 0, 0, 140)),
    _CLASS_GRASP: ("grasp", (255, 220, 0, 255)),
}


def review_paths(key: str) -> dict[str, str]:
    """Entity paths of one review item, all under ``review/<key>/``: ``rgb``, ``mask``, ``grasps``,
    ``covered``, ``uncovered`` (``review/<key>/coverage/...``) and ``info``. The key is escaped as
    ``rerun.escape_entity_path_part`` does."""
    import rerun as rr

    root = f"review/{rr.escape_entity_path_part(key)}"
    return {
        "rgb": f"{root}/rgb",
        "mask": f"{root}/mask",
        "grasps": f"{root}/grasps",
        "covered": f"{root}/coverage/covered",
        "uncovered": f"{root}/coverage/uncovered",
        "info": f"{root}/info",
    }


def log_review_context(rec: rr.RecordingStream) -> None:
    """The static AnnotationContext of the review classes at ``review``."""
    import rerun as rr

    classes = [
        rr.ClassDescription(info=rr.AnnotationInfo(id=i, label=label, color=color))
        for i, (label, color) in _REVIEW_CLASSES.items()
    ]
    rec.log("review", rr.AnnotationContext(classes), static=True)


def review_info_markdown(d: Decision, *, position: int, total: int) -> str:
    """Text panel of a review item: key, ratio, grasp count, queue position."""
    ratio = "none" if d.ratio is None else f"{d.ratio:.3f}"
    lines = [
        f"## `{d.key}`",
        "",
        f"- ratio: {ratio}",
        f"- grasps: {d.grasps}",
        f"- queue: {position} of {total}",
        f"- rule: {d.rule}",
    ]
    if d.reviewed:
        lines.append(f"- previously: {d.reviewed} ({d.origin if d.origin != 'rule' else 'a reviewer'})")
    return "\n".join(lines) + "\n"


def log_review_item(
    rec: rr.RecordingStream, sample: Sample, d: Decision, *, position: int, total: int
) -> dict[str, str]:
    """Log one pending image for review at ``position`` of the ``queue`` timeline.

    RGB; the object mask as an overlay; every grasp rectangle (closed line strips); the covered
    (object AND union of rectangles) and uncovered (object minus union) parts; a markdown panel
    with key, ratio, grasp count and queue position. Returns ``name -> entity path`` logged.
    """
    import rerun as rr

    paths = review_paths(sample.key)
    rec.set_time("queue", sequence=int(position))
    logged: dict[str, str] = {}

    def put(name: str, archetype: Any) -> None:
        rec.log(paths[name], archetype)
        logged[name] = paths[name]

    if sample.rgb is not None:
        put("rgb", rr.Image(np.asarray(sample.rgb), color_model="RGB"))
    grasps = np.zeros((0, 5), np.float32) if sample.grasps is None else as_grasps(sample.grasps)
    if sample.mask is not None:
        obj = np.asarray(sample.mask) > 0
        put("mask", rr.SegmentationImage(np.where(obj, _CLASS_OBJECT, 0).astype(np.uint8), draw_order=1.0))
        union = grasp_union_mask(grasps, obj.shape)
        put(
            "covered",
            rr.SegmentationImage(np.where(obj & union, _CLASS_COVERED, 0).astype(np.uint8), draw_order=2.0),
        )
        put(
            "uncovered",
            rr.SegmentationImage(
                np.where(obj & ~union, _CLASS_UNCOVERED, 0).astype(np.uint8), draw_order=2.0
            ),
        )
    corners = grasps_to_corners(grasps)
    strips = np.concatenate([corners, corners[:, :1]], axis=1)
    put(
        "grasps",
        rr.LineStrips2D(strips, class_ids=_CLASS_GRASP, radii=rr.Radius.ui_points(1.0), draw_order=10.0),
    )
    put(
        "info",
        rr.TextDocument(
            review_info_markdown(d, position=position, total=total), media_type=rr.MediaType.MARKDOWN
        ),
    )
    return logged


@dataclass
class ReviewViewer:
    """Where a review session's recording goes. ``rec`` is the stream; :meth:`close` flushes it,
    closes an .rrd file and stops a web viewer process this session started."""

    rec: Any
    mode: str
    path: Path | None = None
    url: str | None = None
    process: Any = None
    _closed: bool = field(default=False, repr=False)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()
            if self.process is not None and self.process.poll() is None:
                self.process.terminate()
                try:
                    self.process.wait(timeout=5)
                except Exception:
                    self.process.kill()
                    self.process.wait()


def open_review_viewer(
    mode: str,
    *,
    path: str | os.PathLike[str] | None = None,
    web_port: int = 9090,
    grpc_port: int = 9876,
    recording_id: str = "review",
) -> ReviewViewer:
    """Start the recording of a review session.

    Args:
        mode: ``save`` (write the .rrd ``path``; headless), ``spawn`` (a native viewer; needs a
            display) or ``web`` (a gRPC server bound to 127.0.0.1 and the bundled viewer binary
            run with ``--serve-web --bind 127.0.0.1``; nothing listens on other interfaces).
        path: the .rrd file for ``save`` (overwritten; its folder must exist).

    Raises:
        ValueError: unknown mode or missing path; RuntimeError: the viewer could not be started.
    """
    import subprocess

    import rerun as rr
    import rerun.blueprint as rrb

    blueprint = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="image", origin="/review"),
            rrb.TextDocumentView(name="info", origin="/review"),
            column_shares=[3, 1],
        )
    )
    rec = rr.RecordingStream("gkdata-review", recording_id=recording_id)
    if mode == "save":
        if path is None:
            raise ValueError("review viewer 'save' needs a path for the .rrd file")
        p = Path(path)
        if not p.parent.is_dir():
            raise FileNotFoundError(f"{p}: folder {p.parent} does not exist")
        rec.save(str(p), default_blueprint=blueprint)
        viewer = ReviewViewer(rec, mode, path=p)
    elif mode == "spawn":
        rec.spawn(default_blueprint=blueprint)
        viewer = ReviewViewer(rec, mode)
    elif mode == "web":
        from gkdata import viz

        viz._check_port_free(int(grpc_port), "gRPC data port")
        viz._check_port_free(int(web_port), "web viewer port")
        sink = rr.GrpcServerSink(bind_ip=viz.LOCALHOST, port=int(grpc_port))
        rec.set_sinks(sink, default_blueprint=blueprint)
        uri = str(sink.uri)
        cmd = [
            viz._rerun_executable(),
            "--serve-web",
            "--bind",
            viz.LOCALHOST,
            "--web-viewer-port",
            str(int(web_port)),
            uri,
        ]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        from urllib.parse import quote

        url = f"http://{viz.LOCALHOST}:{int(web_port)}/?url={quote(uri, safe='')}"
        viewer = ReviewViewer(rec, mode, url=url, process=proc)
    else:
        raise ValueError(f"unknown review viewer {mode!r}; expected save, spawn or web")
    log_review_context(rec)
    return viewer


def _json_default(o: Any) -> Any:  # pragma: no cover - numpy scalars in reports
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o).__name__)


def report_json(report: Mapping[str, Any]) -> str:
    """The report as indented strict JSON (numpy scalars converted, non-finite floats as null)."""
    from gkdata.outputs import dumps

    return dumps(report, indent=2, default=_json_default)
