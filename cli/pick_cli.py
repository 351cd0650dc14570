"""``gknet pick``: choose the grasp to execute in clutter (GKNet candidates + the bin-picking score).

Parses the options, calls :func:`gknet.pick.choose.choose_grasp`, writes the recording
(:func:`gknet.pick.recording.save_pick_recording`) and prints. The command is a click command object,
registered on the ``gknet`` group by ``cli.add_command`` for each of :data:`COMMANDS`::

    gknet pick --candidates c.json --depth d.npy --json

Exit codes as ``gknet``: 0 success (also when no candidate is valid: ``chosen`` is then null);
2 usage error (options, the --gripper file, an output over an input); 3 an input could not be used
(checkpoint, image, depth, candidates file, no valid depth for the support plane).
"""

from __future__ import annotations

import math
import textwrap
from functools import partial
from typing import Any

import click

from gknet.pick.gripper import GRIPPER_KEYS

from .common import count, device_or_exit, fail, guard_folder, guard_outputs, pose_options, write_recording
from .common import dumps as _dumps

EXIT_OK, EXIT_USAGE, EXIT_IO = 0, 2, 3

__all__ = ["pick", "COMMANDS"]


_fail = partial(fail, "gknet")  # _fail(message, exit_code): the one error line, then exit
_torch_device = partial(device_or_exit, "gknet")


def _weights(text: str) -> ScoreWeights:  # noqa: F821
    from gknet.pick.scoring import ScoreWeights

    parts = [s.strip() for s in text.split(",")]
    try:
        vals = [float(s) for s in parts]
        if len(vals) != 3:
            raise ValueError
        return ScoreWeights(*vals)
    except ValueError:
        _fail(
            f"--weights must be three numbers >= 0, collision,occupancy,height (value {text!r})", EXIT_USAGE
        )


_HELP = (
    """Choose the grasp to execute in clutter: score candidate grasps on a top-down depth image with the
bin-picking score of the GKNet paper, rank them and show the chosen one.

\b
Scores, each in [0, 1]:
  s_c collision: share of the two finger rectangles' pixels deeper than the
                 grasp centre (free below the fingertips)
  s_o occupancy: share of the pixels between the fingers above the support
                 surface
  s_h height:    |d(centre) - d_support(centre)| / d_support(centre), higher
                 for objects standing higher
  s_g = s_c + s_o + s_h (weighted by --weights); the chosen grasp is the
  valid one with the largest s_g.

The fingers sit beyond the opening: from lm (rm) outward along the opening axis by the finger width,
across the jaw axis by the finger depth. Rejected candidates (reason shown): not_finite,
outside_image, no_depth_at_centre, no_support_at_centre, opening_exceeds_gripper.

Candidates: --checkpoint runs GKNet on --rgb and --depth and scores its --top best distinct grasps
(as gknet predict: of grasps whose lm and rm fall in the same 4 px heatmap cells, the best-scored);
--candidates FILE.json takes grasps from any detector instead (schemas/candidates.schema.json), as
one of:

\b
  [[cx, cy, w, h, theta], ...]   pixels, radians, best first
  {"grasps": [[...], ...], "scores": [s, ...]}
                                 optional scores (higher better) order them

`gknet predict --json` output is accepted as it is (other keys are ignored).

--gripper FILE.yaml: YAML, 'key: number' for these keys (default in brackets); at most 1 MB:

\b
"""
    + "\n".join(
        "\n".join(
            textwrap.wrap(
                f"{k:<16} {m} ({d})",
                74,
                initial_indent="  ",
                subsequent_indent=" " * 19,
                break_long_words=False,
            )
        )
        for k, (m, d) in GRIPPER_KEYS.items()
    )
    + """

Give all lengths in _px, or all in _m with fx (with --camera, fx defaults to the camera's). Without
--gripper: 10 px fingers of the grasp's h, 200 px maximum opening.

--camera FILE (a ROS camera_info YAML, or JSON / YAML {fx, fy, cx, cy[, dist]}) adds each valid
candidate's and the chosen grasp's 6-DoF pose to --json ("pose": frame, position, rotation,
quaternion (x, y, z, w), opening_m, jaw_m), in the robot base frame with --extrinsics
(T_base_camera). The pose's position is the top surface between the fingers (plus --depth-offset
along the approach); its z axis the approach (--approach), x the closing axis from lm to rm.

Exit codes: 0 success (chosen is null when no candidate is valid); 2 usage error (options, the
gripper file, the camera / extrinsics files, a depth implausible in its units); 3 an input could
not be used (checkpoint, image, depth, candidates file, no valid depth for the support plane).
"""
)


@click.command(
    "pick", help=_HELP, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100}
)
@click.option(
    "--checkpoint",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="GKNet checkpoint that proposes the candidates (needs --rgb). Either this or --candidates.",
)
@click.option(
    "--candidates",
    "candidates_path",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="JSON file of candidate grasps from any detector, instead of --checkpoint (at most 64 MB).",
)
@click.option(
    "--rgb",
    "rgb_path",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Colour image (needed with --checkpoint; with --candidates only shown in the recording).",
)
@click.option(
    "--depth",
    "depth_path",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Top-down depth of the scene: float TIFF / .npy in metres, 16-bit PNG / integer .npy in mm (see "
    "--depth-scale); non-positive "
    "values are invalid; at most 256 MB. Required.",
)
@click.option(
    "--table-depth",
    default=None,
    type=click.FloatRange(min=0, min_open=True),
    help="Depth of the support surface (table, bin floor) in metres. Default: a plane fitted robustly (RANSAC) "
    "to the depth image.",
)
@click.option(
    "--support-model",
    default="inverse_depth",
    show_default=True,
    type=click.Choice(["inverse_depth", "depth"]),
    help="Form of the fitted support plane: inverse_depth (1/d affine in the pixel: exact for a table seen by a "
    "pinhole camera, tilted or not) or depth (d affine in the pixel: exact only for a table facing the camera; "
    "off by up to 2.3 mm under Jacquard's tilted camera).",
)
@click.option(
    "--gripper",
    "gripper_path",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Gripper model, a YAML file of the keys above (at most 1 MB). Default: 10 px fingers, grasp's h, 200 px opening.",
)
@click.option("--weights", default="1,1,1", show_default=True, help="Weights of s_c, s_o, s_h in s_g.")
@pose_options
@click.option(
    "--top",
    default=100,
    show_default=True,
    type=click.IntRange(1, 10000),
    help="Candidates scored: the network's best --top, or the file's first --top (by score when it has scores).",
)
@click.option(
    "--device",
    default="auto",
    show_default=True,
    help="auto (CUDA when available), cpu or cuda (--checkpoint).",
)
@click.option(
    "--show",
    "show_rows",
    default=20,
    show_default=True,
    type=click.IntRange(0, 10000),
    help="Rows of the ranked list printed (0 = all); --json always has all.",
)
@click.option(
    "--save",
    default=None,
    type=click.Path(dir_okay=False, path_type=str),
    help="Also write a rerun recording (.rrd): rgb, depth, support, candidates, the chosen grasp with its finger "
    "rectangles and free / colliding pixels, and per-candidate score maps.",
)
@click.option(
    "--json", "as_json", is_flag=True, help="Print the result as one JSON object (schemas/pick.schema.json)."
)
def pick(
    checkpoint: str | None,
    candidates_path: str | None,
    rgb_path: str | None,
    depth_path: str,
    table_depth: float | None,
    support_model: str,
    gripper_path: str | None,
    weights: str,
    camera_path: str | None,
    extrinsics_path: str | None,
    approach: str,
    depth_offset: float,
    depth_scale: float | None,
    top: int,
    device: str,
    show_rows: int,
    save: str | None,
    as_json: bool,
) -> None:
    if (checkpoint is None) == (candidates_path is None):
        _fail("give either --checkpoint CKPT or --candidates FILE.json", EXIT_USAGE)
    if checkpoint is not None and rgb_path is None:
        _fail("--checkpoint needs --rgb (the network's input)", EXIT_USAGE)
    if camera_path is None and extrinsics_path is not None:
        _fail("--extrinsics needs --camera", EXIT_USAGE)
    w8 = _weights(weights)
    guard_outputs(
        "gknet",
        [("--save", save)],
        [
            ("the checkpoint", checkpoint),
            ("the rgb image", rgb_path),
            ("the depth", depth_path),
            ("the candidates file", candidates_path),
            ("the gripper file", gripper_path),
            ("the camera file", camera_path),
            ("the extrinsics file", extrinsics_path),
        ],
    )
    guard_folder("gknet", "--save", save)
    from gkdata.camera import CameraFileError, DepthScaleError
    from gknet.pick.choose import PickInputError, choose_grasp
    from gknet.pick.gripper import GripperFileError

    try:
        result = choose_grasp(
            depth_path=depth_path,
            checkpoint=checkpoint,
            candidates_path=candidates_path,
            rgb_path=rgb_path,
            table_depth=table_depth,
            support_model=support_model,
            gripper_path=gripper_path,
            weights=w8,
            top=top,
            device=_torch_device(device) if checkpoint is not None else "cpu",
            camera_path=camera_path,
            extrinsics_path=extrinsics_path,
            approach=approach,
            depth_offset=depth_offset,
            depth_scale=depth_scale,
        )
    except (GripperFileError, CameraFileError, DepthScaleError) as exc:
        _fail(str(exc), EXIT_USAGE)
    except PickInputError as exc:
        _fail(str(exc), EXIT_IO)
    doc = result.doc
    if save:
        _save(save, result)
        doc["recording"] = save
    if as_json:
        click.echo(_dumps(doc, indent=2))
        return
    _print(doc, show_rows)
    if save:
        click.echo(f"wrote {save} (open it with: rerun {save})")


def _save(save: str, result: Any) -> None:
    from gknet.pick.recording import save_pick_recording

    write_recording("gknet", save, save_pick_recording, result)


def _print(doc: dict[str, Any], show_rows: int) -> None:
    """The ranked list in two tables that read at 80 columns (valid candidates with their scores;
    rejected ones with the reason), the support and the chosen grasp; --json has every value."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    def f(x: float | None, fmt: str = ".3f") -> str:
        return "-" if x is None else format(x, fmt)

    rows = doc["candidates"] if show_rows == 0 else doc["candidates"][:show_rows]
    con = Console()
    con.print(
        f"{doc['depth']}: {count(len(doc['candidates']), 'candidate')}, {doc['valid']} valid"
        + (f" (showing {len(rows)})" if len(rows) < len(doc["candidates"]) else ""),
        highlight=False,
    )

    def table(cols: list[str]) -> Any:
        t = Table(box=box.SIMPLE_HEAD, padding=(0, 1), collapse_padding=True, show_edge=False, pad_edge=False)
        for c in cols:
            t.add_column(c, justify="left" if c == "rejected because" else "right", overflow="fold")
        return t

    where = ["rank", "#", "cx", "cy", "w", "deg", "net"]

    def place(r: dict[str, Any]) -> list[str]:
        g = r["grasp"]
        return [
            str(r["rank"]),
            str(r["index"]),
            f"{g[0]:.1f}",
            f"{g[1]:.1f}",
            f"{g[2]:.1f}",
            f"{math.degrees(g[4]):.1f}",
            f(r["network_score"]),
        ]

    valid = [r for r in rows if r["valid"]]
    rejected = [r for r in rows if not r["valid"]]
    if valid:
        t = table(where + ["s_c", "s_o", "s_h", "s_g"])
        for r in valid:
            t.add_row(*place(r), f(r["s_c"]), f(r["s_o"]), f(r["s_h"]), f(r["s_g"]))
        con.print(t)
    if rejected:
        t = table(where + ["rejected because"])
        for r in rejected:
            t.add_row(*place(r), r["reason"] or "")
        con.print(t)
    con.print("(cx, cy, w: pixels; deg: theta in degrees; net: the network's score)", highlight=False)
    s = doc["support"]
    sup = (
        f"table at {s['depth']:.4f} m"
        if s["kind"] == "table"
        else (
            f"plane 1/d = {s['a']:.3g} x + {s['b']:.3g} y + {s['c']:.4f} /m"
            if s["model"] == "inverse_depth"
            else f"plane d = {s['a']:.3g} x + {s['b']:.3g} y + {s['c']:.4f} m"
        )
        + f" ({100 * s['inlier_share']:.0f} % inliers)"
    )
    con.print(f"support: {sup}", highlight=False)
    c = doc["chosen"]
    if c is None:
        click.echo("gknet: warning: no valid candidate; nothing chosen", err=True)
    else:
        g = c["grasp"]
        con.print(
            f"chosen: #{c['index']} at ({g[0]:.1f}, {g[1]:.1f}), w {g[2]:.1f} px, theta {math.degrees(g[4]):.1f} deg: "
            f"s_g {c['s_g']:.3f} = s_c {c['s_c']:.3f} + s_o {c['s_o']:.3f} + s_h {c['s_h']:.3f}",
            highlight=False,
        )


COMMANDS = [pick]
