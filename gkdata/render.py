# Longer than 600 lines because the vectorised renderer, its loop reference (what the tests check it
# against), the compact store form and the store pass are one contract that changes together.
"""Keypoint ground truth for GKNet: grasps -> heatmaps, offsets and indices (numpy only).

Follows ``../shared/CONVENTIONS.md`` ("Keypoint ground truth") and the paper's "Network loss
functions" and "Jacquard Dataset" sections:

* Output stride ``R``: an input point ``p`` maps to ``p / R``; its heatmap pixel is ``floor(p / R)``,
  its offset target ``p / R - floor(p / R)`` in ``[0, 1)``.
* Left-middle and right-middle keypoints ``lm = c - w/2 u``, ``rm = c + w/2 u`` go to the heatmap
  channel of the grasp's orientation class ``round((theta + pi/2) C / pi) mod C``; the centre
  ``ct = c`` to the single centre channel.
* Collision-free mapping (the paper's "first grasp processed wins"): grasps are taken in stored
  order; one whose integer ``lm`` pixel is already used by a kept grasp's ``lm``, or whose ``rm``
  pixel is used by a kept grasp's ``rm`` (whatever the class), is left out. A grasp whose
  keypoints fall outside the heatmap is left out and counted apart (``dropped_outside``).
* Duplicates are not collisions. A grasp on the map *repeats an earlier grasp's keypoints* when
  its key ``(lm pixel, rm pixel, orientation class)`` -- the integer heatmap cells
  ``floor(p / R)`` of ``lm`` and ``rm`` and the class ``round((theta + pi/2) C / pi) mod C``, all
  computed after the affine that maps the image to the network input (the letterbox of
  :func:`render_store`) -- equals that of a grasp earlier in stored order (kept or not). Such a
  grasp would draw the very peaks the earlier one draws (Jacquard's jaw-size variants: the same
  ``x;y;theta;opening``, another jaw size); it is left out and counted as ``duplicate_keypoints``.
  The centre cell is not part of the key: it is the midpoint of ``lm`` and ``rm``, and on the 10
  real Jacquard samples adding it changes no count. Every other left-out grasp on the map is a
  real collision (``dropped_collision``); the first grasp of each key is a *distinct* grasp, so
  per image ``kept + dropped_collision = distinct grasps`` and
  ``kept + dropped_collision + duplicate_keypoints + dropped_outside = N``. The collision rate is
  ``dropped_collision / distinct grasps``. (A duplicate never changes what is kept: its ``lm``
  pixel is the earlier grasp's, so it could not be kept anyway.)
* Peaks are Gaussians of diameter ``2r + 1``, sigma = diameter / 6, merged by element-wise maximum
  and clipped at the border. The radius ``r``:
    - ``corrected`` (default): CornerNet's corrected Gaussian radius for min overlap 0.7 of the
      rectangle ``(w / R, h / R)`` in heatmap pixels;
    - ``legacy``: what GKNet's released code draws: CenterNet's uncorrected formula fed
      ``w = |lm - rm|`` on the output map and a height fixed at 20 input pixels (radius ~2 in
      practice, ~2.8x the corrected one);
    - ``fixed:N``: radius N for every grasp.
  The same radius is used on lm, rm and ct.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gkdata.geometry import angle_to_class, as_grasps, grasps_to_keypoints

__all__ = [
    "RenderSettings",
    "Targets",
    "gaussian_radius",
    "gaussian_radius_legacy",
    "render_targets",
    "render_targets_loop",
    "pad_targets",
]

LEGACY_HEIGHT = 20.0  # input pixels; the released GKNet sampler's fixed rectangle height


@dataclass(frozen=True)
class RenderSettings:
    """How ground truth is drawn.

    Args:
        input_size: (width, height) of the network input, pixels.
        num_classes: orientation classes C (18 Cornell, 36 Jacquard / AJD).
        stride: output stride R.
        radius: ``corrected``, ``legacy`` or ``fixed:N``.
        min_overlap: the Gaussian radius formula's minimum IoU.
    """

    input_size: tuple[int, int] = (512, 512)
    num_classes: int = 36
    stride: int = 4
    radius: str = "corrected"
    min_overlap: float = 0.7

    def __post_init__(self) -> None:
        if self.num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {self.num_classes}")
        if self.stride < 1:
            raise ValueError(f"stride must be >= 1, got {self.stride}")
        w, h = self.input_size
        if w % self.stride or h % self.stride or w <= 0 or h <= 0:
            raise ValueError(f"input size {w}x{h} must be positive multiples of the stride {self.stride}")
        if not (self.radius in ("corrected", "legacy") or _fixed_radius(self.radius) is not None):
            raise ValueError(
                f"radius must be 'corrected', 'legacy' or 'fixed:N' (N >= 0), got {self.radius!r}"
            )

    @property
    def output_size(self) -> tuple[int, int]:
        """(width, height) of the heatmaps."""
        return self.input_size[0] // self.stride, self.input_size[1] // self.stride

    def to_dict(self) -> dict[str, Any]:
        # what dataclasses.asdict gives (every field a plain value), without its deep copies:
        # this runs once per rendered image
        return {
            "input_size": list(self.input_size),
            "num_classes": self.num_classes,
            "stride": self.stride,
            "radius": self.radius,
            "min_overlap": self.min_overlap,
        }


def _fixed_radius(spec: str) -> int | None:
    if not spec.startswith("fixed:"):
        return None
    try:
        n = int(spec[6:])
    except ValueError:
        return None
    return n if n >= 0 else None


@dataclass
class Targets:
    """Ground truth of one image. K = number of kept grasps, N = number of input grasps.

    Heatmaps ``lm``, ``rm``: (C, H/R, W/R) float32 in [0, 1]; ``ct``: (1, H/R, W/R).
    ``lm_offset`` / ``rm_offset`` / ``ct_offset``: (K, 2) float32, (x, y) in [0, 1).
    ``lm_index`` / ``rm_index`` / ``ct_index``: (K,) int64 flat spatial index ``y * (W/R) + x``.
    ``classes``: (K,) int64 orientation class; ``radius``: (K,) int64; ``grasp_index``: (K,) int64,
    which input grasp each kept one is. ``kept``: (N,) bool. ``dropped_collision``: grasps left out
    by a real collision; ``duplicate_keypoints``: grasps left out because they repeat an earlier
    grasp's keypoints (module docstring); ``dropped_outside``: grasps off the map.
    """

    lm: np.ndarray
    rm: np.ndarray
    ct: np.ndarray
    lm_offset: np.ndarray
    rm_offset: np.ndarray
    ct_offset: np.ndarray
    lm_index: np.ndarray
    rm_index: np.ndarray
    ct_index: np.ndarray
    classes: np.ndarray
    radius: np.ndarray
    grasp_index: np.ndarray
    kept: np.ndarray
    dropped_collision: int = 0
    dropped_outside: int = 0
    settings: dict[str, Any] = field(default_factory=dict)
    duplicate_keypoints: int = 0

    @property
    def num_kept(self) -> int:
        return int(len(self.grasp_index))

    @property
    def distinct_grasps(self) -> int:
        """Grasps on the map that repeat no earlier grasp's keypoints: ``kept + dropped_collision``."""
        return self.num_kept + self.dropped_collision


def _radius_formula(
    height: np.ndarray, width: np.ndarray, min_overlap: float, *, corrected: bool
) -> np.ndarray:
    h = np.asarray(height, np.float64)
    w = np.asarray(width, np.float64)
    a1, b1, c1 = 1.0, h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    a2, b2, c2 = 4.0, 2 * (h + w), (1 - min_overlap) * w * h
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    sq1 = np.sqrt(np.maximum(b1**2 - 4 * a1 * c1, 0))
    sq2 = np.sqrt(np.maximum(b2**2 - 4 * a2 * c2, 0))
    sq3 = np.sqrt(np.maximum(b3**2 - 4 * a3 * c3, 0))
    if corrected:
        r1, r2, r3 = (b1 - sq1) / (2 * a1), (b2 - sq2) / (2 * a2), (b3 + sq3) / (2 * a3)
    else:  # CenterNet's gaussian_radius as released: no division by 2a, the other root twice
        r1, r2, r3 = (b1 + sq1) / 2, (b2 + sq2) / 2, (b3 + sq3) / 2
    return np.minimum(np.minimum(r1, r2), r3)


def gaussian_radius(height: np.ndarray, width: np.ndarray, min_overlap: float = 0.7) -> np.ndarray:
    """CornerNet's corrected radius (float) such that a box shifted by it keeps IoU >= min_overlap."""
    return _radius_formula(height, width, min_overlap, corrected=True)


def gaussian_radius_legacy(height: np.ndarray, width: np.ndarray, min_overlap: float = 0.7) -> np.ndarray:
    """CenterNet's uncorrected formula, as GKNet's released code calls it."""
    return _radius_formula(height, width, min_overlap, corrected=False)


def _radii(g: np.ndarray, lm: np.ndarray, rm: np.ndarray, s: RenderSettings) -> np.ndarray:
    fixed = _fixed_radius(s.radius)
    if fixed is not None:
        return np.full(len(g), fixed, np.int64)
    if s.radius == "legacy":
        w = np.linalg.norm((rm - lm) / s.stride, axis=1)
        r = gaussian_radius_legacy(np.full(len(g), LEGACY_HEIGHT / s.stride), w, s.min_overlap)
    else:
        r = gaussian_radius(g[:, 3] / s.stride, g[:, 2] / s.stride, s.min_overlap)
    return np.maximum(0, np.floor(r)).astype(np.int64)


def _collision_free(
    lm_pix: np.ndarray, rm_pix: np.ndarray, classes: np.ndarray, inside: np.ndarray
) -> tuple[np.ndarray, int]:
    """Stored order, first wins: a grasp is kept unless its lm pixel is a kept lm's or its rm pixel
    a kept rm's. Returns the kept mask (N,) and how many of the others repeat an earlier grasp's
    key ``(lm pixel, rm pixel, class)`` (duplicates, not collisions). (Sequential by definition;
    O(N) with hash sets.)"""
    kept = np.zeros(len(lm_pix), bool)
    used_l: set[int] = set()
    used_r: set[int] = set()
    seen: set[tuple[int, int, int]] = set()
    ls, rs, cs = (
        lm_pix.tolist(),
        rm_pix.tolist(),
        classes.tolist(),
    )  # Python ints: no numpy scalar per element
    keep = []
    duplicates = 0
    for i in np.flatnonzero(inside).tolist():
        a, b = ls[i], rs[i]
        key = (a, b, cs[i])
        if key in seen:
            duplicates += 1
            continue
        seen.add(key)
        if a in used_l or b in used_r:
            continue
        used_l.add(a)
        used_r.add(b)
        keep.append(i)
    kept[keep] = True
    return kept, duplicates


def _stencil(radius: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The Gaussians of radii ``radius`` (K,) on a common ``(2 rmax + 1)^2`` grid: offsets
    ``dx``, ``dy`` (D, D), values (K, D, D) float32 (tails below float32 eps of the peak cut to
    0) and which grid cells lie within each radius (K, D, D)."""
    rmax = int(radius.max())
    d = np.arange(-rmax, rmax + 1)
    dy, dx = np.meshgrid(d, d, indexing="ij")  # (D, D)
    sigma = (2 * radius + 1) / 6.0  # (K,)
    val = np.exp(-(dx[None] ** 2 + dy[None] ** 2) / (2 * sigma[:, None, None] ** 2))  # (K, D, D)
    within = (np.abs(dx)[None] <= radius[:, None, None]) & (np.abs(dy)[None] <= radius[:, None, None])
    val = np.where(val < np.finfo(np.float32).eps * val.max(axis=(1, 2), keepdims=True), 0, val)
    return dx, dy, val.astype(np.float32), within


def _draw(
    heat: np.ndarray,
    channel: np.ndarray,
    px: np.ndarray,
    py: np.ndarray,
    radius: np.ndarray,
    stencil: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> None:
    """Gaussians for all peaks at once, merged into ``heat`` (C, H, W; C-contiguous) by
    element-wise maximum. ``stencil``: :func:`_stencil` of ``radius`` when the caller has it
    already (lm, rm and ct share their radii)."""
    if len(px) == 0:
        return
    _, H, W = heat.shape
    if not heat.flags.c_contiguous:
        raise ValueError("heatmaps must be C-contiguous")
    flat_heat = heat.reshape(-1)  # a view
    if int(radius.max()) == 0:  # every peak one pixel of value exp(0) = 1 (the usual case at stride 4)
        on = (px >= 0) & (px < W) & (py >= 0) & (py < H)
        flat = ((channel * H + py) * W + px)[on]
        flat_heat[flat] = np.maximum(
            flat_heat[flat], np.float32(1.0)
        )  # repeated pixels all write the same value
        return
    dx, dy, val, within = stencil if stencil is not None else _stencil(radius)
    x = px[:, None, None] + dx[None]
    y = py[:, None, None] + dy[None]
    inside = within & (x >= 0) & (x < W) & (y >= 0) & (y < H)
    flat = (channel[:, None, None] * H + y) * W + x
    np.maximum.at(flat_heat, flat[inside], val[inside])


def _heat_buffers(
    out: Any, C: int, Ho: int, Wo: int, clear: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(lm, rm, ct)`` heatmaps to draw into: new zero arrays, or the caller's ``out``."""
    if out is None:
        return (
            np.zeros((C, Ho, Wo), np.float32),
            np.zeros((C, Ho, Wo), np.float32),
            np.zeros((1, Ho, Wo), np.float32),
        )
    bufs = (out["lm"], out["rm"], out["ct"]) if isinstance(out, dict) else tuple(out)
    if len(bufs) != 3:
        raise ValueError("out must be the (lm, rm, ct) heatmap arrays")
    for name, b, shape in zip(("lm", "rm", "ct"), bufs, ((C, Ho, Wo), (C, Ho, Wo), (1, Ho, Wo))):
        if not (
            isinstance(b, np.ndarray)
            and b.shape == shape
            and b.dtype == np.float32
            and b.flags.c_contiguous
            and b.flags.writeable
        ):
            got = f"{b.dtype} {b.shape}" if isinstance(b, np.ndarray) else type(b).__name__
            raise ValueError(
                f"out {name}: expected a writable C-contiguous float32 array of shape {shape}, got {got}"
            )
        if clear:
            b.fill(0)
    return bufs  # type: ignore[return-value]


def render_targets(
    grasps: np.ndarray, settings: RenderSettings, *, out: Any = None, clear: bool = True
) -> Targets:
    """Ground truth for one image's grasps (N, 5) in input-image coordinates (vectorised).

    ``out``: ``(lm, rm, ct)`` (or a dict with those keys) float32 C-contiguous arrays of shapes
    (C, H/R, W/R), (C, H/R, W/R), (1, H/R, W/R) to draw the heatmaps into (slots of a batch
    tensor, say) instead of new arrays; the returned :class:`Targets` holds them. They are zeroed
    first unless ``clear=False``, for buffers the caller knows to be all zero (a fresh
    ``np.zeros`` / ``torch.zeros``): every value is then the maximum of what is there and the
    peaks, as in new arrays."""
    g = as_grasps(grasps)
    s = settings
    C, R = s.num_classes, s.stride
    Wo, Ho = s.output_size
    lm, rm, ct = (k.astype(np.float64) for k in grasps_to_keypoints(g))
    lq, rq, cq = lm / R, rm / R, ct / R
    lpix, rpix, cpix = (
        np.floor(lq).astype(np.int64),
        np.floor(rq).astype(np.int64),
        np.floor(cq).astype(np.int64),
    )

    def on_map(p: np.ndarray) -> np.ndarray:
        return (p[:, 0] >= 0) & (p[:, 0] < Wo) & (p[:, 1] >= 0) & (p[:, 1] < Ho)

    inside = on_map(lpix) & on_map(rpix) & on_map(cpix) & np.isfinite(g).all(axis=1)
    lflat = lpix[:, 1] * Wo + lpix[:, 0]
    rflat = rpix[:, 1] * Wo + rpix[:, 0]
    all_classes = np.zeros(len(g), np.int64)
    all_classes[inside] = angle_to_class(g[inside, 4], C)
    kept, duplicates = _collision_free(lflat, rflat, all_classes, inside)
    idx = np.flatnonzero(kept)
    classes = all_classes[idx]
    radius = _radii(g[idx], lm[idx], rm[idx], s)
    heat_l, heat_r, heat_c = _heat_buffers(out, C, Ho, Wo, clear)
    stencil = _stencil(radius) if len(idx) and int(radius.max()) > 0 else None  # shared by lm, rm and ct
    _draw(heat_l, classes, lpix[idx, 0], lpix[idx, 1], radius, stencil)
    _draw(heat_r, classes, rpix[idx, 0], rpix[idx, 1], radius, stencil)
    _draw(heat_c, np.zeros_like(classes), cpix[idx, 0], cpix[idx, 1], radius, stencil)
    return Targets(
        lm=heat_l,
        rm=heat_r,
        ct=heat_c,
        lm_offset=(lq[idx] - lpix[idx]).astype(np.float32),
        rm_offset=(rq[idx] - rpix[idx]).astype(np.float32),
        ct_offset=(cq[idx] - cpix[idx]).astype(np.float32),
        lm_index=lflat[idx],
        rm_index=rflat[idx],
        ct_index=(cpix[idx, 1] * Wo + cpix[idx, 0]).astype(np.int64),
        classes=classes,
        radius=radius,
        grasp_index=idx.astype(np.int64),
        kept=kept,
        dropped_collision=int(inside.sum() - kept.sum()) - duplicates,
        dropped_outside=int((~inside).sum()),
        settings=s.to_dict(),
        duplicate_keypoints=duplicates,
    )


def _draw_one(heat: np.ndarray, cx: int, cy: int, r: int) -> None:
    d = 2 * r + 1
    sigma = d / 6.0
    yy, xx = np.ogrid[-r : r + 1, -r : r + 1]
    gauss = np.exp(-(xx * xx + yy * yy) / (2 * sigma * sigma))
    gauss[gauss < np.finfo(gauss.dtype).eps * gauss.max()] = 0
    H, W = heat.shape
    left, right = min(cx, r), min(W - cx, r + 1)
    top, bottom = min(cy, r), min(H - cy, r + 1)
    patch = heat[cy - top : cy + bottom, cx - left : cx + right]
    g = gauss[r - top : r + bottom, r - left : r + right]
    np.maximum(patch, g.astype(np.float32), out=patch)


def render_targets_loop(grasps: np.ndarray, settings: RenderSettings) -> Targets:
    """The straightforward per-grasp loop (CenterNet-style drawing), same output as
    :func:`render_targets`; kept as the reference for tests and the benchmark.

    One grasp at a time, in stored order: off the map -> ``dropped_outside``; its key
    ``(lm pixel, rm pixel, class)`` seen before -> ``duplicate_keypoints``; its lm pixel a kept
    lm's or its rm pixel a kept rm's -> ``dropped_collision``; else kept: its three peaks drawn
    one by one (:func:`_draw_one`) and one row of offsets, indices, class, radius appended."""
    g = as_grasps(grasps)
    s = settings
    C, R = s.num_classes, s.stride
    Wo, Ho = s.output_size
    heat_l = np.zeros((C, Ho, Wo), np.float32)
    heat_r = np.zeros((C, Ho, Wo), np.float32)
    heat_c = np.zeros((1, Ho, Wo), np.float32)
    rows: list[tuple[Any, ...]] = []  # one per kept grasp, the columns of _LOOP_COLUMNS
    used_l: set[int] = set()
    used_r: set[int] = set()
    seen: set[tuple[int, int, int]] = set()
    kept = np.zeros(len(g), bool)
    outside = collide = duplicate = 0
    for i, (cx, cy, w, h, t) in enumerate(g.astype(np.float64)):
        kp = grasps_to_keypoints(g[i : i + 1])
        pts = [k[0].astype(np.float64) / R for k in kp]  # lm, rm, ct on the output map
        pix = [np.floor(p).astype(np.int64) for p in pts]
        if (
            not all(0 <= p[0] < Wo and 0 <= p[1] < Ho for p in pix)
            or not np.isfinite([cx, cy, w, h, t]).all()
        ):
            outside += 1
            continue
        a, b = int(pix[0][1] * Wo + pix[0][0]), int(pix[1][1] * Wo + pix[1][0])
        c = int(angle_to_class(np.float32(t), C))
        if (a, b, c) in seen:
            duplicate += 1
            continue
        seen.add((a, b, c))
        if a in used_l or b in used_r:
            collide += 1
            continue
        used_l.add(a)
        used_r.add(b)
        kept[i] = True
        r = _loop_radius(s, w, h, pts)
        _draw_one(heat_l[c], int(pix[0][0]), int(pix[0][1]), r)
        _draw_one(heat_r[c], int(pix[1][0]), int(pix[1][1]), r)
        _draw_one(heat_c[0], int(pix[2][0]), int(pix[2][1]), r)
        ct_index = int(pix[2][1] * Wo + pix[2][0])
        rows.append((pts[0] - pix[0], pts[1] - pix[1], pts[2] - pix[2], a, b, ct_index, c, r, i))
    columns = _loop_columns(rows)
    return Targets(
        heat_l,
        heat_r,
        heat_c,
        **columns,
        kept=kept,
        dropped_collision=collide,
        dropped_outside=outside,
        settings=s.to_dict(),
        duplicate_keypoints=duplicate,
    )


def _loop_radius(s: RenderSettings, w: float, h: float, pts: list[np.ndarray]) -> int:
    """One kept grasp's Gaussian radius for the loop reference: ``legacy`` from ``|lm - rm|`` on
    the output map and the fixed height, ``fixed:N`` N, else the corrected radius of (w, h) / R."""
    R = s.stride
    if s.radius == "legacy":
        width = float(np.linalg.norm(pts[1] - pts[0]))
        return int(max(0, math.floor(float(gaussian_radius_legacy(LEGACY_HEIGHT / R, width, s.min_overlap)))))
    fixed = _fixed_radius(s.radius)
    if fixed is not None:
        return int(fixed)
    return int(max(0, math.floor(float(gaussian_radius(h / R, w / R, s.min_overlap)))))


#: the per-kept-grasp fields of :class:`Targets` the loop reference collects: name, dtype, row shape
_LOOP_COLUMNS: tuple[tuple[str, Any, tuple[int, ...]], ...] = (
    ("lm_offset", np.float32, (2,)),
    ("rm_offset", np.float32, (2,)),
    ("ct_offset", np.float32, (2,)),
    ("lm_index", np.int64, ()),
    ("rm_index", np.int64, ()),
    ("ct_index", np.int64, ()),
    ("classes", np.int64, ()),
    ("radius", np.int64, ()),
    ("grasp_index", np.int64, ()),
)


def _loop_columns(rows: list[tuple[Any, ...]]) -> dict[str, np.ndarray]:
    """The loop's kept rows as :class:`Targets` arrays: (K, 2) float32 offsets, (K,) int64 rest."""
    k = len(rows)
    cols = list(zip(*rows)) if rows else [()] * len(_LOOP_COLUMNS)
    return {
        name: np.asarray(col, dt).reshape((k, *shape)) for (name, dt, shape), col in zip(_LOOP_COLUMNS, cols)
    }


def pad_targets(t: Targets, max_grasps: int) -> dict[str, np.ndarray]:
    """Fixed-size arrays for batching: the first ``max_grasps`` kept grasps, a validity mask."""
    k = min(t.num_kept, max_grasps)
    out: dict[str, np.ndarray] = {"lm": t.lm, "rm": t.rm, "ct": t.ct}
    for name in ("lm_offset", "rm_offset", "ct_offset"):
        a = np.zeros((max_grasps, 2), np.float32)
        a[:k] = getattr(t, name)[:k]
        out[name] = a
    for name in ("lm_index", "rm_index", "ct_index", "classes"):
        a = np.zeros(max_grasps, np.int64)
        a[:k] = getattr(t, name)[:k]
        out[name] = a
    mask = np.zeros(max_grasps, bool)
    mask[:k] = True
    out["mask"] = mask
    return out


# --------------------------------------------------------------------------------------------
# whole stores: `gkdata render-gt`
# --------------------------------------------------------------------------------------------

#: what /derived/targets holds per kept grasp (concatenated over samples, ``offsets`` slices them)
COMPACT_FIELDS = (
    "grasp_index",
    "classes",
    "radius",
    "lm_index",
    "rm_index",
    "ct_index",
    "lm_offset",
    "rm_offset",
    "ct_offset",
)


def render_store(
    store: Any, settings: RenderSettings, *, progress: Any = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Targets for every sample of a store, in compact form (the heatmaps are re-drawn from it on
    demand by :func:`targets_from_compact`, ~1 ms, instead of storing ~5 MB of mostly-zero maps
    per image). Each image is letterboxed to ``settings.input_size`` through one affine, stored
    per sample as ``matrix``. Returns the arrays and the attributes for ``/derived/targets``.

    The summary counts (module docstring): ``grasps`` = ``kept + dropped_collision +
    duplicate_keypoints + dropped_outside``; ``distinct_grasps`` = ``kept + dropped_collision`` (grasps
    on the map that repeat no earlier grasp's keypoints); ``collision_drop_rate`` =
    ``dropped_collision / distinct_grasps`` (0 without grasps)."""
    from gkdata.geometry import affine_grasps, letterbox_matrix

    parts: dict[str, list[np.ndarray]] = {k: [] for k in COMPACT_FIELDS}
    counts, coll, dup, outside, mats, keys = [], [], [], [], [], []
    for i, key in enumerate(store.keys):
        s = store[key]
        h, w = s.rgb.shape[:2]
        m = letterbox_matrix((w, h), settings.input_size)
        t = render_targets(affine_grasps(s.grasps, m), settings)
        for k in COMPACT_FIELDS:
            parts[k].append(getattr(t, k))
        counts.append(t.num_kept)
        coll.append(t.dropped_collision)
        dup.append(t.duplicate_keypoints)
        outside.append(t.dropped_outside)
        mats.append(m)
        keys.append(key)
        if progress:
            progress(i + 1, len(store))
    arrays: dict[str, np.ndarray] = {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in parts.items()}
    for k in ("lm_offset", "rm_offset", "ct_offset"):
        arrays[k] = arrays[k].reshape(-1, 2).astype(np.float32)
    arrays["keys"] = np.asarray(keys, dtype=object)
    arrays["offsets"] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    arrays["dropped_collision"] = np.asarray(coll, np.int32)
    arrays["duplicate_keypoints"] = np.asarray(dup, np.int32)
    arrays["dropped_outside"] = np.asarray(outside, np.int32)
    arrays["num_grasps"] = np.asarray([len(store.group(k)["grasps"]) for k in keys], np.int64)
    arrays["matrix"] = np.asarray(mats, np.float64).reshape(-1, 2, 3)
    total = int(arrays["num_grasps"].sum())
    distinct = int(sum(counts) + sum(coll))
    summary = {
        "samples": len(keys),
        "grasps": total,
        "kept": int(sum(counts)),
        "duplicate_keypoints": int(sum(dup)),
        "distinct_grasps": distinct,
        "dropped_collision": int(sum(coll)),
        "dropped_outside": int(sum(outside)),
        "collision_drop_rate": float(sum(coll) / max(1, distinct)),
        "kept_per_image": {
            "min": int(min(counts, default=0)),
            "mean": float(np.mean(counts)) if counts else 0.0,
            "max": int(max(counts, default=0)),
        },
        "collisions_per_image": {
            "mean": float(np.mean(coll)) if coll else 0.0,
            "max": int(max(coll, default=0)),
        },
    }
    return arrays, {"settings": settings.to_dict(), "summary": summary}


def targets_from_compact(arrays: dict[str, np.ndarray], attrs: dict[str, Any], key: str) -> Targets:
    """The full :class:`Targets` (heatmaps drawn) of one sample from ``/derived/targets``."""
    cfg = dict(attrs["settings"])
    cfg["input_size"] = tuple(cfg["input_size"])
    s = RenderSettings(**cfg)
    keys = list(arrays["keys"])
    i = keys.index(key)
    a, b = int(arrays["offsets"][i]), int(arrays["offsets"][i + 1])
    part = {k: arrays[k][a:b] for k in COMPACT_FIELDS}
    C = s.num_classes
    Wo, Ho = s.output_size
    heat = {n: np.zeros((C if n != "ct" else 1, Ho, Wo), np.float32) for n in ("lm", "rm", "ct")}
    for n in ("lm", "rm", "ct"):
        y, x = np.divmod(part[f"{n}_index"], Wo)
        channel = part["classes"] if n != "ct" else np.zeros_like(part["classes"])
        _draw(
            heat[n],
            channel.astype(np.int64),
            x.astype(np.int64),
            y.astype(np.int64),
            part["radius"].astype(np.int64),
        )
    return Targets(
        lm=heat["lm"],
        rm=heat["rm"],
        ct=heat["ct"],
        lm_offset=part["lm_offset"],
        rm_offset=part["rm_offset"],
        ct_offset=part["ct_offset"],
        lm_index=part["lm_index"].astype(np.int64),
        rm_index=part["rm_index"].astype(np.int64),
        ct_index=part["ct_index"].astype(np.int64),
        classes=part["classes"].astype(np.int64),
        radius=part["radius"].astype(np.int64),
        grasp_index=part["grasp_index"].astype(np.int64),
        kept=np.isin(np.arange(int(arrays["num_grasps"][i])), part["grasp_index"]),
        dropped_collision=int(arrays["dropped_collision"][i]),
        dropped_outside=int(arrays["dropped_outside"][i]),
        settings=s.to_dict(),
        # stores rendered before duplicates were counted apart hold no duplicate_keypoints (0 here)
        duplicate_keypoints=int(arrays["duplicate_keypoints"][i]) if "duplicate_keypoints" in arrays else 0,
    )


__all__ += ["render_store", "targets_from_compact", "COMPACT_FIELDS", "stored_targets", "settings_for_source"]


def settings_for_source(
    source: str,
    *,
    num_classes: int | None = None,
    input_size: int | None = None,
    stride: int | None = None,
    radius: str = "corrected",
) -> RenderSettings:
    """:class:`RenderSettings` for a store whose source is ``source``: what is not given comes from
    its dataset preset (:func:`gkdata.presets.preset_for_source`: Cornell 18 classes, 256 px;
    Jacquard / AJD 36 classes, 512 px; stride 4), as ``gknet eval --oracle`` and ``gknet train``
    choose them. ``input_size`` is the side of the square input, pixels.

    Raises:
        ValueError: settings that do not make a rendering (:class:`RenderSettings`).
    """
    from gkdata.presets import preset_for_source

    p = preset_for_source(source)
    size = input_size or p.input_size
    return RenderSettings((size, size), num_classes or p.num_classes, stride or p.stride, radius)


def stored_targets(store: Any, key: str) -> tuple[Targets, np.ndarray]:
    """The ground truth ``gkdata render-gt`` stored for sample ``key``, and the 2x3 affine that maps
    the sample's image to the network input it was rendered on (what ``gkdata show --gt`` overlays).

    Raises LookupError naming the store and what to run when nothing was rendered, or when the
    rendering is stale (it has no targets for ``key``)."""
    from gkdata.store import read_derived

    derived = read_derived(store, "targets")
    if derived is None:
        raise LookupError(
            f"{store.path}: no rendered ground truth; run 'gkdata render-gt {store.path}' first"
        )
    arrays, attrs = derived
    keys = list(arrays["keys"])
    if key not in keys:
        raise LookupError(
            f"{store.path}: the ground truth is stale (no targets for {key}); run render-gt again"
        )
    return targets_from_compact(arrays, attrs, key), arrays["matrix"][keys.index(key)]
