"""The README's command list names every command of ``gkdata`` and ``gknet`` and every option of
``gknet pick`` (issue 29, point 15: ``gknet archs`` and ``--support-model`` were missing)."""

from __future__ import annotations

import re
from pathlib import Path

import click

from gkcli.gkdata_cli import cli as gkdata
from gkcli.gknet_cli import cli as gknet

README = Path(__file__).resolve().parent.parent / "README.md"


def _command_block() -> str:
    text = README.read_text()
    start = text.index("## Commands")
    return text[start : text.index("```", text.index("```text", start) + 7)]


def test_every_command_is_in_the_readme_list() -> None:
    block = _command_block()
    for prog, group in (("gkdata", gkdata), ("gknet", gknet)):
        for name in group.commands:
            assert re.search(rf"^{prog} {re.escape(name)}\b", block, re.M), (
                f"{prog} {name} is not in the README"
            )


def test_every_pick_option_is_in_the_readme_list() -> None:
    block = _command_block()
    pick = block[block.index("gknet pick ") :]
    pick = pick[: re.search(r"^gknet (?!pick)", pick, re.M).start()]
    for p in gknet.commands["pick"].params:
        if isinstance(p, click.Option) and p.name != "help":
            assert any(o in pick for o in p.opts), f"gknet pick {p.opts[0]} is not in the README"
