"""The AJD's selection ratio of an image, and the ratios of a whole store (cached in it).

The paper (section "Jacquard Dataset") selects images by the ratio of the union of all grasp
rectangles to the object's mask::

    ratio = |union of the image's grasp rectangles  AND  object mask| / |object mask|

Rectangles are the full ``w x h`` rectangles of CONVENTIONS.md (``grasps_to_corners``). Mask
pixels are unit squares centred on integer coordinates: pixel ``(x, y)`` covers
``[x - 0.5, x + 0.5] x [y - 0.5, y + 0.5]``. :func:`coverage_ratio` samples the union at pixel
centres (a mask pixel counts as covered when its centre lies in some rectangle), rasterising each
rectangle on its own with 1/16 px vertex precision; :func:`coverage_ratio_exact` is the exact
polygon computation (shapely), the reference it is tested against.

Images without a mask, with an empty mask or without grasps have no ratio; they are dropped with
that reason (:data:`DROP_REASONS`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt
import shapely

from gkdata.geometry import as_grasps, grasps_to_corners, grasps_to_polygons
from gkdata.sample import Sample

from .journal import utc_now

if TYPE_CHECKING:  # pragma: no cover
    from gkdata.store import Store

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

_SHIFT = 4
_ONE = 1 << _SHIFT
_INSET = 0.5  # px per side, see grasp_union_mask

Progress = Callable[[str, int, int], None]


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
