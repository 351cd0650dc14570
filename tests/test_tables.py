"""cli/tables.py: plain-text tables that never cut a cell, and prose wrapped at spaces."""

from __future__ import annotations

import pytest

from gkcli.tables import fits, format_table, output_width, wrap


def test_columns_are_padded_to_their_widest_cell_and_nothing_is_cut() -> None:
    lines = format_table(["name", "value"], [["a", "1.5"], ["longer name", "-100.25"]])
    # widths by hand: "longer name" (11) and "-100.25" (7), two spaces apart; numbers right-aligned
    assert lines == ["name           value", "a                1.5", "longer name  -100.25"]
    grouped = format_table(["x", "ours", "paper"], [["r", "1", "2"]], groups=[("", 1), ("a long label", 2)])
    assert grouped[0] == "   a long label" and all(len(s) <= 15 for s in grouped)
    assert grouped[2].endswith("1      2")  # the label's extra width went to the group's first column
    with pytest.raises(ValueError, match="every row needs 2 cells"):
        format_table(["a", "b"], [["1"]])


def test_wrap_breaks_at_spaces_only_and_width_comes_from_columns(monkeypatch) -> None:
    text = "a " * 30 + "/a/very/long/path/that/is/longer/than/the/line"
    lines = wrap(text, 20, indent=2)
    assert "/a/very/long/path/that/is/longer/than/the/line" in [s.strip() for s in lines]
    assert fits([s for s in lines if "/" not in s], 20) and lines[1].startswith("    ")
    monkeypatch.setenv("COLUMNS", "123")
    assert output_width() == 123
