"""Training targets of a representation's ground truth: heatmaps with Gaussian peaks and padded
per-keypoint arrays (numpy), what :mod:`gknet.representations.losses` reads.

Heatmaps follow :mod:`gkdata.render` for every keypoint: a Gaussian of diameter ``2r + 1``,
sigma = diameter / 6, peak exactly 1 at the keypoint's pixel in its class channel, merged by
element-wise maximum, clipped at the border; the radius ``r`` is CornerNet's corrected radius
(:func:`gkdata.render.gaussian_radius`, min overlap 0.7) of the grasp's rectangle ``(w / R, h / R)``
-- the same radius for all keypoints of a grasp, as render_targets uses one for lm, rm and ct. (LmRm
itself is trained from :func:`gkdata.render.pad_targets`, unchanged.)

Padded arrays, K = ``max_grasps`` (the first K kept grasps): per keypoint ``<name>_index`` (K,)
int64 flat ``y * W + x``, ``<name>_offset`` (K, 2) float32, ``<name>_<extra>`` (K,) float32; and
``classes`` (K,), ``mask`` (K,) bool.
"""

from __future__ import annotations

import numpy as np

from gkdata.render import gaussian_radius
from gkdata.representations.base import Encoded, Representation

__all__ = ["representation_targets"]


def _draw(heat: np.ndarray, c: int, x: int, y: int, r: int) -> None:
    sigma = (2 * r + 1) / 6.0
    yy, xx = np.ogrid[-r : r + 1, -r : r + 1]
    g = np.exp(-(xx * xx + yy * yy) / (2 * sigma * sigma))
    g[g < np.finfo(g.dtype).eps * g.max()] = 0
    _, H, W = heat.shape
    left, right = min(x, r), min(W - x, r + 1)
    top, bottom = min(y, r), min(H - y, r + 1)
    patch = heat[c, y - top : y + bottom, x - left : x + right]
    np.maximum(patch, g[r - top : r + bottom, r - left : r + right].astype(np.float32), out=patch)


def representation_targets(
    rep: Representation, enc: Encoded, grasps: np.ndarray, max_grasps: int
) -> dict[str, np.ndarray]:
    """The targets of one image (module docstring) from its ground truth ``enc`` and the grasps
    (N, 5) input pixels it was made from (for the Gaussian radii)."""
    s = enc.settings
    C, R = s.num_classes, s.stride
    Wo, Ho = s.output_size
    k = min(enc.num_kept, max_grasps)
    g = np.asarray(grasps, np.float64)[enc.grasp_index]
    radius = np.maximum(0, np.floor(gaussian_radius(g[:, 3] / R, g[:, 2] / R, s.min_overlap))).astype(
        np.int64
    )
    out: dict[str, np.ndarray] = {}
    for j, kp in enumerate(rep.keypoints):
        heat = np.zeros((C, Ho, Wo), np.float32)
        for i in range(enc.num_kept):
            _draw(
                heat, int(enc.classes[i]), int(enc.pixels[i, j, 0]), int(enc.pixels[i, j, 1]), int(radius[i])
            )
        out[kp.name] = heat
        index = np.zeros(max_grasps, np.int64)
        index[:k] = (enc.pixels[:k, j, 1] * Wo + enc.pixels[:k, j, 0]).astype(np.int64)
        out[f"{kp.name}_index"] = index
        off = np.zeros((max_grasps, 2), np.float32)
        off[:k] = enc.offsets[:k, j]
        out[f"{kp.name}_offset"] = off
        for e in kp.extras:
            v = np.zeros(max_grasps, np.float32)
            v[:k] = enc.extras[e][:k, j]
            out[f"{kp.name}_{e}"] = v
    cls = np.zeros(max_grasps, np.int64)
    cls[:k] = enc.classes[:k]
    mask = np.zeros(max_grasps, bool)
    mask[:k] = True
    out["classes"], out["mask"] = cls, mask
    return out
