"""What every command of ``gkdata`` and ``gknet`` shares: one error line and its exit code, the
check that no output overwrites an input (:func:`gkdata.outputs.check_outputs`), strict JSON on
stdout, opening a store, and the progress bar of long work."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from typing import Any, NoReturn

import click

EXIT_OK, EXIT_CHECK, EXIT_USAGE, EXIT_IO = 0, 1, 2, 3
EXIT_TRAIN = 4  #: gknet train stopped (a non-finite loss)

PathArg = str | os.PathLike[str] | None


def count(n: int, noun: str, plural: str | None = None) -> str:
    """``n`` and ``noun`` agreeing: ``count(1, "sample")`` is ``1 sample``, ``count(0, "sample")``
    ``0 samples``; ``plural`` for nouns whose plural is not ``noun + "s"``."""
    return f"{n} {noun}" if n == 1 else f"{n} {plural or noun + 's'}"


def echo_wrapped(text: str, *, hanging: int = 6) -> None:
    """Echo ``text`` wrapped at spaces to the output width (:func:`gkcli.tables.output_width`: 80
    in a pipe), each line's continuation ``hanging`` spaces in (past a ``[3/7] `` step number);
    words (paths, numbers) stay whole."""
    from .tables import output_width, wrap

    for line in text.splitlines() or [""]:
        for part in wrap(line, output_width(), hanging=hanging):
            click.echo(part)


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


def print_json(obj: object) -> None:
    """Print ``obj`` as strict, indented JSON on stdout."""
    click.echo(dumps(obj, indent=2))


def open_store_or_exit(prog: str, path: str) -> Any:
    """The store at ``path`` (:func:`gkdata.store.open_store`), or exit 3 naming what is wrong."""
    from gkdata.store import StoreError, open_store

    try:
        return open_store(path)
    except StoreError as exc:
        fail(prog, str(exc), EXIT_IO)


def with_progress(fn: Any, *, quiet: bool) -> Any:
    """Run ``fn(progress)`` with a rich progress bar on stderr fed by ``progress(stage, done, total)``
    (off when ``quiet`` or stderr is not a terminal); returns what ``fn`` returns."""
    from rich.console import Console

    # the bar writes to its own copy of fd 2: while an image decodes, fd 2 itself points at the file that
    # catches what OpenCV / libpng print (gkdata.readers.common.decode_image)
    try:
        err = os.fdopen(os.dup(sys.stderr.fileno()), "w", buffering=1)
    except (OSError, ValueError, AttributeError):  # no real stderr (CliRunner, a closed fd 2)
        err = sys.stderr
    console = Console(file=err)
    disable = quiet or not console.is_terminal
    try:
        return _run_with_bar(fn, console, disable)
    finally:
        if err is not sys.stderr:
            err.close()


def _run_with_bar(fn: Any, console: Any, disable: bool) -> Any:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=disable,
    ) as bar:
        tasks: dict[str, Any] = {}

        def cb(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(
                    {
                        "read": "reading",
                        "assemble": "assembling",
                        "render": "rendering",
                        "synth": "generating",
                        "ratios": "computing ratios",
                        "build": "writing the AJD store",
                    }.get(stage, stage),
                    total=total,
                )
            bar.update(tasks[stage], completed=done, total=total)

        return fn(cb)


def device_or_exit(prog: str, name: str) -> Any:
    """The torch device ``--device NAME`` asks for (:func:`gknet.device.resolve_device`), or exit 2."""
    from gknet.device import DeviceError, resolve_device

    try:
        return resolve_device(name)
    except DeviceError as exc:
        fail(prog, str(exc), EXIT_USAGE)


def print_rows(title: str, rows: list[tuple[str, str]]) -> None:
    """Print ``(label, value)`` rows as a two-column table under ``title`` that reads in the
    terminal's width (80 columns in a pipe): no borders, a value too long for its line wraps
    (a long word folds) instead of being cut."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    con = Console()
    con.print(title, highlight=False, overflow="fold")
    t = Table(show_header=False, box=box.SIMPLE, show_edge=False, pad_edge=False, padding=(0, 1))
    t.add_column(overflow="fold", max_width=max(12, con.width // 3))
    t.add_column(overflow="fold")
    for label, value in rows:
        t.add_row(label, value)
    con.print(t)


def pose_options(fn: Any) -> Any:
    """The options that turn pixel grasps into 6-DoF poses (``gknet pick`` and ``gknet predict``):
    --camera, --extrinsics, --approach, --depth-offset, and the units of the depth file,
    --depth-scale (:mod:`gkdata.camera`, :mod:`gkdata.camera.depth`, :mod:`gknet.pick.pose`)."""
    for option in reversed(
        [
            click.option(
                "--camera",
                "camera_path",
                default=None,
                type=click.Path(exists=True, dir_okay=False, path_type=str),
                help="Camera intrinsics of the depth image (a ROS camera_info YAML, or a JSON / YAML "
                "{fx, fy, cx, cy[, dist]}; at most 1 MB): adds each grasp's 6-DoF pose in metres (needs --depth). "
                "Default: no poses.",
            ),
            click.option(
                "--extrinsics",
                "extrinsics_path",
                default=None,
                type=click.Path(exists=True, dir_okay=False, path_type=str),
                help="T_base_camera (4x4, or translation + quaternion; YAML or JSON): the poses in the robot "
                "base frame (at most 1 MB; the camera within 20 m of the base). Default: the camera frame.",
            ),
            click.option(
                "--approach",
                default="camera",
                show_default=True,
                type=click.Choice(["camera", "table"]),
                help="Approach axis of the poses: the camera's optical axis, or against the normal of the "
                "support plane fitted to the depth.",
            ),
            click.option(
                "--depth-offset",
                default=0.0,
                show_default=True,
                type=float,
                help="Metres added along the approach to the top surface between the fingers (positive = deeper).",
            ),
            click.option(
                "--depth-scale",
                default=None,
                type=click.FloatRange(min=0, min_open=True),
                help="Metres per stored unit of the --depth file (0.001: millimetres). Default: integer depth "
                "(16-bit PNG, uint16 .npy) in millimetres, float depth in metres. A depth whose valid values "
                "(1st to 99th percentile) fall outside 0.05 to 20 m in these units is refused (exit 2); the "
                "JSON records the scale used (depth_scale).",
            ),
        ]
    ):
        fn = option(fn)
    return fn


def write_recording(prog: str, path: str, write: Any, *args: Any) -> None:
    """``write(tmp, *args)`` into a temporary sibling of ``path``, renamed when complete; a file or
    rerun error is one line naming ``path`` and exit 3."""
    from gkdata.outputs import atomic_path

    try:
        with atomic_path(path) as tmp:
            write(tmp, *args)
    except (OSError, RuntimeError) as exc:  # rerun reports file errors as RuntimeError
        fail(prog, f"{path}: cannot write the recording ({getattr(exc, 'strerror', None) or exc})", EXIT_IO)
