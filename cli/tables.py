"""Plain-text tables that read in a terminal of any width (80 columns included) and in a pipe.

Nothing is ever cut: a cell is printed whole. A table is printed with its columns side by side
when they fit the width (:func:`output_width`: the terminal's, ``COLUMNS``, else 80), and
otherwise in a narrow layout chosen by the caller (fewer columns per block, stacked blocks, or
one ``name: value`` line per cell) with :func:`fits`. Long lines of prose are wrapped at spaces
(:func:`wrap`), never inside a word, so a path or a number stays whole and can be copied.
"""

from __future__ import annotations

import os
import shutil
import textwrap
from collections.abc import Sequence

__all__ = ["DEFAULT_WIDTH", "fits", "format_table", "output_width", "wrap"]

#: the width used when neither the terminal nor ``COLUMNS`` says (a pipe, a CliRunner)
DEFAULT_WIDTH = 80


def output_width() -> int:
    """The columns to fill: ``COLUMNS`` when set, else the terminal's, else :data:`DEFAULT_WIDTH`
    (pipes and files included); at least 40."""
    env = os.environ.get("COLUMNS", "")
    if env.isdigit() and int(env) > 0:
        return max(40, int(env))
    return max(40, shutil.get_terminal_size((DEFAULT_WIDTH, 24)).columns)


def format_table(
    headers: Sequence[str],
    rows: Sequence[Sequence[str]],
    *,
    align: str | None = None,
    indent: int = 0,
    gap: int = 2,
    groups: Sequence[tuple[str, int]] = (),
) -> list[str]:
    """The lines of a table: a header line and one line per row, columns padded to their widest
    cell (never cut), ``gap`` spaces apart, trailing spaces removed.

    ``align``: one letter per column, ``l`` or ``r`` (default: the first column left, the others
    right, as numbers read); ``indent``: spaces before every line; ``groups``: ``(label, span)``
    pairs over the columns in order, printed as a line above the header (each label left at its
    first column, which widens when the label is longer than the group's columns).
    """
    n = len(headers)
    if any(len(r) != n for r in rows):
        raise ValueError(f"every row needs {n} cells")
    align = align or "l" + "r" * (n - 1)
    if len(align) != n or set(align) - {"l", "r"}:
        raise ValueError(f"align needs {n} letters l / r, got {align!r}")
    widths = [max([len(headers[i]), *(len(r[i]) for r in rows)]) for i in range(n)]
    sep = " " * gap
    if groups and sum(span for _, span in groups) != n:
        raise ValueError(f"the groups must span the {n} columns")
    col = 0
    for label, span in groups:  # a label wider than its columns widens the group's first column
        inner = sum(widths[col : col + span]) + gap * (span - 1)
        if len(label) > inner:
            widths[col] += len(label) - inner
        col += span

    def line(cells: Sequence[str]) -> str:
        parts = [c.ljust(w) if a == "l" else c.rjust(w) for c, w, a in zip(cells, widths, align)]
        return (" " * indent + sep.join(parts)).rstrip()

    out = [line(headers), *(line(r) for r in rows)]
    if groups:
        labels, col = [], 0
        for label, span in groups:
            inner = sum(widths[col : col + span]) + gap * (span - 1)
            labels.append(label.ljust(inner))
            col += span
        out.insert(0, (" " * indent + sep.join(labels)).rstrip())
    return out


def fits(lines: Sequence[str], width: int) -> bool:
    """Whether every line is at most ``width`` characters."""
    return all(len(s) <= width for s in lines)


def wrap(text: str, width: int, *, indent: int = 0, hanging: int = 2) -> list[str]:
    """``text`` wrapped at spaces to ``width`` (a word longer than a line stays whole on its own
    line); continuation lines are indented ``hanging`` more than the first."""
    first = " " * indent
    return textwrap.wrap(
        text,
        width=width,
        initial_indent=first,
        subsequent_indent=first + " " * hanging,
        break_long_words=False,
        break_on_hyphens=False,
    ) or [first.rstrip()]
