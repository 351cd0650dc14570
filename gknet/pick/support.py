"""The support surface (table, bin floor) of a top-down depth image: a plane in depth-image
space fitted robustly (:func:`fit_support_plane`), or a given table depth or support depth map
(:func:`support_depth_at`). numpy only. :mod:`gknet.pick.scoring` scores grasps against it and
:mod:`gknet.pick.pose` takes the table normal from it (both re-export these names).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["FIT_POINTS", "SUPPORT_MODELS", "Support", "SupportPlane", "fit_support_plane", "support_depth_at"]

#: the most pixels :func:`fit_support_plane` fits on by default (a regular grid over larger images)
FIT_POINTS = 20_000


#: the support plane's forms: ``inverse_depth`` (1 / d = a x + b y + c: exact for any plane seen
#: by a pinhole camera, whose z depth is the reciprocal of an affine function of the pixel) and
#: ``depth`` (d = a x + b y + c: exact only for a plane facing the camera)
SUPPORT_MODELS = ("inverse_depth", "depth")


@dataclass(frozen=True)
class SupportPlane:
    """The support surface as a plane in depth-image space, ``x``, ``y`` pixels:
    ``1 / d_S(x, y) = a x + b y + c`` (``model="inverse_depth"``, 1/metres) or ``d_S(x, y) = a x + b
    y + c`` (``model="depth"``, metres). A 3D plane seen by a pinhole camera has an inverse z
    depth that is affine in the pixel, so ``inverse_depth`` is exact for a tilted table; ``depth``
    is its first-order approximation (under the real Jacquard camera, the table 1.57 m away at the
    top row and 1.43 m at the bottom, the best such plane is off by up to 2.3 mm on the real
    samples, where ``inverse_depth`` is within 0.08 mm: tests/test_scoring.py). Where
    ``a x + b y + c <= 0`` an inverse-depth plane has no depth (the horizon and beyond): NaN.

    ``inlier_share``: share of the valid depth pixels within the fit's threshold (1 for a given
    plane); ``residual``: median absolute depth residual of those inliers, metres.
    """

    a: float
    b: float
    c: float
    inlier_share: float = 1.0
    residual: float = 0.0
    model: str = "depth"

    def __post_init__(self) -> None:
        if self.model not in SUPPORT_MODELS:
            raise ValueError(
                f"support plane model must be one of {', '.join(SUPPORT_MODELS)}; got {self.model!r}"
            )

    def depth_at(self, x: npt.ArrayLike, y: npt.ArrayLike) -> np.ndarray:
        """Support depth (metres, float64) at pixel coordinates ``x``, ``y`` (broadcast)."""
        v = self.a * np.asarray(x, np.float64) + self.b * np.asarray(y, np.float64) + self.c
        if self.model == "depth":
            return v
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(v > 0, 1.0 / v, np.nan)

    def depth_map(self, shape: tuple[int, int]) -> np.ndarray:
        """``(H, W)`` float32 support depth over an image of ``shape = (H, W)``."""
        yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
        return self.depth_at(xx, yy).astype(np.float32)

    def as_dict(self) -> dict[str, float | str | None]:
        """JSON-able; a NaN residual (no inliers) is None."""
        return {
            "model": self.model,
            "a": float(self.a),
            "b": float(self.b),
            "c": float(self.c),
            "inlier_share": float(self.inlier_share),
            "residual": float(self.residual) if math.isfinite(self.residual) else None,
        }


Support = SupportPlane | float | np.ndarray


def fit_support_plane(
    depth: npt.ArrayLike,
    *,
    threshold: float = 0.004,
    iterations: int = 256,
    max_points: int = 5000,
    refine: int = 3,
    seed: int = 0,
    model: str = "inverse_depth",
    fit_points: int = FIT_POINTS,
) -> SupportPlane:
    """Fit the support plane to a depth image, robustly (RANSAC): ``1 / d = a x + b y + c`` with
    the default ``model="inverse_depth"`` (exact for a table seen by a pinhole camera, tilted or
    not), or ``d = a x + b y + c`` with ``model="depth"`` (see :class:`SupportPlane`).

    The fit sees the pixels of a regular grid of at most ``fit_points`` pixels: every ``s``-th row
    and column from the first, ``s = ceil(sqrt(H W / fit_points))`` (``s = 1``, every pixel, for an
    image of up to ``fit_points`` pixels; at 1024 x 1024, ``s = 8``: 16,384 pixels, ~15 ms instead
    of ~1 s over every pixel, with the same plane to the noise: ``benchmarks/bench_support.py``).
    ``iterations`` three-point hypotheses are drawn (all at once, from a ``numpy.random.Generator``
    seeded with ``seed``: the result is deterministic) on at most ``max_points`` of the grid's
    valid pixels; the one with most pixels within ``threshold`` metres of depth wins (first on
    ties); it is then refined ``refine`` times by least squares on its inliers among all the grid's
    valid pixels (in inverse depth weighted by d^2, so that the residuals minimised are the depth
    errors, to first order).
    Objects standing on the table, NaN pixels and outliers do not move it, as long as the table is
    the largest visible plane (the paper's view of a table or bin floor).

    Args:
        depth: ``(H, W)`` metres, NaN invalid (and, for ``inverse_depth``, depths <= 0).
        threshold: inlier distance, metres (a few times the sensor noise).
        fit_points: the most pixels the fit looks at (the grid above; ``H * W``: every pixel).

    Returns:
        The plane, with its inlier share and median inlier residual (metres of depth), both over
        the grid's valid pixels.

    Raises:
        ValueError: not a 2-D array, an unknown model, or fewer than 3 valid pixels (the grid
            falls back to every pixel when it holds fewer than 3).
    """
    full = np.asarray(depth)
    _check_fit_args(full, model, threshold, iterations, max_points, refine, fit_points)
    h, w = full.shape
    inverse = model == "inverse_depth"
    step = max(1, math.ceil(math.sqrt(h * w / fit_points)))
    while True:
        d = np.asarray(full[::step, ::step], np.float64)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(d) & (d > 0) if inverse else np.isfinite(d)
        ys, xs = np.nonzero(ok)
        if len(xs) >= 3 or step == 1:
            break
        step = 1  # a sparse depth with valid pixels off the grid: every pixel
    if len(xs) < 3:
        raise ValueError(f"fit_support_plane: {len(xs)} valid depth pixels, need at least 3")
    vals = d[ys, xs]
    ys, xs = ys * step, xs * step  # image pixels
    # normalised coordinates keep the 3x3 and least-squares systems well conditioned
    sx, sy = max(w - 1, 1), max(h - 1, 1)
    X = np.stack([xs / sx, ys / sy, np.ones(len(xs))], 1)
    target = 1.0 / vals if inverse else vals  # what the plane is affine in
    rng = np.random.default_rng(seed)
    p = _ransac(X, target, vals, inverse, threshold, iterations, max_points, rng)
    p, inl, res = _refine(X, target, vals, p, inverse, threshold, refine)
    return SupportPlane(
        a=float(p[0] / sx),
        b=float(p[1] / sy),
        c=float(p[2]),
        inlier_share=float(inl.mean()),
        residual=float(np.median(res[inl])) if inl.any() else float("nan"),
        model=model,
    )


def _check_fit_args(
    d: np.ndarray,
    model: str,
    threshold: float,
    iterations: int,
    max_points: int,
    refine: int,
    fit_points: int,
) -> None:
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W); got shape {d.shape}")
    if isinstance(fit_points, bool) or not isinstance(fit_points, int | np.integer) or fit_points < 3:
        raise ValueError(f"fit_support_plane: fit_points must be an integer >= 3, got {fit_points!r}")
    if model not in SUPPORT_MODELS:
        raise ValueError(
            f"fit_support_plane: model must be one of {', '.join(SUPPORT_MODELS)}; got {model!r}"
        )
    if not (threshold > 0 and iterations >= 1 and max_points >= 3 and refine >= 0):
        raise ValueError(
            f"fit_support_plane: threshold > 0, iterations >= 1, max_points >= 3, refine >= 0 "
            f"(got {threshold}, {iterations}, {max_points}, {refine})"
        )


def _depth_error(pred: np.ndarray, v: np.ndarray, inverse: bool) -> np.ndarray:
    """|depth error| (metres) of plane values ``pred`` at pixels of depth ``v`` (broadcast)."""
    if not inverse:
        return np.abs(pred - v)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(pred > 0, np.abs(1.0 / pred - v), np.inf)


def _lstsq(X: np.ndarray, target: np.ndarray, vals: np.ndarray, inverse: bool, sel: np.ndarray) -> np.ndarray:
    """Least squares on the rows ``sel``; in inverse depth each row weighted by d^2 (d(1/d) = -dd / d^2).
    Solved through the 3 x 3 normal equations (the coordinates are normalised to [0, 1], so they are
    well conditioned; their minimum-norm solution is the rows' own when the rows are degenerate, e.g.
    all on one line): a twentieth of the time of an SVD of the rows."""
    wt = (
        vals[sel] * vals[sel]
        if inverse
        else np.ones(int(np.count_nonzero(sel)) if sel.dtype == bool else len(sel))
    )
    rows = X[sel] * wt[:, None]
    return np.linalg.lstsq(rows.T @ rows, rows.T @ (target[sel] * wt), rcond=None)[0]


def _ransac(
    X: np.ndarray,
    target: np.ndarray,
    vals: np.ndarray,
    inverse: bool,
    threshold: float,
    iterations: int,
    max_points: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """The three-point hypothesis with most inliers (first on ties) on at most ``max_points``
    pixels; plain least squares when no hypothesis has 3 inliers (e.g. all pixels on a line)."""
    n = len(vals)
    sub = rng.choice(n, size=min(max_points, n), replace=False) if n > max_points else np.arange(n)
    Xs, ts, vs = X[sub], target[sub], vals[sub]
    tri = rng.integers(0, len(sub), size=(iterations, 3))
    A = Xs[tri]  # (I, 3, 3)
    good = np.abs(np.linalg.det(A)) > 1e-12
    params = np.zeros((iterations, 3))
    if good.any():
        params[good] = np.linalg.solve(A[good], ts[tri[good]][..., None])[..., 0]
    counts = np.full(iterations, -1, np.int64)
    for lo in range(0, iterations, 64):  # (64, M) residuals at a time
        hi = min(lo + 64, iterations)
        pred = Xs @ params[lo:hi].T  # (M, k)
        if inverse:  # |1 / pred - v| < threshold, pred > 0, without the divisions
            within = np.abs(1.0 - pred * vs[:, None]) < threshold * pred
        else:
            within = np.abs(pred - vs[:, None]) < threshold
        counts[lo:hi] = np.where(good[lo:hi], within.sum(axis=0), -1)
    if counts.max() < 3:
        return _lstsq(X, target, vals, inverse, np.ones(n, bool))
    return params[int(np.argmax(counts))]


def _refine(
    X: np.ndarray,
    target: np.ndarray,
    vals: np.ndarray,
    p: np.ndarray,
    inverse: bool,
    threshold: float,
    refine: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``refine`` least-squares passes on the inliers among all valid pixels: (plane, inliers, residuals)."""
    inl = _depth_error(X @ p, vals, inverse) < threshold
    for _ in range(refine):
        if inl.sum() < 3:
            break
        p = _lstsq(X, target, vals, inverse, inl)
        inl = _depth_error(X @ p, vals, inverse) < threshold
    return p, inl, _depth_error(X @ p, vals, inverse)


def support_depth_at(support: Support, x: np.ndarray, y: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Support depth (float64 metres) at pixel coordinates ``x``, ``y`` (any equal shapes).

    ``support``: a :class:`SupportPlane`; a number (a level table at that depth); or an ``(H, W)``
    support depth map (looked up at the nearest pixel, clipped to the image).
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if isinstance(support, SupportPlane):
        return support.depth_at(x, y)
    if isinstance(support, np.ndarray) and support.ndim == 2:
        if support.shape != tuple(shape):
            raise ValueError(f"support depth map is {support.shape}, the depth image {tuple(shape)}")
        ix = np.clip(np.rint(np.nan_to_num(x)), 0, shape[1] - 1).astype(np.intp)
        iy = np.clip(np.rint(np.nan_to_num(y)), 0, shape[0] - 1).astype(np.intp)
        return support[iy, ix].astype(np.float64)
    v = float(support)  # type: ignore[arg-type]
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"table depth must be a finite number of metres > 0; got {support!r}")
    return np.full(np.broadcast(x, y).shape, v)
