"""What every command of ``gkdata`` and ``gknet`` shares: one error line and its exit code, and the
check that no output overwrites an input (:func:`gkdata.outputs.check_outputs`)."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from typing import NoReturn

import click

EXIT_OK, EXIT_CHECK, EXIT_USAGE, EXIT_IO = 0, 1, 2, 3

PathArg = str | os.PathLike[str] | None


def dumps(obj: object, **kwargs: object) -> str:
    """Strict JSON for what a command prints (no NaN / Infinity tokens: :func:`gkdata.outputs.dumps`)."""
    from gkdata.outputs import dumps as strict_dumps

    return strict_dumps(obj, **kwargs)


def fail(prog: str, message: str, code: int) -> NoReturn:
    """Print ``PROG: error: MESSAGE`` on stderr and exit with ``code``."""
    click.echo(f"{prog}: error: {message}", err=True)
    sys.exit(code)


def guard_outputs(
    prog: str,
    outputs: Iterable[tuple[str, PathArg]],
    inputs: Iterable[tuple[str, PathArg]],
    stores: Iterable[PathArg] = (),
) -> None:
    """Exit 2 before any work when an output would overwrite an input, a store's companion (journal,
    lock) or another output, or is not a regular file."""
    from gkdata.outputs import OutputConflictError, check_outputs, check_replaceable

    outputs = list(outputs)
    try:
        check_outputs(outputs, inputs, stores=stores)
        for _, p in outputs:
            if p is not None:
                check_replaceable(p)
    except OutputConflictError as exc:
        fail(prog, str(exc), EXIT_USAGE)


def guard_folder(prog: str, option: str, path: PathArg) -> None:
    """Exit 3 when the folder an output goes into does not exist."""
    if path is None:
        return
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        fail(prog, f"{option} {path}: folder {parent} does not exist", EXIT_IO)
