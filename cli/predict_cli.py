"""``gknet predict``: a checkpoint's grasps for one image, and with ``--camera`` their 6-DoF poses.

Parses the options, calls :func:`gknet.predict.predict_image`, writes the recording
(:func:`gknet.predict.save_prediction_recording`) and prints. Registered on the ``gknet`` group
from :data:`COMMANDS`.
"""

from __future__ import annotations

import math
from typing import Any

import click

from .common import (
    EXIT_IO,
    EXIT_USAGE,
    count,
    fail,
    guard_folder,
    guard_outputs,
    pose_options,
    write_recording,
)
from .common import dumps as _dumps

__all__ = ["predict_cmd", "COMMANDS"]


@click.command("predict", context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.option(
    "--checkpoint",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Checkpoint to run.",
)
@click.argument("image", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option(
    "--depth",
    "depth_path",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Depth of the image: float TIFF / .npy in metres, 16-bit PNG / integer .npy in mm (see --depth-scale). "
    "Without it the "
    "depth channel is blank and the network (trained on RG-D) does worse. At most 256 MB.",
)
@click.option(
    "--top",
    default=5,
    show_default=True,
    type=click.IntRange(1, 100),
    help="Distinct grasps to report, best first (a grasp whose lm and rm keypoints fall in the same 4 px "
    "heatmap cells as a better one's is the same grasp, left out).",
)
@click.option("--no-orientation-filter", is_flag=True, help="Switch the orientation filter off.")
@click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda.")
@pose_options
@click.option(
    "--save",
    "save",
    default=None,
    type=click.Path(dir_okay=False, path_type=str),
    help="Also write a rerun recording (.rrd) of the image with the predicted grasps and keypoints; with --camera "
    "also the scene as a 3-D point cloud with the gripper at the best grasp's pose.",
)
@click.option(
    "--json", "as_json", is_flag=True, help="Print the grasps as JSON (schemas/prediction.schema.json)."
)
def predict_cmd(
    checkpoint: str,
    image: str,
    depth_path: str | None,
    top: int,
    no_orientation_filter: bool,
    device: str,
    camera_path: str | None,
    extrinsics_path: str | None,
    approach: str,
    depth_offset: float,
    depth_scale: float | None,
    save: str | None,
    as_json: bool,
) -> None:
    """Grasps for IMAGE from a checkpoint, in the image's pixels: (cx, cy, w, h, theta), score, and
    the left / right keypoints behind each. The network predicts no jaw size: h is the checkpoint's
    fixed one (the training split's mean h in network-input pixels) scaled to the image as w is.
    Distinct: of grasps whose left and right keypoints fall in the same heatmap cells (4 x 4 input
    pixels; one pair decoded under several orientation classes) only the best-scored is listed. With
    --camera and --depth also each grasp's pose (position, rotation, quaternion (x, y, z, w),
    opening and jaw in metres; frames as in the README's "3-D grasp poses")."""
    from gkdata.camera import CameraFileError, DepthScaleError
    from gknet.checkpoint import CheckpointError
    from gknet.device import DeviceError, resolve_device
    from gknet.predict import predict_image

    if camera_path is None and extrinsics_path is not None:
        fail("gknet", "--extrinsics needs --camera", EXIT_USAGE)
    if camera_path is not None and depth_path is None:
        fail("gknet", "--camera needs --depth (poses are measured on the depth image)", EXIT_USAGE)
    guard_outputs(
        "gknet",
        [("--save", save)],
        [
            ("the checkpoint", checkpoint),
            ("the image", image),
            ("the depth", depth_path),
            ("the camera file", camera_path),
            ("the extrinsics file", extrinsics_path),
        ],
    )
    guard_folder("gknet", "--save", save)
    try:
        dev = resolve_device(device)
    except DeviceError as exc:
        fail("gknet", str(exc), EXIT_USAGE)
    if depth_path is None:
        click.echo(
            "gknet: warning: no --depth; the depth channel is blank (the network was trained on RG-D)",
            err=True,
        )
    try:
        pred = predict_image(
            checkpoint,
            image,
            depth_path=depth_path,
            top=top,
            orientation_filter=not no_orientation_filter,
            device=dev,
            camera_path=camera_path,
            extrinsics_path=extrinsics_path,
            approach=approach,
            depth_offset=depth_offset,
            depth_scale=depth_scale,
        )
    except (CameraFileError, DepthScaleError) as exc:
        fail("gknet", str(exc), EXIT_USAGE)
    except (CheckpointError, ValueError) as exc:
        fail("gknet", str(exc), EXIT_IO)
    doc = pred.doc
    if save:
        _save(save, pred)
        doc["recording"] = save
    if as_json:
        click.echo(_dumps(doc, indent=2))
        return
    _print(doc, image)
    if save:
        click.echo(f"wrote {save} (open it with: rerun {save})")


def _save(save: str, pred: Any) -> None:
    from gknet.predict import save_prediction_recording

    write_recording("gknet", save, save_prediction_recording, pred)


def _print(doc: dict[str, Any], image: str) -> None:
    """The grasps as a table that reads at 80 columns (--json has every value in full)."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    poses = doc.get("poses")
    con = Console()
    con.print(
        f"{image}: {count(len(doc['grasps']), 'grasp')} ({doc['seconds'] * 1e3:.0f} ms)", highlight=False
    )
    t = Table(box=box.SIMPLE_HEAD, padding=(0, 1), collapse_padding=True, show_edge=False, pad_edge=False)
    cols = ["#", "cx", "cy", "w", "h", "deg", "score"]
    if poses is not None:
        cols += [f"x, y, z (m, {doc['pose_setup']['extrinsics'] and 'base' or 'camera'})", "open mm"]
    for c in cols:
        t.add_column(c, justify="right", overflow="fold")
    for i, (g, sc) in enumerate(zip(doc["grasps"], doc["scores"])):
        row = [
            str(i + 1),
            f"{g[0]:.1f}",
            f"{g[1]:.1f}",
            f"{g[2]:.1f}",
            f"{g[3]:.1f}",
            f"{math.degrees(g[4]):.1f}",
            f"{sc:.3f}",
        ]
        if poses is not None:
            p = poses[i]
            row += (
                ["-", "-"]
                if p is None
                else [", ".join(f"{v:.3f}" for v in p["position"]), f"{1e3 * p['opening_m']:.1f}"]
            )
        t.add_row(*row)
    con.print(t)
    con.print("(cx, cy, w, h: image pixels; deg: theta in degrees, clockwise on screen)", highlight=False)


COMMANDS = [predict_cmd]
