"""Geometric checks of single grasps (``gkdata check-grasps``): five rules, vectorised over all
grasps of an image.

Every rule gives each grasp a *score* and flags it against a stated threshold. The object is a
map of the image (:func:`object_map`): Jacquard's mask, or for Cornell (no masks) the pixels
standing more than ``object_height`` above the table surface fitted in the depth
(:func:`fit_table_surface`) or differing in colour from the table; an image without any is not
checked by the three object rules (score NaN, never flagged). Points are looked up at their nearest pixel; a point outside the
image is off the object. With ``c`` the centre, ``u = (cos theta, sin theta)`` the closing axis,
``v`` the jaw axis, ``w`` the opening and ``h`` the jaw size (CONVENTIONS.md):

``off_object``
    score: share of 9 points evenly spaced on the middle half of the closing segment
    (``c + s u``, ``|s| <= w / 4``) that lie on the object; flagged when below ``off_min`` (0.1:
    none of the 9). The middle of the segment is where the object must be for the jaws to close
    on it; the middle half rather than the centre alone keeps a grasp around a thin part whose
    centre falls a pixel beside it.
``jaw_on_object``
    score: the larger, over the two fingers, of the share of the finger's footprint on the
    object. A footprint is the jaw rectangle outside each end of the opening: ``h`` along ``v``
    by ``finger`` along ``u`` (``finger = max(2 px, finger_share * w)``), starting ``gap =
    max(jaw_gap_px, jaw_gap_share * w)`` beyond the end (a finger touching the object's side is
    how a grasp closes), 7 x 3 points; flagged above ``jaw_max`` (0.5). A finger landing there
    would hit the object as it descends.
``cannot_close``
    score: the object's extent along the closing axis, as a multiple of the opening: on 65 points
    over ``|s| <= w``, the union of the object runs that meet the segment ``|s| <= w / 2``
    (clipped at ``|s| = w``, so at most 2). Flagged when 0 (no object between the fingers; below
    ``close_min``) or above ``close_max`` (1.1: the object is wider than the opening).
``degenerate``
    score: a margin in pixels, ``min(w - min_opening, h - min_jaw, d)`` where ``d`` is the
    distance of the rectangle's corner nearest the image border inside it (negative outside);
    flagged below 0: an opening under ``min_opening`` (2 px) or a jaw under ``min_jaw`` (1 px), or
    a rectangle partly outside the image.
``near_duplicate``
    score: the centre distance (px) to the nearest grasp earlier in stored order whose angle is
    within ``dup_angle`` (5 degrees) and whose opening is within ``dup_opening`` (10 %) of its
    own; flagged at or below ``dup_distance`` (3 px). The first of a group is never flagged, the
    later ones are: a repeat cannot tell which copy is right, so the stored order decides.
    Jacquard's jaw-size variants (the same ``x, y, theta, w``, another ``h``: one grasp written
    with several jaw sizes, what ``render-gt`` counts as repeating keypoints) are one grasp, not
    duplicates: they are grouped first and compared as one, at the position of the first. An
    exact repeat (all five values) of an earlier grasp has score 0 and is flagged.

All thresholds are fields of :class:`CheckSettings`; :data:`RULES` says for each rule what its
score is, which thresholds flag it and why (``gkdata check-grasps --help`` prints it).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "RULES",
    "RULE_NAMES",
    "CHECKS_VERSION",
    "CheckSettings",
    "Rule",
    "TableSurface",
    "check_grasps",
    "fit_table_surface",
    "object_map",
]

#: the version of the rules' definitions (scores, sampling); stored with every result
CHECKS_VERSION = "1.0"


@dataclass(frozen=True)
class Rule:
    """One rule: its name, what its score is, when it flags, and why."""

    name: str
    score: str
    flags: str
    reason: str
    needs_object: bool


RULES: dict[str, Rule] = {
    r.name: r
    for r in (
        Rule(
            "off_object",
            "share of the middle half of the closing segment on the object (0..1)",
            "score < off_min (0.1)",
            "the jaws close on nothing: the middle of the opening is not on the object",
            True,
        ),
        Rule(
            "jaw_on_object",
            "share of the worse finger's footprint (jaw x finger px outside each end) on the object (0..1)",
            "score > jaw_max (0.5)",
            "a finger lands on the object and collides with it as it descends",
            True,
        ),
        Rule(
            "cannot_close",
            "object's extent along the closing axis / opening (0..2)",
            "score < close_min (0.01) or score > close_max (1.1)",
            "nothing between the fingers, or an object wider than the opening",
            True,
        ),
        Rule(
            "degenerate",
            "margin in px: min(w - min_opening, h - min_jaw, corner distance inside the image)",
            "score < 0",
            "an opening or jaw too small to be a grasp, or a rectangle partly outside the image",
            False,
        ),
        Rule(
            "near_duplicate",
            "centre distance (px) to an earlier grasp within dup_angle and dup_opening",
            "score <= dup_distance (3 px)",
            "the same grasp annotated twice (jaw-size variants excepted) weighs it twice in training",
            False,
        ),
    )
}
RULE_NAMES = tuple(RULES)


@dataclass(frozen=True)
class CheckSettings:
    """The thresholds of the rules (module docstring); every field is stored with the results.

    Args:
        off_min: off_object flags a share of the middle half below this.
        jaw_max: jaw_on_object flags a footprint share above this.
        finger_share: finger thickness as a share of the opening (at least 2 px).
        jaw_gap_px / jaw_gap_share: the footprint starts this far outside each end of the opening
            (the larger of the two, px and share of the opening): a finger touching the
            object's side at the end of the opening is how a grasp closes, not a collision.
        close_min / close_max: cannot_close flags an extent ratio below / above these.
        min_opening / min_jaw: degenerate's smallest opening and jaw, px.
        dup_distance: near_duplicate's centre distance, px; dup_angle degrees; dup_opening the
            relative opening difference.
        object_height: Cornell: metres above the support plane that make a pixel the object's.
        plane_threshold: Cornell: the support plane fit's inlier distance, metres.
        colour_distance: Cornell: CIE Lab distance (0..255 scale of OpenCV's 8-bit Lab) from the
            table's colour that makes a pixel the object's.
    """

    off_min: float = 0.1
    jaw_max: float = 0.5
    finger_share: float = 0.1
    jaw_gap_px: float = 1.5
    jaw_gap_share: float = 0.05
    close_min: float = 0.01
    close_max: float = 1.1
    min_opening: float = 2.0
    min_jaw: float = 1.0
    dup_distance: float = 3.0
    dup_angle: float = 5.0
    dup_opening: float = 0.1
    object_height: float = 0.005
    plane_threshold: float = 0.005
    colour_distance: float = 40.0

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


# --------------------------------------------------------------------------------------------
# the object
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TableSurface:
    """The support surface as a quadric in depth-image space: ``d(x, y) = p . (1, x, y, x^2, x y,
    y^2)`` with ``x``, ``y`` the pixel divided by the image's width and height minus one (metres
    of depth), and the share of valid pixels within the fit's threshold. A quadric, not a plane:
    Cornell's depth is the range (the Euclidean distance to the camera), which over a flat table
    is a bowl, not a plane (a plane fit leaves the middle of the table 1-2 cm "above" it)."""

    params: tuple[float, ...]
    inlier_share: float

    def depth_map(self, shape: tuple[int, int]) -> np.ndarray:
        """(H, W) float64 surface depth, metres."""
        h, w = shape
        x = np.arange(w) / max(w - 1, 1)
        y = (np.arange(h) / max(h - 1, 1))[:, None]
        p = self.params
        return p[0] + p[1] * x + p[2] * y + p[3] * x * x + p[4] * x * y + p[5] * y * y


def _features(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], -1)


def fit_table_surface(
    depth: np.ndarray,
    *,
    threshold: float = 0.005,
    iterations: int = 256,
    max_points: int = 4000,
    seed: int = 0,
) -> TableSurface | None:
    """The largest smooth surface of a depth image, robustly: RANSAC over ``iterations``
    six-point quadric hypotheses (drawn at once from ``numpy.random.default_rng(seed)``:
    deterministic) on at most ``max_points`` valid pixels; the one with most pixels within
    ``threshold`` metres wins, then three least-squares passes on its inliers among those pixels.
    ``depth``: (H, W) metres, NaN invalid. None when fewer than 100 pixels are valid. (A small fit
    of our own: gkdata does not import gknet, whose ``gknet.pick.support`` fits a plane to z depth.)"""
    d = np.asarray(depth, np.float64)
    h, w = d.shape
    ys, xs = np.nonzero(np.isfinite(d))
    if len(xs) < 100:
        return None
    rng = np.random.default_rng(seed)
    sub = rng.choice(len(xs), size=min(max_points, len(xs)), replace=False)
    X = _features(xs[sub] / max(w - 1, 1), ys[sub] / max(h - 1, 1))
    vals = d[ys[sub], xs[sub]]
    tri = rng.integers(0, len(sub), size=(iterations, 6))
    A = X[tri]
    ok = np.abs(np.linalg.det(A)) > 1e-12
    params = np.zeros((iterations, 6))
    params[ok] = np.linalg.solve(A[ok], vals[tri[ok]][..., None])[..., 0]
    counts = (np.abs(X @ params.T - vals[:, None]) < threshold).sum(axis=0)
    p = params[int(np.argmax(np.where(ok, counts, -1)))]
    for _ in range(3):
        inl = np.abs(X @ p - vals) < threshold
        if inl.sum() < 6:
            break
        p = np.linalg.lstsq(X[inl], vals[inl], rcond=None)[0]
    share = float((np.abs(X @ p - vals) < threshold).mean())
    return TableSurface(tuple(float(v) for v in p), share)


def object_map(
    mask: np.ndarray | None,
    depth: np.ndarray | None,
    settings: CheckSettings,
    rgb: np.ndarray | None = None,
) -> tuple[np.ndarray | None, str]:
    """The object as an (H, W) map (nonzero: the object; the mask's uint8 itself, or bool), and
    where it came from:

    * ``"mask"``: Jacquard's mask (> 0);
    * ``"depth"`` / ``"depth+colour"``: Cornell: more than ``object_height`` metres nearer the
      camera than the table surface fitted in ``depth`` (:func:`fit_table_surface`), or, with
      ``rgb``, a colour more than ``colour_distance`` from the table's (CIE Lab, the median over
      the pixels within 3 mm of the surface): the depth alone does not see flat objects (glasses,
      cables: 0-5 mm above the table in the real frames);
    * ``"colour"``: no depth: the colour rule alone, the table's colour the frame's median (the
      white board fills most of a Cornell frame);
    * ``"none"``: neither (the map is None).
    """
    if mask is not None:
        return np.asarray(mask), "mask"  # uint8 as stored: compared where it is looked up
    above = table_px = None
    if depth is not None:
        table = fit_table_surface(depth, threshold=settings.plane_threshold)
        if table is not None:
            d = np.asarray(depth)
            surface = table.depth_map(d.shape)
            with np.errstate(invalid="ignore"):
                above = d < surface - settings.object_height
                table_px = np.abs(d - surface) < 0.003
    if rgb is None:
        return (above, "depth") if above is not None else (None, "none")
    import cv2

    lab = cv2.cvtColor(np.ascontiguousarray(rgb, np.uint8), cv2.COLOR_RGB2LAB).astype(np.float32)
    pick = table_px if table_px is not None and table_px.sum() > 100 else np.ones(lab.shape[:2], bool)
    ref = np.median(lab[pick], axis=0)
    coloured = np.linalg.norm(lab - ref, axis=2) > settings.colour_distance
    if above is None:
        return coloured, "colour"
    return above | coloured, "depth+colour"


# --------------------------------------------------------------------------------------------
# the rules
# --------------------------------------------------------------------------------------------


def _lookup(obj: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """``obj != 0`` at the nearest pixel of each point (any shape); False outside the image."""
    h, w = obj.shape
    ix = np.rint(px)
    iy = np.rint(py)
    inside = (ix >= 0) & (ix <= w - 1) & (iy >= 0) & (iy <= h - 1)
    flat = np.where(inside, iy * w + ix, 0).astype(np.intp)
    return (obj.reshape(-1)[flat] != 0) & inside


def _axes(g: np.ndarray) -> tuple[np.ndarray, ...]:
    g = g.astype(np.float64)
    cx, cy, w, h, t = g.T
    ux, uy = np.cos(t), np.sin(t)
    return cx, cy, w, h, ux, uy, -uy, ux


_OFF_S = np.linspace(-0.25, 0.25, 9)
_LINE_S = np.linspace(-1.0, 1.0, 65)  # in units of the opening: 16..48 is the segment |s| <= w / 2
_SEG = (16, 49)
_JAW_A = np.linspace(-0.5, 0.5, 7)  # along the jaw, in units of h
_JAW_B = np.array([0.0, 0.5, 1.0])  # outward from the footprint's inner edge, in finger thicknesses


def _off_object(obj: np.ndarray, a: tuple[np.ndarray, ...]) -> np.ndarray:
    cx, cy, w, _, ux, uy, _, _ = a
    s = w[:, None] * _OFF_S[None]
    return _lookup(obj, cx[:, None] + s * ux[:, None], cy[:, None] + s * uy[:, None]).mean(axis=1)


def _jaw_on_object(obj: np.ndarray, a: tuple[np.ndarray, ...], s: CheckSettings) -> np.ndarray:
    cx, cy, w, h, ux, uy, vx, vy = a
    t = np.maximum(2.0, s.finger_share * w)
    gap = np.maximum(s.jaw_gap_px, s.jaw_gap_share * w)
    along = (h[:, None] * _JAW_A[None])[:, :, None]  # (N, 7, 1)
    out = (gap[:, None] + t[:, None] * _JAW_B[None])[:, None, :]  # (N, 1, 3)
    worst = np.zeros(len(cx))
    for sign in (-1.0, 1.0):
        ex = (cx + sign * w / 2 * ux)[:, None, None]
        ey = (cy + sign * w / 2 * uy)[:, None, None]
        px = ex + along * vx[:, None, None] + sign * out * ux[:, None, None]
        py = ey + along * vy[:, None, None] + sign * out * uy[:, None, None]
        worst = np.maximum(worst, _lookup(obj, px, py).reshape(len(cx), -1).mean(axis=1))
    return worst


def _cannot_close(obj: np.ndarray, a: tuple[np.ndarray, ...]) -> np.ndarray:
    cx, cy, w, _, ux, uy, _, _ = a
    n = len(cx)
    s = w[:, None] * _LINE_S[None]
    on = _lookup(obj, cx[:, None] + s * ux[:, None], cy[:, None] + s * uy[:, None])  # (N, 65)
    k = np.arange(len(_LINE_S))[None]
    seg = on[:, _SEG[0] : _SEG[1]]
    hit = seg.any(axis=1)
    first = _SEG[0] + np.argmax(seg, axis=1)
    last = _SEG[1] - 1 - np.argmax(seg[:, ::-1], axis=1)
    # the run through the first / last object sample of the segment: up to the nearest off sample
    left = np.where(~on & (k < first[:, None]), k, -1).max(axis=1) + 1
    right = np.where(~on & (k > last[:, None]), k, len(_LINE_S)).min(axis=1) - 1
    step = (_LINE_S[1] - _LINE_S[0]) * w
    extent = np.minimum((right - left + 1) * step, 2 * w)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(hit & (w > 0), extent / np.where(w > 0, w, 1.0), 0.0) if n else np.zeros(0)


def _degenerate(
    g: np.ndarray, a: tuple[np.ndarray, ...], shape: tuple[int, int], s: CheckSettings
) -> np.ndarray:
    cx, cy, w, h, ux, uy, vx, vy = a
    H, W = shape
    margin = np.minimum(w - s.min_opening, h - s.min_jaw)
    for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        px = cx + su * w / 2 * ux + sv * h / 2 * vx
        py = cy + su * w / 2 * uy + sv * h / 2 * vy
        margin = np.minimum(margin, np.minimum(np.minimum(px, W - 1 - px), np.minimum(py, H - 1 - py)))
    return np.where(np.isfinite(g).all(axis=1), margin, -np.inf)


def _near_duplicate(g: np.ndarray, s: CheckSettings) -> np.ndarray:
    """Centre distance to the nearest earlier grasp group within the angle and opening gates."""
    n = len(g)
    score = np.full(n, np.inf)
    if n < 2:
        return score
    # jaw-size variants: one group per distinct (x, y, theta, w), at its first position
    base = np.ascontiguousarray(g[:, [0, 1, 2, 4]].astype(np.float32)).view(np.dtype((np.void, 16))).ravel()
    _, first_of, group = np.unique(base, return_index=True, return_inverse=True)
    order = np.argsort(first_of, kind="stable")  # groups by first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    grank = rank[group.ravel()]  # each grasp's group rank
    rep = g[first_of[order]].astype(np.float64)  # (G, 5) one row per group, in order
    G = len(rep)
    best = np.full(G, np.inf)
    cos_gate = math.radians(s.dup_angle)
    for lo in range(0, G, 512):  # (512, G) pairs at a time
        hi = min(lo + 512, G)
        d = np.hypot(rep[lo:hi, None, 0] - rep[None, :, 0], rep[lo:hi, None, 1] - rep[None, :, 1])
        dt = np.abs(((rep[lo:hi, None, 4] - rep[None, :, 4] + math.pi / 2) % math.pi) - math.pi / 2)
        wa, wb = rep[lo:hi, None, 2], rep[None, :, 2]
        dw = np.abs(wa - wb) / np.maximum(np.maximum(wa, wb), 1e-9)
        earlier = np.arange(G)[None, :] < np.arange(lo, hi)[:, None]
        ok = earlier & (dt <= cos_gate) & (dw <= s.dup_opening)
        best[lo:hi] = np.where(ok, d, np.inf).min(axis=1) if G else best[lo:hi]
    score = best[grank]
    # exact repeats of an earlier grasp (all five values) inside a group
    full = np.ascontiguousarray(g.astype(np.float32)).view(np.dtype((np.void, 20))).ravel()
    _, first_full = np.unique(full, return_index=True)
    repeat = np.ones(n, bool)
    repeat[first_full] = False
    score[repeat] = 0.0
    return score


def check_grasps(
    grasps: np.ndarray,
    obj: np.ndarray | None,
    shape: tuple[int, int],
    settings: CheckSettings,
    rules: tuple[str, ...] = RULE_NAMES,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every rule of ``rules`` on one image's grasps, vectorised over them.

    Args:
        grasps: (N, 5) float32 ``(cx, cy, w, h, theta)`` in image pixels.
        obj: (H, W) object map, nonzero on the object (:func:`object_map`), or None (the object rules are skipped:
            NaN scores, nothing flagged).
        shape: (H, W) of the image.
        settings: the thresholds.
        rules: names among :data:`RULE_NAMES`.

    Returns:
        ``rule -> (score (N,) float32, flagged (N,) bool)``.
    """
    g = np.asarray(grasps, np.float32).reshape(-1, 5)
    a = _axes(g)
    s = settings
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name in rules:
        if name not in RULES:
            raise ValueError(f"unknown rule {name!r}; expected some of {', '.join(RULE_NAMES)}")
        if RULES[name].needs_object and (obj is None or len(g) == 0):
            score = np.full(len(g), np.nan)
            flag = np.zeros(len(g), bool)
        elif name == "off_object":
            score = _off_object(obj, a)  # type: ignore[arg-type]
            flag = score < s.off_min
        elif name == "jaw_on_object":
            score = _jaw_on_object(obj, a, s)  # type: ignore[arg-type]
            flag = score > s.jaw_max
        elif name == "cannot_close":
            score = _cannot_close(obj, a)  # type: ignore[arg-type]
            flag = (score < s.close_min) | (score > s.close_max)
        elif name == "degenerate":
            score = _degenerate(g, a, shape, s)
            flag = score < 0
        else:
            score = _near_duplicate(g, s)
            flag = score <= s.dup_distance
        out[name] = (np.asarray(score, np.float32), np.asarray(flag, bool))
    return out
