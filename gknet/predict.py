"""Running a trained GKNet: checkpoint -> model, image (+ depth) -> grasps (``gknet predict``).

The input goes through exactly the evaluation pipeline of training (RG-D, letterbox to the
checkpoint's input size, the checkpoint's normalisation; an imported release checkpoint's
``preprocess``: its channel order, depth scaling and plain bilinear letterbox); the decoded grasps are mapped back to
the image's pixels through the inverse of the letterbox, in the grasp layout of CONVENTIONS.md.

Every value comes back in the image's pixels, ``h`` too: the network predicts no jaw size, so ``h``
is the checkpoint's fixed jaw size in network-input pixels (:func:`input_height`: the training
split's mean h after its letterbox) mapped back by the same letterbox scale as ``w``, i.e.
``h = input_height / s`` with ``s = input_size / max(image width, height)``.

Distinct grasps: the decoder can pair the same two keypoint pixels once per orientation class
(the classes' scores differ, the decoded grasp, whose angle comes from the keypoints, does not).
:func:`distinct_grasps` keeps the best-scored grasp of each (lm cell, rm cell) pair on the
stride-4 heatmap, so ``--top`` lists distinct grasps.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import torch

if TYPE_CHECKING:
    from gknet.pick.pose import GraspPoses, PoseSetup

__all__ = [
    "Prediction",
    "predict_image",
    "save_prediction_recording",
    "load_model",
    "read_image",
    "predict",
    "distinct_grasps",
    "input_height",
    "mean_input_height",
    "device_name",
    "time_inference",
    "PREDICTION_FORMAT",
    "decode_params",
]

PREDICTION_FORMAT = "gknet-prediction"
#: 1.1: with a camera, ``poses`` (one per grasp, or null) and ``pose_setup``; 1.2: ``h`` in image
#: pixels (``input_height`` / ``letterbox_scale``), duplicates of one keypoint pair removed, ``depth_scale``
PREDICTION_FORMAT_VERSION = "1.2"


def load_model(
    checkpoint: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The model of a checkpoint in eval mode on ``device``, and the checkpoint dict."""
    from gknet.checkpoint import CheckpointError, load_checkpoint
    from gknet.models import build_model

    ck = load_checkpoint(checkpoint)
    a = ck["arch"]
    try:
        model = build_model(
            a["arch"], int(a["num_classes"]), width=a.get("width"), non_local=bool(a.get("non_local", True))
        )
        model.load_state_dict(ck["model"])
    except (ValueError, RuntimeError, KeyError) as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        detail = next(
            (ln for ln in lines if ln.startswith(("size mismatch", "Missing key", "Unexpected key"))),
            lines[0] if lines else "",
        )
        raise CheckpointError(f"{checkpoint}: the weights do not fit the model {a}: {detail[:300]}") from None
    return model.to(device).eval(), ck


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """An image file as (H, W, 3) uint8 RGB; raises ValueError naming the file."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _transform(ck: dict[str, Any]) -> Any:
    from gknet.data import GraspTransform, Normalization, transform_options

    return GraspTransform(
        input_size=int(ck["input_size"]),
        num_classes=int(ck["num_classes"]),
        norm=Normalization.from_dict(ck["normalization"]),
        max_grasps=1,
        **transform_options(ck.get("preprocess")),
    )


def mean_input_height(store: Any, keys: list[str], input_size: int) -> float:
    """Mean grasp jaw size h over ``keys`` in network-input pixels: each sample's h (store pixels)
    times its image's letterbox scale ``input_size / max(width, height)`` (what training records as
    a checkpoint's ``input_height``). Reads the grasps and the stored image shape, no pixels.
    Raises ValueError when ``keys`` hold no grasps."""
    hs = []
    for k in keys:
        g = store.read(k, "grasps")["grasps"]
        if g is None or not len(g):
            continue
        grp = store.group(k)
        name = next((n for n in ("rgb", "depth") if n in grp), None)  # a depth-only sample: its depth
        if name is None:
            continue
        shape = tuple(int(x) for x in grp[name].attrs.get("shape", grp[name].shape))
        hs.append(g[:, 3].astype(np.float64) * (float(input_size) / max(shape[0], shape[1])))
    if not hs:
        raise ValueError("no grasps to take the mean height from")
    return float(np.concatenate(hs).mean())


def input_height(ck: dict[str, Any]) -> float:
    """The fixed jaw size ``h`` of a checkpoint's grasps in network-input pixels (CONVENTIONS.md:
    the network predicts no jaw size; the metric fixes it at the training split's mean h).

    ``ck["input_height"]`` where training recorded it (:func:`mean_input_height`); else
    ``ck["height"]``: an imported release checkpoint gives it in input pixels (20.0 AJD, 23.33
    Cornell); an older trained checkpoint gives it in its store's pixels, the same value when the
    store's images are the input size (the demo's 128 px store at 128 px input)."""
    v = ck.get("input_height")
    return float(ck["height"] if v is None else v)


def distinct_grasps(grasps: np.ndarray, *, stride: int = 4) -> np.ndarray:
    """Indices of the first grasp of each distinct keypoint pair, in their order (best first).

    Rule: two decoded grasps are one grasp when their left-middle keypoints
    ``lm = c - w/2 (cos theta, sin theta)`` fall in the same heatmap cell ``floor(lm / stride)`` and
    their right-middle keypoints ``rm = c + w/2 (cos theta, sin theta)`` in the same
    ``floor(rm / stride)`` (CONVENTIONS.md), whatever their orientation classes: the decoder pairs
    the same two peaks under several classes, with different scores, into one rectangle. The
    first (best-scored) of each is kept, with its score.

    Args:
        grasps: (N, 5) ``(cx, cy, w, h, theta)`` in network-input pixels, best first.
        stride: the output stride R.
    Returns:
        (M,) int64 indices into the N grasps, increasing.
    """
    g = np.asarray(grasps, np.float64).reshape(-1, 5)
    half = np.stack([np.cos(g[:, 4]), np.sin(g[:, 4])], 1) * (g[:, 2:3] / 2)
    cells = np.floor(np.concatenate([g[:, :2] - half, g[:, :2] + half], 1) / float(stride)).astype(np.int64)
    seen: set[tuple[int, ...]] = set()
    keep = []
    for i, c in enumerate(map(tuple, cells.tolist())):
        if c not in seen:
            seen.add(c)
            keep.append(i)
    return np.asarray(keep, np.int64)


def decode_params(ck: dict[str, Any], orientation_filter: bool) -> Any:
    """The decoder settings (:class:`gknet.decode.DecodeParams` of the checkpoint's preset) for
    checkpoint ``ck``: its class count, the orientation filter on or off."""
    from gknet.decode import PRESETS

    preset = str(ck.get("preset") or "ajd")
    return replace(PRESETS[preset], num_classes=int(ck["num_classes"]), orientation_filter=orientation_filter)


def predict(
    model: torch.nn.Module,
    ck: dict[str, Any],
    rgb: np.ndarray,
    depth: np.ndarray | None,
    *,
    top: int = 5,
    orientation_filter: bool = True,
    device: str | torch.device = "cpu",
) -> dict[str, Any]:
    """Distinct grasps for one image, best first: ``{"grasps": [[cx, cy, w, h, theta]...],
    "scores", "lm", "rm", "classes", "input_size", "height", "input_height", "letterbox_scale",
    "seconds"}``, every position and length in the image's pixels.

    ``h`` is :func:`input_height` divided by ``letterbox_scale`` (input pixels per image pixel),
    as ``w`` is mapped; ``height`` is the checkpoint's recorded value as it stands. Duplicates
    (one keypoint pair decoded under several classes) are removed by :func:`distinct_grasps`
    before the ``top`` best are taken.

    Without depth the blue channel is the fill value (the network was trained with depth: expect
    worse grasps; ``gknet predict`` says so)."""
    from gkdata.geometry import affine_grasps, invert_affine
    from gknet.decode import decode

    t0 = time.perf_counter()
    tf = _transform(ck)
    h, w = rgb.shape[:2]
    if depth is None:
        depth = np.full((h, w), np.nan, np.float32)
    m = tf.matrix((w, h), None)
    x = torch.from_numpy(tf.whiten(tf.rgd_input(rgb, depth, m)))[None].to(device)
    h_in = input_height(ck)
    params = decode_params(ck, orientation_filter)
    with torch.no_grad():
        out = model(x)
        d = decode({k: v.float() for k, v in out.items()}, params, h=h_in)
    valid = d.valid[0].cpu().numpy()
    lm_in = d.lm[0].cpu().numpy()[valid].astype(np.float64)
    rm_in = d.rm[0].cpu().numpy()[valid].astype(np.float64)
    g_in = d.grasps[0].cpu().numpy()[valid]
    keep = distinct_grasps(g_in, stride=params.stride)[: int(top)]
    inv = invert_affine(m)
    g = g_in[keep]
    grasps = affine_grasps(g, inv) if len(keep) else np.zeros((0, 5), np.float32)

    def back(p: np.ndarray) -> np.ndarray:
        return p[keep] @ inv[:, :2].T + inv[:, 2] if len(keep) else np.zeros((0, 2))

    return {
        "grasps": grasps.tolist(),
        "scores": d.scores[0].cpu().numpy()[valid][keep].tolist(),
        "lm": back(lm_in).tolist(),
        "rm": back(rm_in).tolist(),
        "classes": d.classes[0].cpu().numpy()[valid][keep].tolist(),
        "input_size": int(ck["input_size"]),
        "height": float(ck["height"]),
        "input_height": h_in,
        "letterbox_scale": float(m[0, 0]),
        "orientation_filter": orientation_filter,
        "seconds": round(time.perf_counter() - t0, 4),
    }


def device_name(device: torch.device) -> str:
    """A human name of the device: the GPU's name, or the CPU model and thread count."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    from gkdata.sysinfo import cpu_name

    return f"{cpu_name()} ({torch.get_num_threads()} threads)"


def time_inference(
    model: torch.nn.Module,
    ck: dict[str, Any],
    inputs: list[torch.Tensor],
    *,
    device: torch.device,
    warmup: int = 3,
    orientation_filter: bool = True,
) -> dict[str, Any]:
    """Batch-1 forward + decode time over ``inputs`` (each (3, S, S)), after ``warmup`` runs:
    median milliseconds of forward, decode and both, and frames per second."""
    from gknet.decode import decode

    params = decode_params(ck, orientation_filter)
    fwd, dec = [], []

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    with torch.no_grad():
        for i in range(warmup + len(inputs)):
            x = inputs[i % len(inputs)][None].to(device)
            sync()
            t0 = time.perf_counter()
            out = model(x)
            sync()
            t1 = time.perf_counter()
            decode(out, params, h=20.0)
            sync()
            t2 = time.perf_counter()
            if i >= warmup:
                fwd.append(t1 - t0)
                dec.append(t2 - t1)
    f, d_ = float(np.median(fwd)) * 1e3, float(np.median(dec)) * 1e3
    return {
        "device": device_name(device),
        "runs": len(fwd),
        "forward_ms": round(f, 3),
        "decode_ms": round(d_, 3),
        "total_ms": round(f + d_, 3),
        "fps": round(1e3 / (f + d_), 2),
        "decode_share": round(d_ / (f + d_), 4),
        "input_size": int(ck["input_size"]),
    }


@dataclass
class Prediction:
    """What :func:`predict_image` returns: ``doc`` (``schemas/prediction.schema.json``), the images
    it read, and with a camera the poses (camera frame, for drawing) and the setup."""

    doc: dict[str, Any]
    rgb: np.ndarray
    depth: np.ndarray | None
    camera_poses: GraspPoses | None = None
    setup: PoseSetup | None = None


def predict_image(
    checkpoint: str,
    image: str,
    *,
    depth_path: str | None = None,
    top: int = 5,
    orientation_filter: bool = True,
    device: str | torch.device = "cpu",
    camera_path: str | None = None,
    extrinsics_path: str | None = None,
    approach: str = "camera",
    depth_offset: float = 0.0,
    depth_scale: float | None = None,
) -> Prediction:
    """``gknet predict`` as one call: a checkpoint's grasps for an image file (:func:`predict`),
    and with ``camera_path`` (needs ``depth_path``) each grasp's 6-DoF pose
    (:func:`gknet.pick.pose.grasp_poses`; in the base frame with ``extrinsics_path``).

    Raises:
        CameraFileError: the camera or extrinsics file (a usage error, as the gripper file);
        CheckpointError, ValueError: the checkpoint, the image, the depth (naming the file).
    """
    from gkdata.camera.depth import read_depth
    from gknet.pick.pose import read_pose_setup

    if camera_path is not None and depth_path is None:
        raise ValueError("poses (a camera file) need the depth image (--depth)")
    setup = (
        read_pose_setup(camera_path, extrinsics_path, approach=approach, depth_offset=depth_offset)
        if camera_path
        else None
    )
    model, ck = load_model(checkpoint, device)
    rgb = read_image(image)
    dimg = read_depth(depth_path, rgb.shape[:2], scale=depth_scale) if depth_path else None
    depth = None if dimg is None else dimg.metres
    if setup is not None:
        setup.check_image(rgb.shape[:2], f"{image}")
    res = predict(model, ck, rgb, depth, top=top, orientation_filter=orientation_filter, device=device)
    doc: dict[str, Any] = {
        "format": PREDICTION_FORMAT,
        "format_version": PREDICTION_FORMAT_VERSION,
        "image": image,
        "depth": depth_path,
        "depth_scale": None if dimg is None else dimg.scale,
        "checkpoint": checkpoint,
        "image_size": [int(rgb.shape[1]), int(rgb.shape[0])],
        **res,
    }
    cam_poses = None
    if setup is not None and depth is not None:
        cam_poses, poses = setup.poses(np.asarray(res["grasps"], np.float32).reshape(-1, 5), depth)
        doc["poses"] = [poses.as_dict(i) for i in range(len(poses))]
        doc["pose_setup"] = setup.as_dict()
    return Prediction(doc, rgb, depth, cam_poses, setup)


def save_prediction_recording(path: str | os.PathLike[str], pred: Prediction) -> None:
    """The rerun recording of ``gknet predict --save`` (written to ``path``; the CLI writes a
    temporary sibling and renames it). Entities: ``predict/rgb``, ``predict/depth``,
    ``predict/grasps`` (labels ``rank: score``), ``predict/keypoints/{lm,rm}``; with a camera the
    3-D scene of :mod:`gknet.pick.scene3d` under ``predict/scene``, the gripper at the best grasp
    that has a pose."""
    import rerun as rr

    from gkdata.geometry import grasps_to_corners

    res = pred.doc
    rec = rr.RecordingStream("gknet-predict", recording_id=f"predict/{Path(path).name}")
    rec.save(str(path))
    rec.log("predict/rgb", rr.Image(pred.rgb, color_model="RGB"), static=True)
    if pred.depth is not None:
        rec.log("predict/depth", rr.DepthImage(np.nan_to_num(pred.depth, nan=0.0), meter=1.0), static=True)
    g = np.asarray(res["grasps"], np.float32).reshape(-1, 5)
    c = grasps_to_corners(g)
    rec.log(
        "predict/grasps",
        rr.LineStrips2D(
            np.concatenate([c, c[:, :1]], axis=1),
            labels=[f"{i + 1}: {s:.2f}" for i, s in enumerate(res["scores"])],
            colors=[(255, 220, 0)] * len(g),
        ),
        static=True,
    )
    for name, colour in (("lm", (255, 0, 0)), ("rm", (0, 0, 255))):
        rec.log(
            f"predict/keypoints/{name}",
            rr.Points2D(np.asarray(res[name]).reshape(-1, 2), colors=colour, radii=3.0),
            static=True,
        )
    if pred.setup is not None and pred.depth is not None and pred.camera_poses is not None:
        from gknet.pick.scene3d import log_scene_3d

        best = next((i for i in range(len(pred.camera_poses)) if pred.camera_poses.valid[i]), None)
        pose = None if best is None else pred.camera_poses.as_dict(best)
        log_scene_3d(rec, "predict", pred.setup.camera, pred.depth, pred.rgb, pose)
    rec.flush()
    rec.disconnect()
