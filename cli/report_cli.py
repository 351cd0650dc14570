"""``gknet report``: our results beside the paper's tables (:func:`gknet.report.build_report`)."""

from __future__ import annotations

from functools import partial
from typing import Any

import click

from .common import EXIT_IO, fail, print_json

_fail = partial(fail, "gknet")  # _fail(message, exit_code): the one error line, then exit

_HEADINGS = {
    "top1": "top-1 %",
    "top1_no_filter": "top-1 % w/o o.f.",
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


def _print_table(t: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{t['table']}: {t['source']}", title_justify="left")
    table.add_column("approach")
    for c in t["columns"]:
        for part in ("ours", "paper", "diff"):
            table.add_column(f"{_HEADINGS.get(c, c)} {part}", justify="right")
    table.add_column("our device", overflow="fold")
    for row in t["rows"]:
        cells = []
        for c in t["columns"]:
            x = row["cells"][c]
            cells += [_num(x["ours"], x["spread"]), _num(x["paper"]), _num(x["difference"], signed=True)]
        table.add_row(row["approach"], *cells, row["device"] or "-")
    Console().print(table)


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
    which writes RUN/eval-test.json) and cross-validations (gknet cv --out DIR: DIR/cv.json, shown as
    mean ± standard deviation over the folds). A run's network, dataset (18 classes: Cornell, 36:
    AJD) and split mode come from its config.json. Accuracies in %, differences in percentage points;
    our fps come from the device named, the paper's from its GPU (a Titan XP).
    """
    from gknet.report import ReportError, build_report

    try:
        rep = build_report(list(dirs), table)
    except ReportError as exc:
        _fail(str(exc), EXIT_IO)
    if as_json:
        print_json(rep)
        return
    for t in rep["tables"]:
        _print_table(t)
    for u in rep["unplaced"]:
        click.echo(f"not shown: {u['path']}: {u['reason']}")
    click.echo(f"paper speeds: {rep['paper_fps_device']}")


COMMANDS = [report_cmd]
