"""The rerun recording of ``gknet pick --save``: the depth, the support, every candidate with its
scores, and the chosen grasp's fingers and regions."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gkdata.geometry import grasps_to_corners
from gknet.pick.scoring import SUPPORT_TOLERANCE
from gknet.pick.support import support_depth_at

__all__ = ["REGION_CLASSES", "save_pick_recording"]

#: region classes of ``pick/chosen/regions``: id -> (label, RGBA)
REGION_CLASSES = {
    1: ("finger free", (0, 200, 0, 160)),
    2: ("finger collision", (255, 0, 0, 190)),
    3: ("interior occupied", (0, 160, 255, 150)),
    4: ("interior empty", (255, 255, 255, 70)),
}


def _colour_map(values: np.ndarray) -> np.ndarray:
    """(H, W) floats in [0, 1], NaN transparent -> (H, W, 4) uint8 (OpenCV viridis)."""

    ok = np.isfinite(values)
    lut = cv2.applyColorMap(
        np.clip(np.nan_to_num(values) * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS
    )
    rgba = np.dstack([lut[..., ::-1], np.where(ok, 200, 0).astype(np.uint8)])
    return np.ascontiguousarray(rgba)


def save_pick_recording(path: str | os.PathLike[str], result: Any) -> None:
    """Write the rerun recording of a pick (the :class:`~gknet.pick.choose.Pick` of
    :func:`gknet.pick.choose.choose_grasp`) to ``path`` (the CLI writes it to a temporary sibling and
    renames it). Entity layout::

        pick                      AnnotationContext (static): classes of pick/chosen/regions
        pick/rgb                  Image (with --rgb)
        pick/depth                DepthImage, metres (NaN logged as 0)
        pick/support              DepthImage, the support surface's depth
        pick/candidates           LineStrips2D, every candidate rectangle (w x h), label "rank: s_g", rejected grey
        pick/candidates/centres   Points2D, coloured by s_g
        pick/chosen               LineStrips2D, the chosen grasp
        pick/chosen/fingers       LineStrips2D, its left and right finger rectangles
        pick/chosen/interior      LineStrips2D, the region between its fingers
        pick/chosen/regions       SegmentationImage, its finger pixels free / colliding, interior occupied / empty
        pick/scores/{s_c,s_o,s_h,s_g}  Image RGBA: each valid candidate's score painted on its interior rectangle
                                  (viridis, s_g divided by the sum of the weights), better candidates on top
        pick/info                 TextDocument (markdown)
        pick/scene/...            with a camera: the 3-D point cloud and the gripper at the chosen
                                  grasp's pose (:mod:`gknet.pick.scene3d`)
    """
    import rerun as rr

    depth, sc = result.depth, result.scores
    rec = rr.RecordingStream("gknet-pick", recording_id=f"pick/{Path(path).name}")
    rec.save(str(path))
    rec.log(
        "pick",
        rr.AnnotationContext(
            [rr.AnnotationInfo(id=k, label=lab, color=col) for k, (lab, col) in REGION_CLASSES.items()]
        ),
        static=True,
    )
    sup = _log_images(rec, result.rgb, depth, result.support)
    if len(sc.grasps):
        _log_candidates(rec, sc)
        _log_score_maps(rec, sc, depth.shape)
    best = sc.best
    if best is not None:
        _log_chosen(rec, sc, best, depth, sup)
    _log_info(rec, sc, best, result.network_scores)
    if result.setup is not None and result.camera_poses is not None:
        from gknet.pick.scene3d import log_scene_3d

        pose = None if best is None else result.camera_poses.as_dict(best)
        log_scene_3d(rec, "pick", result.setup.camera, depth, result.rgb, pose)
    rec.flush()
    rec.disconnect()


def _log_images(rec: Any, rgb: np.ndarray | None, depth: np.ndarray, support: Any) -> np.ndarray:
    """pick/rgb, pick/depth, pick/support; returns the support depth map (H, W) float32."""
    import rerun as rr

    h, w = depth.shape
    if rgb is not None:
        rec.log("pick/rgb", rr.Image(rgb, color_model="RGB"), static=True)
    rec.log(
        "pick/depth", rr.DepthImage(np.nan_to_num(depth, nan=0.0).astype(np.float32), meter=1.0), static=True
    )
    yy, xx = np.mgrid[0:h, 0:w]
    sup = support_depth_at(support, xx, yy, (h, w)).astype(np.float32)
    rec.log("pick/support", rr.DepthImage(sup, meter=1.0), static=True)
    return sup


def _weight_sum(sc: Any) -> float:
    return max(sc.weights.collision + sc.weights.occupancy + sc.weights.height, 1e-12)


def _log_candidates(rec: Any, sc: Any) -> None:
    """pick/candidates (rectangles labelled "rank: s_g" or the reason) and their centres."""
    import rerun as rr

    g = sc.grasps
    rank_of = np.empty(len(g), np.int64)
    rank_of[sc.ranking] = np.arange(1, len(g) + 1)
    c = grasps_to_corners(g)
    strips = np.concatenate([c, c[:, :1]], axis=1)
    norm = np.nan_to_num(sc.total / _weight_sum(sc))
    colours = [
        (int(255 * (1 - v)), int(255 * v), 60) if ok else (128, 128, 128) for v, ok in zip(norm, sc.valid)
    ]
    labels = [
        f"{rank_of[i]}: {sc.total[i]:.2f}" if sc.valid[i] else f"{rank_of[i]}: {sc.reason[i]}"
        for i in range(len(g))
    ]
    rec.log(
        "pick/candidates",
        rr.LineStrips2D(strips, colors=colours, labels=labels, draw_order=10.0),
        static=True,
    )
    rec.log(
        "pick/candidates/centres",
        rr.Points2D(g[:, :2], colors=colours, radii=rr.Radius.ui_points(3.0), draw_order=11.0),
        static=True,
    )


def _log_score_maps(rec: Any, sc: Any, shape: tuple[int, int]) -> None:
    """pick/scores/{s_c,s_o,s_h,s_g}: each valid candidate's score painted on its interior
    rectangle, worst first so that the best end on top."""
    import rerun as rr

    h, w = shape
    _, _, inner = sc.regions()
    order = [i for i in sc.ranking[::-1].tolist() if sc.valid[i]]
    for name, vals in (
        ("s_c", sc.collision),
        ("s_o", sc.occupancy),
        ("s_h", sc.height),
        ("s_g", sc.total / _weight_sum(sc)),
    ):
        img = np.full((h, w), np.nan, np.float32)
        for i in order:
            cv2.fillPoly(
                img, [np.round(inner[i] * 16).astype(np.int32)], float(vals[i]), lineType=cv2.LINE_8, shift=4
            )
        rec.log(
            f"pick/scores/{name}", rr.Image(_colour_map(img), color_model="RGBA", draw_order=2.0), static=True
        )


def _log_chosen(rec: Any, sc: Any, best: int, depth: np.ndarray, sup: np.ndarray) -> None:
    """pick/chosen, its fingers, its interior and the segmentation of their pixels."""
    import rerun as rr

    cb = grasps_to_corners(sc.grasps[best : best + 1])
    rec.log(
        "pick/chosen",
        rr.LineStrips2D(
            np.concatenate([cb, cb[:, :1]], 1),
            colors=(255, 220, 0),
            labels=[f"chosen: s_g {sc.total[best]:.3f}"],
            radii=rr.Radius.ui_points(2.0),
            draw_order=20.0,
        ),
        static=True,
    )
    left, right, inner1 = sc.regions(best)
    fingers = np.concatenate([left, right])
    rec.log(
        "pick/chosen/fingers",
        rr.LineStrips2D(np.concatenate([fingers, fingers[:, :1]], 1), colors=(255, 0, 0), draw_order=21.0),
        static=True,
    )
    rec.log(
        "pick/chosen/interior",
        rr.LineStrips2D(np.concatenate([inner1, inner1[:, :1]], 1), colors=(0, 160, 255), draw_order=21.0),
        static=True,
    )
    h, w = depth.shape
    seg = np.zeros((h, w), np.uint8)
    fmask = np.zeros((h, w), np.uint8)
    for poly in fingers:
        cv2.fillPoly(fmask, [np.round(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    imask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(imask, [np.round(inner1[0] * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    with np.errstate(invalid="ignore"):
        free = depth > sc.centre_depth[best]
        above = depth < sup - SUPPORT_TOLERANCE
    seg[(imask > 0) & above] = 3
    seg[(imask > 0) & ~above] = 4
    seg[(fmask > 0) & free] = 1
    seg[(fmask > 0) & ~free] = 2
    rec.log("pick/chosen/regions", rr.SegmentationImage(seg, draw_order=5.0), static=True)


def _log_info(rec: Any, sc: Any, best: int | None, net_scores: list[float] | None) -> None:
    import rerun as rr

    info = ["# gknet pick", f"- candidates: {len(sc.grasps)}, valid: {int(sc.valid.sum())}"]
    if best is not None:
        info.append(
            f"- chosen: rank 1, s_g {sc.total[best]:.3f} = s_c {sc.collision[best]:.3f} + s_o {sc.occupancy[best]:.3f} "
            f"+ s_h {sc.height[best]:.3f}" + (f", network score {net_scores[best]:.3f}" if net_scores else "")
        )
    rec.log("pick/info", rr.TextDocument("\n".join(info), media_type=rr.MediaType.MARKDOWN), static=True)
