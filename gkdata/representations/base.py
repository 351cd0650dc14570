"""The interface every grasp keypoint representation implements, and what they share (numpy only).

A *representation* (paper, "Grasp Keypoint Representation Study", Table eodgr) is a way to put a
grasp rectangle ``(cx, cy, w, h, theta)`` (CONVENTIONS.md) on keypoint heatmaps and to get it back:

* ``keypoints``: the named keypoints (``lm``, ``rm`` for LmRm; ``tl``, ``br`` for TlBr; ...), each
  on a heatmap of ``C`` orientation-class channels (the grasp's class ``round((theta + pi/2) C / pi)
  mod C``) with a 2-channel sub-pixel offset and a 1-channel grouping embedding; ``extras`` names
  further regressed channels per keypoint (TlBrOri's ``ori``).
* :meth:`Representation.keypoint_points`: the continuous keypoints of grasps (N, P, 2), input
  pixels; the geometry of the representation.
* :meth:`Representation.encode`: the ground truth of one image: the points mapped to stride-``R``
  heatmap pixels ``floor(p / R)`` with offsets ``p / R - floor(p / R)`` (float32, as the real
  targets), the collision-free mapping generalised from CONVENTIONS.md to ``P`` keypoints (stored
  order, first wins: a grasp is left out when any of its keypoint pixels is already used by a kept
  grasp's keypoint of the same name, whatever the class; a grasp whose key ``(all keypoint pixels,
  class)`` equals an earlier grasp's is a duplicate, not a collision), and why each grasp is not
  on the map (:data:`REASONS`).
* :meth:`Representation.rebuild`: the documented rule from continuous keypoints (+ class, extras)
  back to grasps, and which rebuilt rows are valid.
* :meth:`Representation.decode`: keypoint maps -> grasps: peaks (3x3 non-maximum suppression,
  the top ``k`` of each keypoint's map, score >= ``min_keypoint_score``), refined by the offsets;
  groups of one peak per keypoint with equal classes, embeddings within ``rho_embed`` of each
  other, and the representation's own constraints (:meth:`Representation.group_ok`); each group
  rebuilt; ranked by the mean keypoint score (stable), at most ``num_out``.
* :meth:`Representation.oracle_maps`: network-shaped maps built from the ground truth itself
  (peak 1 at each kept keypoint pixel in its class channel, exact float32 offsets, one embedding
  per kept grasp 10 apart, the extras exact): decoding them measures the representation's ceiling.

Reasons a grasp is not in the ground truth (:data:`REASONS`): ``outside`` (a keypoint off the map,
or a non-finite value), ``duplicate`` (repeats an earlier grasp's key: nothing is lost, it is
decoded as that grasp), ``collision`` (a keypoint pixel taken by a kept grasp), ``no_edge`` (LeRe:
the closing line meets no object pixel).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from gkdata.geometry import angle_to_class, as_grasps, class_to_angle, normalize_angle
from gkdata.render import RenderSettings

__all__ = [
    "Keypoint",
    "Encoded",
    "KeypointDecoded",
    "Representation",
    "RepresentationError",
    "MaskRequiredError",
    "REASONS",
    "TAG_SPACING",
    "collision_free",
    "class_frame",
    "unwrap_to_class",
]

#: why a grasp is not kept (``kept`` for those that are)
REASONS = ("kept", "outside", "duplicate", "collision", "no_edge")
#: oracle embeddings: kept grasp j gets ``TAG_SPACING * (j + 1)`` (as :mod:`gknet.oracle`)
TAG_SPACING = 10.0


class RepresentationError(ValueError):
    """A representation that cannot be used as asked; ``kind`` says why."""

    kind = "representation"

    def __init__(self, message: str, *, kind: str | None = None) -> None:
        super().__init__(message)
        if kind is not None:
            self.kind = kind


class MaskRequiredError(RepresentationError):
    """The representation needs the object mask (LeRe) and the sample or store has none: the
    paper's N/A (Cornell has no masks)."""

    kind = "mask_required"


@dataclass(frozen=True)
class Keypoint:
    """One keypoint of a representation: ``name`` (map name), ``extras`` (further regressed
    channels at its pixel, one channel each)."""

    name: str
    extras: tuple[str, ...] = ()


@dataclass
class Encoded:
    """Ground truth of one image. N input grasps, K kept, P keypoints.

    points (K, P, 2) float64 continuous keypoints, input pixels; pixels (K, P, 2) int64 heatmap
    pixel ``(x, y)``; offsets (K, P, 2) float32 in [0, 1); classes (K,) int64; extras: name ->
    (K, P) float32; grasp_index (K,) int64 (which input grasp); reasons (N,) str (:data:`REASONS`);
    representative (N,) int64: the input grasp whose decoded rectangle stands for grasp i (i itself
    when kept, the earlier grasp of the same key for a duplicate, -1 otherwise); settings: the
    rendering. ``targets``: LmRm's :class:`gkdata.render.Targets` (None for the others).
    """

    representation: str
    points: np.ndarray
    pixels: np.ndarray
    offsets: np.ndarray
    classes: np.ndarray
    grasp_index: np.ndarray
    reasons: np.ndarray
    representative: np.ndarray
    settings: RenderSettings
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    targets: Any = None

    @property
    def num_kept(self) -> int:
        return int(len(self.grasp_index))

    def counts(self) -> dict[str, int]:
        """How many input grasps have each reason (every name of :data:`REASONS`)."""
        return {r: int(np.count_nonzero(self.reasons == r)) for r in REASONS}


@dataclass
class KeypointDecoded:
    """Decoder output for one image, best first. K decoded grasps, P keypoints.

    grasps (K, 5) input pixels; scores (K,); classes (K,) int64; pixels (K, P) int64 flat heatmap
    index ``y * W + x`` of each keypoint used (what ties a decoded grasp to its ground truth)."""

    grasps: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    pixels: np.ndarray


def class_frame(classes: np.ndarray, num_classes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The class angle ``theta1(c) = c pi / C - pi/2`` and its frame ``u1 = (cos, sin)``,
    ``v1 = (-sin, cos)``: (K,), (K, 2), (K, 2) float64."""
    t1 = np.asarray(class_to_angle(np.asarray(classes, np.int64), num_classes), np.float64).reshape(-1)
    u1 = np.stack([np.cos(t1), np.sin(t1)], -1)
    v1 = np.stack([-np.sin(t1), np.cos(t1)], -1)
    return t1, u1, v1


def unwrap_to_class(theta: np.ndarray, classes: np.ndarray, num_classes: int) -> np.ndarray:
    """``theta`` moved by a multiple of pi to within half a bin of its class angle:
    ``theta' = theta1 + fold(theta - theta1)`` (fold into [-pi/2, pi/2)). For every class but 0 this
    is ``theta`` itself; for class 0 (vertical) it puts both ``-pi/2 + e`` and ``pi/2 - e`` next to
    ``theta1 = -pi/2``, so the grasp's frame ``(u', v')`` turns with the class, not with the fold."""
    t1 = np.asarray(class_to_angle(np.asarray(classes, np.int64), num_classes), np.float64)
    t = np.asarray(theta, np.float64)
    return t1 + (np.mod(t - t1 + math.pi / 2, math.pi) - math.pi / 2)


def collision_free(
    pixels: np.ndarray, classes: np.ndarray, inside: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CONVENTIONS.md's collision-free mapping for P keypoints.

    pixels (N, P) int64 flat heatmap indices; classes (N,); inside (N,) bool (on the map, usable).
    Stored order, first wins: a grasp whose key ``(pixels, class)`` was seen before (kept or not)
    is a duplicate; else it is kept unless its keypoint p's pixel is a kept grasp's keypoint p
    pixel (whatever the class). Returns kept (N,) bool, duplicate (N,) bool and representative (N,)
    int64 (i for a kept grasp, the first grasp of its key for a duplicate, -1 else). For P = 2 this
    is exactly :func:`gkdata.render.render_targets`'s rule (a test checks it)."""
    n, p = pixels.shape
    kept = np.zeros(n, bool)
    dup = np.zeros(n, bool)
    rep = np.full(n, -1, np.int64)
    used: list[set[int]] = [set() for _ in range(p)]
    first: dict[tuple[int, ...], int] = {}
    rows = pixels.tolist()
    cls = classes.tolist()
    for i in np.flatnonzero(inside).tolist():
        key = (*rows[i], cls[i])
        if key in first:
            dup[i] = True
            rep[i] = first[key]
            continue
        first[key] = i
        if any(rows[i][j] in used[j] for j in range(p)):
            continue
        for j in range(p):
            used[j].add(rows[i][j])
        kept[i] = True
        rep[i] = i
    # a duplicate stands for its first grasp only when that one was kept
    rep[dup] = np.where(kept[rep[dup]], rep[dup], -1)
    return kept, dup, rep


def _nms3(heat: np.ndarray) -> np.ndarray:
    """heat (C, H, W) with every value that is not the maximum of its 3x3 window set to 0."""
    pad = np.pad(heat, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    H, W = heat.shape[1:]
    m = heat.copy()
    for dy in range(3):
        for dx in range(3):
            np.maximum(m, pad[:, dy : dy + H, dx : dx + W], out=m)
    return np.where(m == heat, heat, 0)


class Representation(ABC):
    """Base of the five representations (module docstring). Subclasses set the class attributes
    and implement :meth:`keypoint_points` and :meth:`rebuild`; :meth:`group_ok` adds constraints."""

    name: ClassVar[str] = ""
    title: ClassVar[str] = ""
    keypoints: ClassVar[tuple[Keypoint, ...]] = ()
    #: needs the object mask to make its ground truth (LeRe)
    needs_mask: ClassVar[bool] = False
    #: its rebuilt rectangles carry their own jaw size h (the corner representations); otherwise the
    #: metric's fixed evaluation height is used
    recovers_h: ClassVar[bool] = False
    #: what a rebuilt rectangle that fails the metric against its own annotation is lost to
    rebuild_loss: ClassVar[str] = "rebuild"

    @property
    def keypoint_names(self) -> tuple[str, ...]:
        return tuple(k.name for k in self.keypoints)

    def channels(self, num_classes: int) -> dict[str, int]:
        """The maps a network for this representation outputs and their channels: per keypoint
        ``name`` (C), ``name_reg`` (2), ``name_tag`` (1), ``name_<extra>`` (1)."""
        out: dict[str, int] = {}
        for k in self.keypoints:
            out[k.name] = num_classes
            out[f"{k.name}_reg"] = 2
            out[f"{k.name}_tag"] = 1
            for e in k.extras:
                out[f"{k.name}_{e}"] = 1
        return out

    # --- geometry (subclasses) ---------------------------------------------------------------
    @abstractmethod
    def keypoint_points(
        self, grasps: np.ndarray, num_classes: int, *, mask: np.ndarray | None = None, mask_matrix: Any = None
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """(points (N, P, 2) float64 input pixels, NaN where undefined; usable (N,) bool (False:
        ``no_edge``); extras name -> (N, P) float64) of grasps (N, 5) in input pixels."""

    @abstractmethod
    def rebuild(
        self,
        points: np.ndarray,
        classes: np.ndarray,
        extras: dict[str, np.ndarray],
        *,
        num_classes: int,
        h: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Grasps (K, 5) float32 and valid (K,) bool from points (K, P, 2) input pixels."""

    def group_ok(
        self, points: np.ndarray, classes: np.ndarray, extras: dict[str, np.ndarray], *, num_classes: int
    ) -> np.ndarray:
        """Extra constraints on candidate groups (K,) bool; all true by default."""
        return np.ones(len(points), bool)

    def group_residual(
        self, points: np.ndarray, classes: np.ndarray, extras: dict[str, np.ndarray], *, num_classes: int
    ) -> np.ndarray:
        """How far candidate groups (K,) are from the representation's ideal shape (the order of
        exclusive grouping); 0 by default."""
        return np.zeros(len(points))

    # --- ground truth -------------------------------------------------------------------------
    def encode(
        self,
        grasps: np.ndarray,
        settings: RenderSettings,
        *,
        mask: np.ndarray | None = None,
        mask_matrix: Any = None,
    ) -> Encoded:
        """Ground truth of one image's grasps (N, 5) in input pixels (module docstring).

        ``mask``: (H', W') object mask of the source image and ``mask_matrix`` the 2x3 affine from
        its pixels to the input (identity if None); needed by representations with ``needs_mask``.

        Raises:
            MaskRequiredError: the representation needs a mask and ``mask`` is None.
        """
        if self.needs_mask and mask is None:
            raise MaskRequiredError(
                f"representation {self.name!r} needs the object mask and the sample has none "
                "(N/A without masks, as Cornell in the paper)"
            )
        g = as_grasps(grasps)
        C, R = settings.num_classes, settings.stride
        Wo, Ho = settings.output_size
        n = len(g)
        finite = np.isfinite(g).all(axis=1)
        classes = np.zeros(n, np.int64)
        classes[finite] = angle_to_class(g[finite, 4], C)
        pts, usable, extras = self.keypoint_points(
            np.where(finite[:, None], g, 0).astype(np.float32), C, mask=mask, mask_matrix=mask_matrix
        )
        q = pts / R
        with np.errstate(invalid="ignore"):
            pix = np.floor(np.nan_to_num(q, nan=-1.0)).astype(np.int64)
        on = ((pix[..., 0] >= 0) & (pix[..., 0] < Wo) & (pix[..., 1] >= 0) & (pix[..., 1] < Ho)).all(axis=1)
        inside = finite & usable & on & np.isfinite(pts).all(axis=(1, 2))
        flat = pix[..., 1] * Wo + pix[..., 0]
        kept, dup, rep = collision_free(flat, classes, inside)
        reasons = np.full(n, "collision", dtype=object)
        reasons[kept] = "kept"
        reasons[dup] = "duplicate"
        reasons[~inside] = "outside"
        cpix = np.floor(np.where(finite[:, None], g[:, 0:2], -1.0) / R)
        centre_on = (cpix[:, 0] >= 0) & (cpix[:, 0] < Wo) & (cpix[:, 1] >= 0) & (cpix[:, 1] < Ho)
        reasons[finite & ~usable & centre_on] = "no_edge"  # off the map is outside, edges or not
        idx = np.flatnonzero(kept)
        return Encoded(
            representation=self.name,
            points=pts[idx],
            pixels=pix[idx],
            offsets=(q[idx] - pix[idx]).astype(np.float32),
            classes=classes[idx],
            grasp_index=idx.astype(np.int64),
            reasons=reasons.astype(str),
            representative=rep,
            settings=settings,
            extras={k: v[idx].astype(np.float32) for k, v in extras.items()},
        )

    # --- maps ---------------------------------------------------------------------------------
    def oracle_maps(self, enc: Encoded, *, tags: bool = True) -> dict[str, np.ndarray]:
        """Network-shaped maps (probabilities, not logits) from the ground truth (module docstring);
        ``tags=False`` leaves every embedding 0 (grouping by geometry alone)."""
        C = enc.settings.num_classes
        Wo, Ho = enc.settings.output_size
        out: dict[str, np.ndarray] = {}
        tag = (TAG_SPACING * (np.arange(enc.num_kept) + 1)).astype(np.float32)
        for j, k in enumerate(self.keypoints):
            x, y = enc.pixels[:, j, 0], enc.pixels[:, j, 1]
            heat = np.zeros((C, Ho, Wo), np.float32)
            heat[enc.classes, y, x] = 1.0
            reg = np.zeros((2, Ho, Wo), np.float32)
            reg[0, y, x] = enc.offsets[:, j, 0]
            reg[1, y, x] = enc.offsets[:, j, 1]
            tg = np.zeros((1, Ho, Wo), np.float32)
            if tags:
                tg[0, y, x] = tag
            out[k.name], out[f"{k.name}_reg"], out[f"{k.name}_tag"] = heat, reg, tg
            for e in k.extras:
                ex = np.zeros((1, Ho, Wo), np.float32)
                ex[0, y, x] = enc.extras[e][:, j]
                out[f"{k.name}_{e}"] = ex
        return out

    # --- decoder ------------------------------------------------------------------------------
    def decode(
        self,
        maps: dict[str, np.ndarray],
        *,
        num_classes: int,
        stride: int,
        h: float,
        rho_embed: float = 0.65,
        k: int = 100,
        num_out: int = 100,
        min_keypoint_score: float = 0.1,
        exclusive: bool = False,
    ) -> KeypointDecoded:
        """Keypoint maps of one image (probabilities; :meth:`channels` shapes without the batch)
        -> ranked grasps (module docstring). ``h``: the jaw size of representations that do not
        recover it, input pixels. ``exclusive``: each peak in one group at most, groups taken by
        increasing :meth:`group_residual` (greedy; grouping by geometry when the embeddings are
        uninformative)."""
        dets = [self._peaks(maps, kp, num_classes, stride, k, min_keypoint_score) for kp in self.keypoints]
        groups = self._groups(dets, rho_embed)
        P = len(self.keypoints)
        if groups.size == 0:
            return _empty(P)
        pts = np.stack([dets[j]["points"][groups[:, j]] for j in range(P)], 1)
        cls = dets[0]["classes"][groups[:, 0]]
        extras = {
            e: np.stack([dets[j]["extras"][e][groups[:, j]] for j in range(P)], 1)
            for e in {e for kp in self.keypoints for e in kp.extras}
        }
        ok = self.group_ok(pts, cls, extras, num_classes=num_classes)
        g, valid = self.rebuild(pts, cls, extras, num_classes=num_classes, h=h)
        ok &= valid
        score = np.mean([dets[j]["scores"][groups[:, j]] for j in range(P)], axis=0)
        sel = np.flatnonzero(ok)
        if exclusive:
            sel = self._exclusive(sel, groups, self.group_residual(pts, cls, extras, num_classes=num_classes))
        sel = sel[np.argsort(-score[sel], kind="stable")][:num_out]
        pix = np.stack([dets[j]["pixels"][groups[sel, j]] for j in range(P)], 1)
        return KeypointDecoded(g[sel], score[sel], cls[sel], pix.reshape(len(sel), P))

    @staticmethod
    def _exclusive(sel: np.ndarray, groups: np.ndarray, residual: np.ndarray) -> np.ndarray:
        """The groups of ``sel`` kept greedily by increasing residual, no peak used twice."""
        used: list[set[int]] = [set() for _ in range(groups.shape[1])]
        keep = []
        for i in sel[np.argsort(residual[sel], kind="stable")].tolist():
            row = groups[i].tolist()
            if any(row[j] in used[j] for j in range(len(row))):
                continue
            for j, v in enumerate(row):
                used[j].add(v)
            keep.append(i)
        return np.sort(np.asarray(keep, np.int64))

    @staticmethod
    def _peaks(
        maps: dict[str, np.ndarray], kp: Keypoint, C: int, R: int, k: int, min_score: float
    ) -> dict[str, Any]:
        heat = np.asarray(maps[kp.name], np.float32)
        if heat.shape[0] != C:
            raise RepresentationError(
                f"map {kp.name!r} has {heat.shape[0]} class channels, the decoder expects {C}", kind="shape"
            )
        _, H, W = heat.shape
        flat = _nms3(heat).reshape(-1)
        cand = np.flatnonzero(flat >= min_score)  # the top k of these = the top k of the map
        order = cand[np.argsort(-flat[cand], kind="stable")[:k]]
        c, pix = np.divmod(order, H * W)
        y, x = np.divmod(pix, W)
        reg = maps[f"{kp.name}_reg"]
        pts = np.stack([x + reg[0, y, x], y + reg[1, y, x]], -1).astype(np.float64) * R
        return {
            "scores": flat[order],
            "classes": c.astype(np.int64),
            "pixels": pix.astype(np.int64),
            "points": pts,
            "tags": maps[f"{kp.name}_tag"][0, y, x].astype(np.float64),
            "extras": {e: maps[f"{kp.name}_{e}"][0, y, x].astype(np.float64) for e in kp.extras},
        }

    @staticmethod
    def _groups(dets: list[dict[str, Any]], rho: float) -> np.ndarray:
        """(G, P) indices into each keypoint's peaks: every combination with one class and all
        embeddings pairwise within ``rho`` (vectorised per class)."""
        P = len(dets)
        out = []
        for c in np.unique(dets[0]["classes"]):
            sets = [np.flatnonzero(d["classes"] == c) for d in dets]
            if any(len(s) == 0 for s in sets):
                continue
            grid = np.stack(np.meshgrid(*sets, indexing="ij"), -1).reshape(-1, P)
            tags = np.stack([dets[j]["tags"][grid[:, j]] for j in range(P)], 1)
            ok = (tags.max(1) - tags.min(1)) < rho
            out.append(grid[ok])
        return np.concatenate(out) if out else np.zeros((0, P), np.int64)


def _empty(P: int) -> KeypointDecoded:
    return KeypointDecoded(
        np.zeros((0, 5), np.float32), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, P), np.int64)
    )


def folded(theta: np.ndarray) -> np.ndarray:
    """Angles folded to [-pi/2, pi/2) as float32 grasps store them."""
    return np.asarray(normalize_angle(np.asarray(theta, np.float64)), np.float64)


__all__ += ["folded"]
