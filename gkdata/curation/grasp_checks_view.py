"""The findings of ``gkdata check-grasps`` as pictures: a rerun recording of the images with
findings (``--save-rrd``), and one PNG per flagged grasp for a person to look at.

Recording layout: each image with findings is logged with :func:`gkdata.viz.log_sample` (rgb,
depth, mask, every grasp in green, keypoints, info) on the ``sample`` timeline at its store
index, and the flagged grasps of each rule at ``{store}/{key}/findings/{rule}`` as closed line
strips in the rule's colour (:data:`RULE_COLORS`), labelled with their content id and score.
rerun is imported inside the functions.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from gkdata.geometry import grasps_to_corners

from .grasp_checks_store import GraspChecks

__all__ = ["RULE_COLORS", "write_findings_recording", "draw_finding"]

#: RGB colour of each rule's flagged rectangles
RULE_COLORS: dict[str, tuple[int, int, int]] = {
    "off_object": (255, 60, 60),
    "jaw_on_object": (255, 150, 0),
    "cannot_close": (230, 0, 230),
    "degenerate": (255, 255, 0),
    "near_duplicate": (0, 160, 255),
}


def write_findings_recording(
    path: str | os.PathLike[str], store: Any, c: GraspChecks, *, store_name: str
) -> int:
    """Write a rerun ``.rrd`` recording of every image of ``c`` with a finding to ``path``;
    returns how many images were logged."""
    import rerun as rr

    from gkdata.viz import log_sample

    rec = rr.RecordingStream("gkdata", recording_id=f"{store_name}/check-grasps")
    rec.save(str(path))
    n = 0
    try:
        for i, key in enumerate(c.keys):
            a, b = int(c.offsets[i]), int(c.offsets[i + 1])
            hits = {r: np.flatnonzero(c.flags[r][a:b]) for r in c.rules}
            if not any(len(h) for h in hits.values()):
                continue
            sample = store[key]
            paths = log_sample(rec, sample, store_name=store_name, index=i)
            root = paths["grasps"].rsplit("/", 1)[0]
            for r, idx in hits.items():
                if not len(idx):
                    continue
                corners = grasps_to_corners(sample.grasps[idx])
                strips = np.concatenate([corners, corners[:, :1]], axis=1)
                labels = [f"{c.ids[a + j]} {r} {float(c.scores[r][a + j]):.2f}" for j in idx]
                rec.log(
                    f"{root}/findings/{r}",
                    rr.LineStrips2D(
                        strips, colors=RULE_COLORS[r], labels=labels, radii=rr.Radius.ui_points(2.0)
                    ),
                )
            n += 1
        rec.flush()
    finally:
        rec.disconnect()
    return n


def draw_finding(
    rgb: np.ndarray,
    obj: np.ndarray | None,
    grasps: np.ndarray,
    index: int,
    rule: str,
    *,
    pad: int = 60,
    scale: int = 3,
) -> np.ndarray:
    """An RGB crop around grasp ``index`` of an image, scaled ``scale`` x: the object tinted cyan,
    the image's other grasps thin grey, the flagged one in the rule's colour with its opening
    edge (p0 -> p1) white and its centre a dot."""
    import cv2

    img = rgb.copy()
    if obj is not None:
        on = np.asarray(obj) != 0
        img[on] = (img[on] * 0.55 + np.array([0, 110, 110])).astype(np.uint8)
    corners = grasps_to_corners(np.asarray(grasps, np.float32))
    g = corners[index]
    x0, y0 = np.floor(g.min(axis=0)).astype(int) - pad
    x1, y1 = np.ceil(g.max(axis=0)).astype(int) + pad
    h, w = img.shape[:2]
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
    crop = cv2.resize(img[y0:y1, x0:x1], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)

    def pts(c: np.ndarray) -> np.ndarray:
        return np.rint((c - [x0, y0]) * scale * 16).astype(np.int32)

    for j, c in enumerate(corners):
        if j != index:
            cv2.polylines(crop, [pts(c)], True, (150, 150, 150), 1, cv2.LINE_AA, shift=4)
    cv2.polylines(crop, [pts(g)], True, RULE_COLORS[rule], 2, cv2.LINE_AA, shift=4)
    cv2.line(crop, tuple(pts(g[0])), tuple(pts(g[1])), (255, 255, 255), 2, cv2.LINE_AA, shift=4)
    centre = pts(g.mean(axis=0, keepdims=True))[0]
    cv2.circle(crop, tuple(centre), 4 * 16, RULE_COLORS[rule], -1, cv2.LINE_AA, shift=4)
    return crop
