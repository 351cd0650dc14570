"""Everything the CLI prints reads at 80 columns: every command's --help of both groups, `gknet
archs` (no value cut: the text holds every number of --json), `gkdata check-grasps` (every image key
whole, even keys sharing a long prefix) and the demo's long step lines (wrapped at spaces)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from gkcli.check_cli import image_lines
from gkcli.common import echo_wrapped
from gkcli.gkdata_cli import cli as gkdata_cli
from gkcli.gknet_cli import cli as gknet_cli


def _commands(group: click.Group, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every command path under ``group`` (the group itself included)."""
    out = [path]
    for name, cmd in sorted(group.commands.items()):
        out += _commands(cmd, (*path, name)) if isinstance(cmd, click.Group) else [(*path, name)]
    return out


ALL = [("gkdata", p) for p in _commands(gkdata_cli)] + [("gknet", p) for p in _commands(gknet_cli)]


def help_text(prog: str, path: tuple[str, ...], columns: int = 80) -> str:
    group = gkdata_cli if prog == "gkdata" else gknet_cli
    res = CliRunner().invoke(group, [*path, "--help"], env={"COLUMNS": str(columns)})
    assert res.exit_code == 0, res.output
    return res.output


def test_every_command_is_found() -> None:  # the walk below would pass vacuously on an empty list
    names = {p[-1] for _, p in ALL if p}
    assert {"ingest", "export", "check-grasps", "review", "demo"} <= names
    assert {"train", "pick", "predict", "archs", "export", "import-official"} <= names


@pytest.mark.parametrize(("prog", "path"), ALL, ids=[" ".join((p, *c)) for p, c in ALL])
def test_help_fits_80_columns(prog: str, path: tuple[str, ...]) -> None:
    lines = help_text(prog, path).splitlines()
    assert lines and max(len(s) for s in lines) <= 80, max(lines, key=len)


def test_archs_fits_80_columns_and_cuts_no_value(monkeypatch: pytest.MonkeyPatch) -> None:
    import functools

    import gknet.models

    table = functools.cache(gknet.models.arch_table)  # built once (every network: seconds) for both runs
    monkeypatch.setattr(gknet.models, "arch_table", table)
    text = CliRunner().invoke(gknet_cli, ["archs"], env={"COLUMNS": "80"})
    doc = CliRunner().invoke(gknet_cli, ["archs", "--json"])
    assert text.exit_code == 0 and doc.exit_code == 0, text.output + doc.output
    lines = text.output.splitlines()
    assert max(len(s) for s in lines) <= 80, max(lines, key=len)
    assert "\u2026" not in text.output and "..." not in text.output
    rows = json.loads(doc.output)
    by_arch: dict[str, list[str]] = {}  # the first line naming each network: its table row
    for s in lines:
        if s.split() and s.split()[0] in {r["arch"] for r in rows}:
            by_arch.setdefault(s.split()[0], s.split())
    flat = " ".join(text.output.split())
    for r in rows:
        cells = by_arch[r["arch"]]
        paper = f"{r['paper_backbone'] / 1e6:.2f}M" if r["paper_backbone"] else "-"
        want = ["yes" if r["release"] else "no", f"{r['total_ajd']:,}", f"{r['total_cornell']:,}"]
        assert cells[1:] == [*want, f"{r['backbone']:,}", paper], cells
        assert " ".join(r["description"].split()) in flat  # wrapped, not cut


def test_archs_narrow_layout_keeps_every_value() -> None:
    from gkcli.models_cli import arch_lines

    rows = [
        {"arch": "a-very-long-network-name", "release": False, "total_ajd": 123456789012, "total_cornell": 1,
         "backbone": 98765432109, "paper_backbone": None, "description": "words " * 30},
    ]  # fmt: skip
    lines = arch_lines(rows, 40)
    assert max(len(s) for s in lines) <= 40, lines
    flat = " ".join(" ".join(lines).split())
    for v in ("a-very-long-network-name", "123,456,789,012", "98,765,432,109", " ".join(["words"] * 30)):
        assert v in flat


def _image(key: str, obj: str, n: int) -> dict:
    flagged = {"off_object": n, "jaw_on_object": 0, "cannot_close": 1, "degenerate": 0, "near_duplicate": 2}
    return {"key": key, "object": obj, "grasps": 10 + n, "flagged": flagged}


NAMES = ["off_object", "jaw_on_object", "cannot_close", "degenerate", "near_duplicate"]


def test_check_grasps_keys_sharing_a_prefix_stay_whole_and_apart() -> None:
    prefix = "0_82454e0a13042cd0a6e" + "f" * 30
    images = [_image(prefix + s, "82454e0a13042cd0a6e", i) for i, s in enumerate(("_1", "_2", "_3"))]
    lines = image_lines(images, NAMES, 80)
    assert max(len(s) for s in lines) <= 80, lines
    text = "\n".join(lines)
    for im in images:  # each key whole on a line of its own row number, which holds that image's counts
        num = next(
            m.group(1) for m in re.finditer(r"^\s*(\d+)\s+(\S+)$", text, re.M) if m.group(2) == im["key"]
        )
        row = next(s.split() for s in lines if s.split()[:1] == [num] and len(s.split()) == 8)
        assert row[1:] == [im["object"], str(im["grasps"]), *(str(im["flagged"][n]) for n in NAMES)]


def test_check_grasps_short_keys_side_by_side() -> None:
    images = [_image("0_abc", "abc", 1), _image("1_abd", "abd", 0)]
    lines = image_lines(images, NAMES, 80)
    assert lines[0].split() == ["image", "object", "grasps", "off", "jaw", "close", "degen", "dup"]
    assert [s.split() for s in lines[1:]] == [
        ["0_abc", "abc", "11", "1", "0", "1", "0", "2"],
        ["1_abd", "abd", "10", "0", "0", "1", "0", "2"],
    ]


def test_long_step_lines_wrap_at_spaces(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setenv("COLUMNS", "80")
    words = [f"word{i}" for i in range(60)] + ["/a/long/path/" + "x" * 90]
    echo_wrapped("[3/7] build-ajd: " + " ".join(words))
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) > 3 and lines[0].startswith("[3/7] build-ajd: word0")
    assert all(
        len(s) <= 80 for s in lines if "/a/long/path/" not in s
    )  # a word longer than a line stays whole
    assert all(s.startswith("      ") for s in lines[1:])  # continuations start past "[3/7] "
    assert " ".join(" ".join(lines).split()) == "[3/7] build-ajd: " + " ".join(words)


def test_every_demo_folder_is_git_ignored() -> None:
    import fnmatch

    from gknet.demo import DemoOptions
    from gknet.demo_curation import CurationDemoOptions

    ignore = (Path(__file__).resolve().parent.parent / ".gitignore").read_text().split()
    dirs = [p.strip("/") for p in ignore if p.startswith("/") and p.endswith("/")]  # top-level folders
    for out in (DemoOptions().out, CurationDemoOptions().out, "gkdata-demo-cornell"):
        assert any(fnmatch.fnmatchcase(out, d) for d in dirs), out
