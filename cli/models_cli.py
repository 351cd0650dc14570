"""``gknet import-official`` (a GKNet release checkpoint into ours) and ``gknet archs`` (the networks
--arch accepts)."""

from __future__ import annotations

import json
from functools import partial

import click

from .common import EXIT_IO, EXIT_USAGE, count, fail, guard_folder, guard_outputs
from .common import dumps as _dumps
from .tables import fits, format_table, output_width, wrap

_fail = partial(fail, "gknet")  # _fail(message, exit_code): the one error line, then exit


@click.command("import-official")
@click.argument("checkpoint", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option(
    "--arch",
    required=True,
    type=click.Choice(["dla34", "resnet18", "resnet50", "vgg16", "alexnet", "hg52", "hg104"]),
    help="The release network the file holds (its name: model_ARCH_DATASET.pth).",
)
@click.option(
    "--dataset",
    required=True,
    type=click.Choice(["ajd", "cornell"]),
    help="What it was trained on: ajd (36 classes, input 512) or cornell (18 classes, input 256).",
)
@click.option(
    "-o",
    "--out",
    "out",
    required=True,
    type=click.Path(dir_okay=False, path_type=str),
    help="The gknet checkpoint to write (for gknet eval / predict / pick).",
)
@click.option(
    "--depth-range",
    "depth_range",
    default=None,
    help="NEAR,FAR metres: scale depth linearly over this range into the depth channel instead of "
    "per image (min to max).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the report as one JSON object.")
def import_official_cmd(
    checkpoint: str, arch: str, dataset: str, out: str, depth_range: str | None, as_json: bool
) -> None:
    """Turn a checkpoint of the GKNet release (ivalab/GraspKpNet: model_{dla34,resnet18,resnet50,vgg16,
    alexnet,hg52,hg104}_{ajd,cornell}.pth) into a gknet checkpoint with the release's test-time input
    (size, letterbox, channel order, mean / std) and fixed grasp height. Every tensor must match the
    network exactly: anything missing, extra, of the wrong shape or of the wrong kind (sparse, complex,
    integer weights) is refused (exit 3) and nothing is written.
    """
    from gknet.models.release_import import import_release_checkpoint

    rng = None
    if depth_range is not None:
        try:
            rng = tuple(float(x) for x in depth_range.split(","))
            assert len(rng) == 2
        except (ValueError, AssertionError):
            _fail(f"--depth-range must be NEAR,FAR metres (value {depth_range!r})", EXIT_USAGE)
    guard_outputs("gknet", [("-o", out)], [("the release checkpoint", checkpoint)])
    guard_folder("gknet", "-o", out)
    try:
        rep = import_release_checkpoint(checkpoint, arch=arch, dataset=dataset, out=out, depth_range=rng)
    except (ValueError, OSError) as exc:
        _fail(str(exc), EXIT_IO)
    if as_json:
        click.echo(_dumps(rep))
        return
    dropped = f", {len(rep['dropped'])} never-used release tensors dropped" if rep["dropped"] else ""
    click.echo(
        f"{out}: {arch} ({dataset}, epoch {rep['epoch']}), {count(rep['tensors'], 'tensor')}{dropped}; "
        f"orientation channels mapped (release channel j -> class {'(j + 1) mod 36' if dataset == 'ajd' else '17 - j'}); "
        f"input {rep['input_size']} px, channels {rep['preprocess']['channels']}, height {rep['height']} px"
    )


@click.command("archs")
@click.option("--json", "as_json", is_flag=True, help="Print the table as a JSON list of objects.")
def archs_cmd(as_json: bool) -> None:
    """List the networks --arch accepts, with their parameter counts.

    Per network: the whole network for AJD (36 classes) and Cornell (18), and the backbone as the
    paper's backbone table counts it (the ImageNet classifier network: 15.74M for DLA-34), beside
    the paper's figure where it gives one. Takes a few seconds: every network is built.
    """
    from gknet.models import arch_table

    rows = arch_table()
    if as_json:
        click.echo(json.dumps(rows, indent=1))
        return
    for line in arch_lines(rows, output_width()):
        click.echo(line)


def arch_lines(rows: list[dict], width: int) -> list[str]:
    """``gknet archs``' text: a table of the counts (every number whole), then each network's
    description wrapped to ``width``; one ``name: value`` line per count when the table is wider."""
    headers = ["arch", "release", "total AJD", "total Cornell", "backbone", "paper"]
    cells = [
        [
            r["arch"],
            "yes" if r["release"] else "no",
            f"{r['total_ajd']:,}",
            f"{r['total_cornell']:,}",
            f"{r['backbone']:,}",
            f"{r['paper_backbone'] / 1e6:.2f}M" if r["paper_backbone"] else "-",
        ]
        for r in rows
    ]
    table = format_table(headers, cells, align="llrrrr")
    if not fits(table, width):
        table = [f"{row[0]}: " + ", ".join(f"{h} {c}" for h, c in zip(headers[1:], row[1:])) for row in cells]
        table = [ln for t in table for ln in wrap(t, width)]
    name_w = max(len(r["arch"]) for r in rows) + 2
    described = []
    for r in rows:
        text = wrap(r["arch"].ljust(name_w) + r["description"], width, hanging=name_w)
        described.extend(text)
    return [*table, "", *described]


COMMANDS = [import_official_cmd, archs_cmd]
