"""``gknet export``: a checkpoint's network and grasp decoder as one file that runs with torch alone.

Parses the options, calls :func:`gknet.deploy.export_model` and prints. Registered on the ``gknet``
group from :data:`COMMANDS`.
"""

from __future__ import annotations

import click

from .common import EXIT_IO, EXIT_USAGE, fail, guard_folder, guard_outputs
from .common import dumps as _dumps

__all__ = ["export_cmd", "COMMANDS"]


@click.command("export", context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 110})
@click.option(
    "--checkpoint",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="The gknet checkpoint to export (gknet train's best.pt, gknet import-official's output).",
)
@click.option(
    "-o",
    "--out",
    "out",
    required=True,
    type=click.Path(dir_okay=False, path_type=str),
    help="The model file to write (replaced atomically).",
)
@click.option(
    "--input-size",
    default=None,
    type=click.IntRange(32, 4096),
    help="Side of the square network input in pixels, a multiple of 32. Default: the checkpoint's.",
)
@click.option(
    "--format",
    "method",
    default="torchscript",
    show_default=True,
    type=click.Choice(["torchscript", "export"]),
    help="torchscript: load with torch.jit.load (also from C++ libtorch); export: a torch.export file (-o must "
    "end in .pt2), load with torch.export.load(path).module().",
)
@click.option("--json", "as_json", is_flag=True, help="Print the report (with the stored metadata) as JSON.")
def export_cmd(checkpoint: str, out: str, input_size: int | None, method: str, as_json: bool) -> None:
    """Write CHECKPOINT's network and grasp decoder as one file that maps a normalised (B, 3, S, S)
    input to (grasps (B, 100, 5) in input pixels, scores (B, 100)), best first, NaN rows where
    there is no grasp: the same as gknet predict before its grasps are mapped back to the image.
    The preprocessing (input size, channel order, mean / std, depth scaling, letterbox, grasp
    height) is stored in the file as gknet.json. Before writing, the file is checked against the
    in-package model. Exit codes: 0 written; 2 usage error; 3 the checkpoint cannot be used or
    the file not written.
    """
    from gknet.checkpoint import CheckpointError
    from gknet.deploy import export_model

    if input_size is not None and input_size % 32:
        fail("gknet", f"--input-size must be a multiple of 32 (value {input_size})", EXIT_USAGE)
    if method == "export" and not out.endswith(".pt2"):
        fail("gknet", f"-o {out}: with --format export the file name must end in .pt2", EXIT_USAGE)
    guard_outputs("gknet", [("-o", out)], [("the checkpoint", checkpoint)])
    guard_folder("gknet", "-o", out)
    try:
        rep = export_model(checkpoint, out, input_size=input_size, method=method)
    except (CheckpointError, ValueError, RuntimeError, OSError) as exc:
        fail("gknet", str(exc), EXIT_IO)
    if as_json:
        click.echo(_dumps(rep, indent=2))
        return
    m = rep["metadata"]
    click.echo(
        f"wrote {out}: {m['arch']['arch']} + decoder ({method}), input {rep['input_size']} px, "
        f"{rep['bytes'] / 2**20:.1f} MB, in {rep['seconds']:.1f} s; matches the in-package model "
        f"(max |diff| {rep['max_abs_diff']:.2g})"
    )


COMMANDS = [export_cmd]
