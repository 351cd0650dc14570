"""The scene in 3-D for rerun recordings: the depth image as a coloured point cloud in the camera
frame and a parallel-jaw gripper drawn at a grasp pose (``gknet pick --save`` and ``gknet predict
--save`` with ``--camera``).

Entity layout under ``ROOT`` (``pick`` or ``predict``)::

    ROOT/scene                 ViewCoordinates RDF (static): the camera's optical frame
    ROOT/scene/points          Points3D, every valid depth pixel deprojected (at most ~200k, strided)
    ROOT/scene/camera          Pinhole of the camera (the image plane drawn in the 3-D view)
    ROOT/scene/gripper         LineStrips3D: the two fingers, the palm and the approach line
    ROOT/scene/gripper/axes    Arrows3D: the pose's x (closing, red), y (green), z (approach, blue)

The gripper's size is the pose's: fingers ``opening_m`` apart, ``jaw_m`` wide (at least 1 cm),
``finger_length`` long; the palm sits behind the fingertips, against the approach.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gkdata.camera import Camera

__all__ = ["gripper_lines", "log_scene_3d"]


def gripper_lines(
    position: np.ndarray, rotation: np.ndarray, opening: float, jaw: float, finger_length: float = 0.04
) -> list[np.ndarray]:
    """Polylines ``(M, 3)`` (camera frame) of a parallel-jaw gripper at a pose: each finger a
    rectangle in the x-z plane's normal direction, the palm joining them, the approach line."""
    x, y, z = rotation[:, 0], rotation[:, 1], rotation[:, 2]
    half_w, half_j = opening / 2, max(jaw, 0.01) / 2
    lines = []
    for side in (-1.0, 1.0):
        tip = position + side * half_w * x
        base = tip - finger_length * z
        lines.append(
            np.stack(
                [tip - half_j * y, tip + half_j * y, base + half_j * y, base - half_j * y, tip - half_j * y]
            )
        )
    palm_l, palm_r = position - half_w * x - finger_length * z, position + half_w * x - finger_length * z
    lines.append(np.stack([palm_l, palm_r]))
    mid = (palm_l + palm_r) / 2
    lines.append(np.stack([mid, mid - 0.05 * z]))
    return lines


def log_scene_3d(
    rec: Any,
    root: str,
    camera: Camera,
    depth: np.ndarray,
    rgb: np.ndarray | None,
    pose: dict[str, Any] | None,
    *,
    max_points: int = 200_000,
) -> None:
    """Log the point cloud and (when ``pose`` is given: a camera-frame pose as
    :meth:`gknet.pick.pose.GraspPoses.as_dict` writes it) the gripper to the recording ``rec``."""
    import rerun as rr

    h, w = depth.shape
    step = max(1, int(np.ceil(np.sqrt(h * w / max_points))))
    vv, uu = np.mgrid[0:h:step, 0:w:step]
    d = depth[::step, ::step]
    ok = np.isfinite(d) & (d > 0)
    pts = camera.deproject(np.stack([uu[ok], vv[ok]], 1).astype(np.float64), d[ok].astype(np.float64))
    colours = rgb[::step, ::step][ok] if rgb is not None else None
    rec.log(f"{root}/scene", rr.ViewCoordinates.RDF, static=True)
    rec.log(
        f"{root}/scene/points", rr.Points3D(pts.astype(np.float32), colors=colours, radii=0.0015), static=True
    )
    rec.log(
        f"{root}/scene/camera",
        rr.Pinhole(image_from_camera=camera.K, resolution=[w, h], image_plane_distance=0.1),
        static=True,
    )
    if pose is None:
        return
    p = np.asarray(pose["position"], np.float64)
    r = np.asarray(pose["rotation"], np.float64)
    rec.log(
        f"{root}/scene/gripper",
        rr.LineStrips3D(
            gripper_lines(p, r, float(pose["opening_m"]), float(pose["jaw_m"])),
            colors=(255, 220, 0),
            radii=0.002,
        ),
        static=True,
    )
    rec.log(
        f"{root}/scene/gripper/axes",
        rr.Arrows3D(origins=[p, p, p], vectors=(0.03 * r.T), colors=[(255, 0, 0), (0, 200, 0), (0, 80, 255)]),
        static=True,
    )
