"""Tables read at 80 columns (a terminal's default, and what rich assumes in a pipe): every line
fits, no cell is cut to "98..", the full values are in --json (issue 29, point 8)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import click
import pytest
from click.testing import CliRunner
from test_pick import write_scene

from gkcli.common import print_rows
from gkcli.pick_cli import pick


def _fits(text: str, width: int = 80) -> None:
    lines = text.splitlines()
    assert lines and max(len(ln) for ln in lines) <= width, max(lines, key=len)
    assert "\u2026" not in text and ".." not in text.replace("...", "")  # rich's ellipsis: a cut cell


@pytest.mark.parametrize("env", [{"COLUMNS": "80"}, {"COLUMNS": None}], ids=["COLUMNS=80", "a pipe"])
def test_pick_table_fits_80_columns_with_every_value(tmp_path: Path, env: dict[str, str | None]) -> None:
    files = write_scene(tmp_path)
    args = [
        "--candidates",
        str(files["pred"]),
        "--depth",
        str(files["depth"]),
        "--gripper",
        str(files["gripper"]),
    ]
    txt = CliRunner().invoke(pick, args, env=env)
    assert txt.exit_code == 0, txt.output
    _fits(txt.stdout)
    doc = json.loads(CliRunner().invoke(pick, args + ["--json"]).stdout)
    rows = {
        ln.split()[0]: ln.split() for ln in txt.stdout.splitlines() if ln.split() and ln.split()[0].isdigit()
    }
    assert len(rows) == len(doc["candidates"]) == 4
    for c in doc["candidates"]:  # each row holds its candidate's numbers in full (3 decimals)
        cells = rows[str(c["rank"])]
        g = c["grasp"]
        want = [str(c["rank"]), str(c["index"]), f"{g[0]:.1f}", f"{g[1]:.1f}", f"{g[2]:.1f}"]
        want.append(f"{math.degrees(g[4]):.1f}")
        assert cells[: len(want)] == want
        if c["valid"]:
            assert cells[-4:] == [f"{c[k]:.3f}" for k in ("s_c", "s_o", "s_h", "s_g")]
        else:
            assert cells[-1] == c["reason"] == "opening_exceeds_gripper"


def test_pick_table_with_wide_numbers_still_fits(tmp_path: Path) -> None:
    files = write_scene(tmp_path)
    doc = json.loads(files["pred"].read_text())
    doc["grasps"] = [[1023.5, 767.25, 30, 10, -1.5], *doc["grasps"]]  # outside the 160 x 120 depth
    doc["scores"] = [0.123456, *doc["scores"]]
    doc["grasps"] += [[149.5, 110.5, 12, 10, -1.5]] * 120  # ranks and indices of three digits
    doc["scores"] += [0.01] * 120
    doc["image_size"] = None
    (tmp_path / "wide.json").write_text(json.dumps(doc))
    res = CliRunner().invoke(
        pick,
        [
            "--candidates",
            str(tmp_path / "wide.json"),
            "--depth",
            str(files["depth"]),
            "--top",
            "500",
            "--show",
            "0",
        ],
        env={"COLUMNS": "80"},
    )
    assert res.exit_code == 0, res.output
    _fits(res.stdout)
    assert "1023.5" in res.stdout and "767.2" in res.stdout and "outside_image" in res.stdout


def test_print_rows_wraps_a_long_value_instead_of_cutting_it() -> None:
    value = "x" * 150 + " and then some words that wrap " + "0.123456789"

    @click.command()
    def show() -> None:
        print_rows("a title", [("a label", "1"), ("a long value", value), ("n", "98.765")])

    res = CliRunner().invoke(show, env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    _fits(res.output)
    # the value is all there, folded across lines in the right-hand column
    col = res.output.splitlines()[2].index("x")
    joined = "".join(ln[col:].rstrip() if len(ln) > col else "" for ln in res.output.splitlines()[2:])
    assert "x" * 150 in joined and "0.123456789" in joined and "98.765" in res.output
