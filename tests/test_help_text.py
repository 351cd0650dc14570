"""What `gkdata ingest` and `gkdata synth` tell a user: --help says what they get and choose (no
processes, threads, temporary names or memory arithmetic), counts agree with their nouns
("1 problem", "1 error"), and synth's summary is a sentence, not a Python dict."""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import pytest
from click.testing import CliRunner
from factories import write_cornell

from gkcli.gkdata_cli import cli

#: internals that do not belong in --help (they are in the module docstrings and BENCHMARKS.md)
INTERNALS = ["second process", "thread", "interpreter", "KB of memory", "OUT.tmp", ".partial-", "per 2 MB"]


@pytest.mark.parametrize("command", ["ingest", "synth"])
def test_help_names_no_internals(command: str) -> None:
    res = CliRunner().invoke(cli, [command, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    text = " ".join(res.output.split())
    assert [w for w in INTERNALS if w.lower() in text.lower()] == []
    assert "--workers" in text and "the same for any number" in text  # what the user chooses, and gets


def _bad_plurals(text: str) -> list[str]:
    """'1 problems', '1 errors', ... anywhere in ``text``."""
    return re.findall(r"(?<![\d.])1 (?:problems|errors|warnings|samples|images|objects|grasp lines)\b", text)


def test_one_problem_is_singular(tmp_path: Path) -> None:
    write_cornell(tmp_path / "src", 1)
    cpos = tmp_path / "src" / "01" / "pcd0100cpos.txt"
    cpos.write_bytes(cpos.read_bytes() + b"nan nan\r\n1 1\r\n2 2\r\n3 3\r\n")  # one rectangle with a NaN
    res = CliRunner().invoke(cli, ["ingest", "cornell", str(tmp_path / "src"), "-o", str(tmp_path / "c.h5")])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "1 (0 errors, 1 warning)" in text, res.output  # the problems row of the table
    assert "0 samples skipped; 1 problem" in text, res.output  # the problem table's title
    assert _bad_plurals(res.output) == []  # (table cells stand apart by several spaces)


def test_synth_prints_a_sentence_not_a_dict(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        cli,
        ["synth", "--format", "jacquard", "-n", "4", "--size", "64", "--views", "1", "--defects", "0.5",
         "--grasp-defects", "0.3", "-o", str(tmp_path / "j")],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    line = res.output.strip().splitlines()[-1]
    assert "{" not in line and "'" not in line, line
    assert line.startswith("wrote 4 jacquard images of 4 objects (") and "defects planted: " in line
    planted = re.search(r"defects planted: ([^;]+);", line).group(1)
    manifest = json.loads((tmp_path / "j" / "manifest.json").read_text())
    kinds = Counter(i["defect"] for i in manifest["images"] if i["defect"])
    assert kinds and {p.rsplit(" ", 1)[0]: int(p.rsplit(" ", 1)[1]) for p in planted.split(", ")} == kinds
    one = CliRunner().invoke(
        cli,
        [
            "synth",
            "--format",
            "jacquard",
            "-n",
            "1",
            "--size",
            "64",
            "--views",
            "1",
            "-o",
            str(tmp_path / "one"),
        ],
    )
    assert one.exit_code == 0, one.output
    assert "wrote 1 jacquard image of 1 object (" in one.output and _bad_plurals(one.output) == []
