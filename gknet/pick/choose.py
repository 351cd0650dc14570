"""``gknet pick`` as one library call: candidates (GKNet's or a file's) scored on a depth image with
the paper's bin-picking score, ranked, and the grasp to execute chosen (``schemas/pick.schema.json``)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from gkdata.camera import CameraFileError
from gkdata.camera.depth import DepthScaleError, read_depth
from gknet.pick.candidates import CandidatesError, read_candidates
from gknet.pick.gripper import read_gripper
from gknet.pick.pose import GraspPoses, PoseSetup, read_pose_setup
from gknet.pick.scoring import GraspScores, GripperModel, ScoreWeights, score_grasps
from gknet.pick.support import fit_support_plane

__all__ = ["PICK_FORMAT", "PICK_FORMAT_VERSION", "PickInputError", "Pick", "choose_grasp"]

PICK_FORMAT = "gknet-pick"
#: 1.1: the plane support says its model; 1.2: poses with a camera (pose, pose_setup); 1.3: depth_scale
PICK_FORMAT_VERSION = "1.3"


class PickInputError(ValueError):
    """An input of a pick that cannot be used (checkpoint, image, depth, candidates file, a depth
    with no support plane); the message names the file."""


@dataclass
class Pick:
    """The result of :func:`choose_grasp`: ``doc`` (the pick document, ``schemas/pick.schema.json``)
    and what a recording shows (:func:`gknet.pick.recording.save_pick_recording`); with a camera
    the candidates' poses in the camera frame (for drawing) and the setup."""

    doc: dict[str, Any]
    rgb: np.ndarray | None
    depth: np.ndarray
    support: Any
    scores: GraspScores
    network_scores: list[float] | None
    camera_poses: GraspPoses | None = None
    setup: PoseSetup | None = None


def _num(x: Any) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None


def _candidates(
    checkpoint: str | None,
    candidates_path: str | None,
    rgb: np.ndarray | None,
    depth: np.ndarray,
    top: int,
    device: Any,
) -> tuple[list[list[float]], list[float] | None, list[int]]:
    """(grasps, network scores or None, index of each in the network's / the file's order)."""
    h, w = depth.shape
    if checkpoint is not None:
        from gknet.checkpoint import CheckpointError
        from gknet.predict import load_model, predict

        try:
            model, ck = load_model(checkpoint, device)
        except CheckpointError as exc:
            raise PickInputError(str(exc)) from None
        res = predict(model, ck, rgb, depth, top=top, device=device)
        return res["grasps"], res["scores"], list(range(len(res["grasps"])))
    assert candidates_path is not None
    try:
        grasps, scores = read_candidates(candidates_path, (w, h))
    except CandidatesError as exc:
        raise PickInputError(str(exc)) from None
    order = list(range(len(grasps)))
    if scores is not None:
        order.sort(key=lambda i: -scores[i])  # stable: ties in file order
    index = order[:top]
    return [grasps[i] for i in index], None if scores is None else [scores[i] for i in index], index


def _support(
    depth: np.ndarray, depth_path: str, table_depth: float | None, model: str
) -> tuple[Any, dict[str, Any]]:
    """The support (a table depth or a fitted plane) and its document."""
    if table_depth is not None:
        return float(table_depth), {"kind": "table", "depth": float(table_depth)}
    try:
        plane = fit_support_plane(depth, model=model)
    except ValueError as exc:
        raise PickInputError(f"{depth_path}: {exc}") from None
    return plane, {"kind": "plane", **plane.as_dict()}


def _rows(
    sc: GraspScores,
    grasps: np.ndarray,
    net_scores: list[float] | None,
    file_index: list[int],
    poses: GraspPoses | None,
) -> list[dict[str, Any]]:
    """The ranked candidate rows of the pick document (with ``pose`` when there are poses)."""
    rows = []
    for rank, i in enumerate(sc.ranking.tolist(), start=1):
        row = {
            "rank": rank,
            "index": int(file_index[i]),
            "grasp": [float(x) for x in grasps[i]],
            "network_score": None if net_scores is None else float(net_scores[i]),
            "s_c": _num(sc.collision[i]),
            "s_o": _num(sc.occupancy[i]),
            "s_h": _num(sc.height[i]),
            "s_g": _num(sc.total[i]),
            "valid": bool(sc.valid[i]),
            "reason": sc.reason[i] or None,
            "centre_depth": _num(sc.centre_depth[i]),
            "support_depth": _num(sc.support_depth[i]),
        }
        if poses is not None:
            row["pose"] = poses.as_dict(i) if sc.valid[i] else None
        rows.append(row)
    return rows


def _chosen(sc: GraspScores, first_row: dict[str, Any] | None) -> dict[str, Any] | None:
    """The chosen grasp's document (the rank-1 row with its finger rectangles), or None."""
    best = sc.best
    if best is None or first_row is None:
        return None
    left, right, inner = sc.regions(best)
    return {
        **first_row,
        "fingers": {
            "left": left[0].tolist(),
            "right": right[0].tolist(),
            "interior": inner[0].tolist(),
            "finger_width_px": float(sc.finger_width_px[best]),
            "finger_depth_px": float(sc.finger_depth_px[best]),
        },
    }


def _read_inputs(
    rgb_path: str | None, depth_path: str, setup: PoseSetup | None, depth_scale: float | None = None
) -> tuple[np.ndarray | None, np.ndarray, float]:
    from gknet.predict import read_image

    try:
        rgb = read_image(rgb_path) if rgb_path else None
        dimg = read_depth(depth_path, rgb.shape[:2] if rgb is not None else None, scale=depth_scale)
        if setup is not None:
            setup.check_image(dimg.metres.shape, depth_path)
    except (DepthScaleError, CameraFileError):  # usage errors (exit 2), not an unusable input
        raise
    except ValueError as exc:
        raise PickInputError(str(exc)) from None
    return rgb, dimg.metres, dimg.scale


def choose_grasp(
    *,
    depth_path: str,
    checkpoint: str | None = None,
    candidates_path: str | None = None,
    rgb_path: str | None = None,
    table_depth: float | None = None,
    support_model: str = "inverse_depth",
    gripper_path: str | None = None,
    weights: ScoreWeights | None = None,
    top: int = 100,
    device: Any = "cpu",
    camera_path: str | None = None,
    extrinsics_path: str | None = None,
    approach: str = "camera",
    depth_offset: float = 0.0,
    depth_scale: float | None = None,
) -> Pick:
    """Score and rank candidate grasps on a depth image and choose the one to execute.

    Args:
        depth_path: top-down depth (float TIFF in metres, 16-bit PNG in mm, .npy in metres).
        checkpoint, rgb_path: GKNet proposes its ``top`` best grasps on the RG-D image; or
        candidates_path: a candidates file (:mod:`gknet.pick.candidates`), its first ``top`` (by score when it has scores).
        table_depth: the support is a table at this depth (metres); None fits a plane to the depth
            (``support_model``, :func:`gknet.pick.support.fit_support_plane`).
        gripper_path: a gripper file (:mod:`gknet.pick.gripper`); None: the default gripper. With
            a camera, lengths in metres need no ``fx`` (the camera's is used).
        weights: of the three scores in s_g (default 1, 1, 1).
        camera_path, extrinsics_path, approach, depth_offset: with a camera file, every valid
            candidate's 6-DoF pose (:func:`gknet.pick.pose.grasp_poses`; in the base frame with
            extrinsics).

    Raises:
        GripperFileError, CameraFileError: the gripper / camera files (usage errors);
        DepthScaleError: a depth implausible in the units given (``depth_scale``, a usage error);
        PickInputError: any other input.
    """
    t0 = time.perf_counter()
    if (checkpoint is None) == (candidates_path is None):
        raise ValueError("give either a checkpoint or a candidates file")
    if checkpoint is not None and rgb_path is None:
        raise ValueError("a checkpoint needs the rgb image (the network's input)")
    w8 = weights or ScoreWeights()
    setup = (
        read_pose_setup(camera_path, extrinsics_path, approach=approach, depth_offset=depth_offset)
        if camera_path
        else None
    )
    fx = None if setup is None else setup.camera.fx
    gripper = read_gripper(gripper_path, camera_fx=fx) if gripper_path else GripperModel()
    rgb, depth, used_scale = _read_inputs(rgb_path, depth_path, setup, depth_scale)
    h, w = depth.shape
    grasps_l, net_scores, file_index = _candidates(checkpoint, candidates_path, rgb, depth, top, device)
    with np.errstate(over="ignore"):  # a width beyond float32 is inf: scored as not finite
        grasps = np.asarray(grasps_l, np.float32).reshape(-1, 5)
    support, support_doc = _support(depth, depth_path, table_depth, support_model)
    sc = score_grasps(depth, grasps, gripper, support=support, weights=w8)
    cam_poses = poses = None
    if setup is not None:
        # the pick's plane was fitted on the raw pixels: right for the table normal unless the lens distorts
        pose_support = support if table_depth is not None or not setup.camera.distorted else None
        try:
            cam_poses, poses = setup.poses(grasps, depth, pose_support)
        except ValueError as exc:
            raise PickInputError(f"{depth_path}: {exc}") from None
    rows = _rows(sc, grasps, net_scores, file_index, poses)
    doc: dict[str, Any] = {
        "format": PICK_FORMAT,
        "format_version": PICK_FORMAT_VERSION,
        "source": {"checkpoint": checkpoint, "candidates": candidates_path},
        "rgb": rgb_path,
        "depth": depth_path,
        "depth_scale": used_scale,
        "image_size": [int(w), int(h)],
        "gripper": gripper.as_dict(),
        "support": support_doc,
        "weights": {"collision": w8.collision, "occupancy": w8.occupancy, "height": w8.height},
        "candidates": rows,
        "valid": int(sc.valid.sum()),
        "rejected": {r: int(sum(1 for x in sc.reason if x == r)) for r in sorted(set(sc.reason) - {""})},
        "chosen": _chosen(sc, rows[0] if rows else None),
    }
    if setup is not None:
        doc["pose_setup"] = setup.as_dict()
    doc["seconds"] = round(time.perf_counter() - t0, 4)
    return Pick(doc, rgb, depth, support, sc, net_scores, cam_poses, setup)
