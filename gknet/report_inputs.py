"""How ``gknet report`` reads its result files (``cv.json``, ``eval-*.json``, ``config.json``, per-sample
rows): capped (:func:`gkdata.inputs.read_json`), a link named as one, and NaN / Infinity refused
(Python's json reads those tokens, which are no JSON numbers: an accuracy of NaN would show as "-")."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

__all__ = ["ReportError", "link_note", "non_finite", "read_result_json", "refuse_constant"]


class ReportError(ValueError):
    """A folder that holds no result we can read (the folder and what is missing named)."""


def read_result_json(path: Path, what: str) -> Any:
    """The JSON document of ``path`` read by :func:`gkdata.inputs.read_json` (capped, a regular
    file, too-deep nesting refused); every failure a :class:`ReportError` naming the file."""
    from gkdata.inputs import InputError, read_json

    try:
        doc = read_json(path, what=what)
    except InputError as exc:
        raise ReportError(str(exc) + link_note(path)) from None
    except OSError as exc:
        raise ReportError(
            f"{path}: cannot read the {what} ({exc.strerror or exc}){link_note(path)}"
        ) from None
    bad = non_finite(doc)
    if bad is not None:
        pointer, value = bad
        raise ReportError(
            f"{path}: {pointer or '/'}: {value} is not a finite number (the {what} must hold numbers)"
        )
    return doc


def link_note(path: Path) -> str:
    """``" (a link to TARGET)"`` when ``path`` is a symbolic link, else ``""``."""
    try:
        return f" ({path} is a link to {os.readlink(path)})" if path.is_symlink() else ""
    except OSError:
        return ""


def non_finite(doc: Any) -> tuple[str, float] | None:
    """The JSON pointer and value of the first NaN / Infinity in ``doc`` (Python's json reads the
    tokens ``NaN``, ``Infinity``, ``-Infinity``, which are not JSON), or None. Iterative: the
    document's depth is bounded by :func:`gkdata.inputs.read_json` already."""
    stack: list[tuple[str, Any]] = [("", doc)]
    while stack:
        where, v = stack.pop()
        if isinstance(v, float) and not math.isfinite(v):
            return where, v
        if isinstance(v, dict):
            stack.extend((f"{where}/{k}", x) for k, x in reversed(list(v.items())))
        elif isinstance(v, list):
            stack.extend((f"{where}/{i}", x) for i, x in reversed(list(enumerate(v))))
    return None


def refuse_constant(token: str) -> float:
    """``json.loads``' ``parse_constant``: ``NaN`` / ``Infinity`` are no JSON numbers."""
    raise ValueError(f"{token} is not a finite number")
