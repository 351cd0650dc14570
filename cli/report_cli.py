"""``gknet report``: our results beside the paper's tables (:func:`gknet.report.build_report`)."""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Any

import click

from .common import EXIT_IO, count, fail, print_json

_fail = partial(fail, "gknet")  # _fail(message, exit_code): the one error line, then exit

_HEADINGS = {
    "top1": "top-1 %",
    "top1_no_filter": "top-1 % without orientation filter",
    "top5": "top-5 %",
    "top1_image": "image split %",
    "top1_object": "object split %",
    "fps": "fps",
}


def _num(v: float | None, spread: float | None = None, signed: bool = False) -> str:
    if v is None:
        return "-"
    text = f"{v:+.2f}" if signed else f"{v:.2f}"
    return text + (f" ± {spread:.2f}" if spread is not None else "")


def _table_lines(t: dict[str, Any], width: int) -> list[str]:
    """A paper table with ours beside it, at most ``width`` wide: every column side by side when
    that fits, else one block per column of the paper (approach, ours, paper, difference)."""
    from .tables import fits, format_table, wrap

    title = wrap(f"{t['table']}: {t['source']}", width)
    cols = t["columns"]

    def cells(row: dict[str, Any], c: str) -> list[str]:
        x = row["cells"][c]
        return [_num(x["ours"], x["spread"]), _num(x["paper"]), _num(x["difference"], signed=True)]

    wide = format_table(
        ["approach", *(h for _ in cols for h in ("ours", "paper", "diff"))],
        [[r["approach"], *(v for c in cols for v in cells(r, c))] for r in t["rows"]],
        groups=[("", 1), *((_HEADINGS.get(c, c), 3) for c in cols)],
    )
    if fits(wide, width):
        body = wide
    else:
        body = []
        for c in cols:
            body += format_table(
                [_HEADINGS.get(c, c), "ours", "paper", "diff"],
                [[r["approach"], *cells(r, c)] for r in t["rows"]],
            )
            body.append("")
        body = body[:-1]
    devices = sorted({r["device"] for r in t["rows"] if r["device"]})
    tail = wrap(f"our fps measured on: {'; '.join(devices)}", width) if devices else []
    return [*title, *body, *tail, ""]


def _your_run_lines(u: dict[str, Any], width: int) -> list[str]:
    """One of our results that no row of the paper's tables shown fits, stacked: where it comes
    from, what it is, its numbers, and why it is not beside a paper row."""
    from .tables import wrap

    m, sd = u["metrics"], u.get("spread") or {}

    def pct(k: str) -> str:
        return "-" if m.get(k) is None else _num(m[k], sd.get(k)) + " %"

    fps = "-" if m.get("fps") is None else _num(m["fps"], sd.get("fps"))
    where = f" on {u['device']}" if u.get("device") and m.get("fps") is not None else ""
    images = f", {count(u['samples'], 'image')}" if u.get("samples") is not None else ""
    folds = f" (mean ± std over {u['folds']} folds)" if u.get("kind") == "cv" else ""
    lines = wrap(u["path"], width, indent=2)
    lines += wrap(f"{u['arch']} on {u['dataset']}, {u['split_mode']}-wise split{folds}", width, indent=4)
    source = Path(u["source"])
    shown = source.name if source.parent == Path(u["path"]) else str(source)  # the folder is the line above
    lines += wrap(f"evaluated on: {u['split']}{images} ({shown})", width, indent=4)
    lines += wrap(
        f"top-1 {pct('top1')}, without the orientation filter {pct('top1_no_filter')}, "
        f"any-of-top-5 {pct('top5')}, fps {fps}{where}",
        width,
        indent=4,
    )
    lines += wrap(f"not beside the paper: {u['reason']}", width, indent=4)
    return lines


def report_lines(rep: dict[str, Any], width: int) -> list[str]:
    """The report as text lines of at most ``width`` characters (a word longer than a line, e.g. a
    long path, stays whole): the paper's tables with ours, then our results that fit no row."""
    from .tables import wrap

    out: list[str] = []
    for t in rep["tables"]:
        out += _table_lines(t, width)
    if rep["unplaced"]:
        out += wrap("your runs (no row of the paper's tables shown fits them):", width)
        for u in rep["unplaced"]:
            out += _your_run_lines(u, width)
        out.append("")
    out += wrap(f"paper speeds: {rep['paper_fps_device']}", width)
    return out


@click.command("report")
@click.argument("dirs", nargs=-1, required=True, type=click.Path(exists=True, path_type=str))
@click.option(
    "--table",
    "table",
    default=None,
    type=click.Choice(["backbone-cornell", "backbone-ajd", "cornell", "ajd"]),
    help="Show this table of the paper only: backbone-cornell (Table bbnets), backbone-ajd (bbajd), cornell "
    "(eotcd: image- and object-wise), ajd (eotjd).  [default: every table one of DIRS fills]",
)
@click.option("--json", "as_json", is_flag=True, help="Print the report as one JSON object.")
def report_cmd(dirs: tuple[str, ...], table: str | None, as_json: bool) -> None:
    """Our results in the layout of the paper's tables, with the paper's numbers and the difference.

    DIRS: training runs (gknet train --out RUN, evaluated with gknet eval --checkpoint RUN/best.pt,
    which writes RUN/eval-SPLIT.json; every one is read, its split named), one such eval-*.json,
    and cross-validations (gknet cv --out DIR: DIR/cv.json, shown as mean ± standard deviation over
    the folds). A run's network, dataset (18 classes: Cornell, 36: AJD) and split mode come from its
    config.json. Test results sit beside the paper's row; a result no row fits (another split, a
    network the paper has not) is shown under "your runs". Accuracies in %, differences in
    percentage points; our fps come from the device named, the paper's from its GPU (a Titan XP).
    Tables fit the terminal (COLUMNS; 80 in a pipe), nothing cut; --json holds every value. A
    damaged file (not valid against its schema, a mean that is not its folds') exits 3 naming it.
    """
    from gknet.report import build_report
    from gknet.report_inputs import ReportError

    try:
        rep = build_report(list(dirs), table)
    except ReportError as exc:
        _fail(str(exc), EXIT_IO)
    if as_json:
        print_json(rep)
        return
    from .tables import output_width

    click.echo("\n".join(report_lines(rep, output_width())))


COMMANDS = [report_cmd]
