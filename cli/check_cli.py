"""``gkdata check-grasps``: geometric checks of single grasps, stored in the store."""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Any

import click

from gkdata.grasp_checks import RULE_NAMES, RULES, CheckSettings

from .common import (
    EXIT_CHECK,
    EXIT_IO,
    count,
    fail,
    open_store_or_exit,
    print_json,
    print_rows,
    with_progress,
)
from .tables import fits, format_table, output_width, wrap

_fail = partial(fail, "gkdata")

#: short column headings of the per-image table
_SHORT = {
    "off_object": "off",
    "jaw_on_object": "jaw",
    "cannot_close": "close",
    "degenerate": "degen",
    "near_duplicate": "dup",
}
#: rows of the per-image table shown on the terminal (all of them are in --json)
IMAGES_SHOWN = 20


def _rules_help() -> str:
    d = CheckSettings()
    lines = [f"{r.name}: score = {r.score}; flagged when {r.flags}: {r.reason}." for r in RULES.values()]
    lines.append(
        f"Object: Jacquard's mask; Cornell: more than {d.object_height * 1000:.0f} mm nearer the camera than "
        f"the table surface fitted in the depth, or a colour more than {d.colour_distance:.0f} (CIE Lab) from "
        "the table's (flat objects such as glasses and cables are invisible in the depth)."
    )
    return "\n\n".join(lines)


def _print(doc: dict[str, Any], store: str) -> None:
    from rich import box
    from rich.console import Console
    from rich.table import Table

    con = Console()
    t = Table(title=f"check-grasps {store}: rules", box=box.SIMPLE_HEAD, title_justify="left", padding=(0, 1))
    for col, just in (
        ("rule", "left"),
        ("checked", "right"),
        ("flagged", "right"),
        ("%", "right"),
        ("flagged when", "left"),
    ):
        t.add_column(col, justify=just, overflow="fold")  # type: ignore[arg-type]
    for r in doc["rules"]:
        share = 100 * r["flagged"] / r["checked"] if r["checked"] else 0.0
        t.add_row(r["name"], str(r["checked"]), str(r["flagged"]), f"{share:.1f}", r["flags"])
    con.print(t)
    hit = [im for im in doc["images"] if im["findings"]]
    names = [r["name"] for r in doc["rules"]]
    click.echo(f"images with findings: {len(hit)} of {len(doc['images'])}")
    for line in image_lines(hit[:IMAGES_SHOWN], names, output_width()):
        click.echo(line)
    tot = doc["totals"]
    rows = [
        ("grasps flagged", f"{tot['flagged_grasps']} of {tot['grasps']} (by any rule)"),
        (
            "speed",
            f"{count(tot['images'], 'image')} in {tot['seconds']:.2f} s ({tot['images_per_second'] or 0:.0f} images/s)",
        ),
        ("stored", "/derived/grasp_ids and /derived/grasp_check_<rule> in the store"),
    ]
    if len(hit) > IMAGES_SHOWN:
        rows.insert(
            0, ("not shown", f"{len(hit) - IMAGES_SHOWN} more images with findings (--json lists all)")
        )
    print_rows("", rows)


def image_lines(images: list[dict[str, Any]], names: list[str], width: int) -> list[str]:
    """The per-image table (key, object, grasps, flagged per rule), every key whole: side by side
    when it fits ``width``, else numbered rows with the keys listed whole below the table."""
    heads = [_SHORT[n] for n in names]
    counts = [[im["object"], str(im["grasps"]), *(str(im["flagged"][n]) for n in names)] for im in images]
    table = format_table(["image", "object", "grasps", *heads], [[im["key"], *c] for im, c in zip(images, counts)],
                         align="ll" + "r" * (len(heads) + 1), indent=1)  # fmt: skip
    if fits(table, width) or not images:
        return table
    table = format_table(["#", "object", "grasps", *heads], [[str(i), *c] for i, c in enumerate(counts, 1)],
                         align="rl" + "r" * (len(heads) + 1), indent=1)  # fmt: skip
    keys = [
        ln
        for i, im in enumerate(images, 1)
        for ln in wrap(f"{i:>3}  {im['key']}", width, indent=1, hanging=5)
    ]
    return [*table, "", " image keys (#: key):", *keys]


@click.command("check-grasps", help=None)
@click.argument("store", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option(
    "--rule",
    "rules",
    multiple=True,
    type=click.Choice(RULE_NAMES),
    help="Run only this rule (repeatable). Default: all five. The other rules' stored findings are kept.",
)
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="Print everything (rules, images, every flagged grasp) as one JSON object.",
)
@click.option("--strict", is_flag=True, help="Exit 1 when any grasp is flagged (after storing the findings).")
@click.option(
    "--save-rrd",
    "rrd",
    default=None,
    type=click.Path(dir_okay=False, path_type=str),
    help="Also write a rerun recording of the images with findings, flagged grasps coloured by rule.",
)
def check_grasps_command(
    store: str, rules: tuple[str, ...], as_json: bool, strict: bool, rrd: str | None
) -> None:
    from gkdata.curation.grasp_checks_store import check_store, checks_json, write_grasp_checks
    from gkdata.store import StoreError

    s = open_store_or_exit("gkdata", store)
    settings = CheckSettings()
    try:
        checks = with_progress(
            lambda cb: check_store(s, settings, rules or RULE_NAMES, progress=lambda d, n: cb("check", d, n)),
            quiet=as_json,
        )
        if rrd is not None:
            from gkdata.curation.grasp_checks_view import write_findings_recording

            from .common import write_recording

            name = Path(store).stem
            write_recording(
                "gkdata", rrd, lambda tmp: write_findings_recording(tmp, s, checks, store_name=name)
            )
    except (StoreError, KeyError) as exc:
        _fail(str(exc).strip("'\""), EXIT_IO)
    finally:
        s.close()
    try:
        write_grasp_checks(store, checks)
    except (OSError, StoreError) as exc:
        _fail(f"{store}: could not store the findings: {exc}", EXIT_IO)
    doc = checks_json(checks)
    if as_json:
        print_json(doc)
    else:
        _print(doc, store)
    if strict and doc["totals"]["flagged_grasps"]:
        raise SystemExit(EXIT_CHECK)


check_grasps_command.help = (
    "Check every grasp of STORE against geometric rules; store the findings in it.\n\n"
    "Each grasp gets, per rule, a score and a flag, from its own image. The findings are stored "
    "crash-safely in the store (one atomic rewrite: /derived/grasp_check_<rule>, per grasp score "
    "and flag, the thresholds and rule version as attributes; /derived/grasp_ids, each grasp's "
    "content id). The rules:\n\n"
    + _rules_help()
    + "\n\nExit codes: 0 done (findings are not errors unless --strict); 1 --strict and a grasp "
    "was flagged; 2 usage error; 3 the store could not be read or rewritten."
)

COMMANDS = (check_grasps_command,)
