"""``gkdata ingest``, ``gkdata info`` and ``gkdata validate``: a dataset into a store, and what a
store holds."""

from __future__ import annotations

import shlex
import sys
from functools import partial
from typing import Any

import click

from .common import (
    EXIT_CHECK,
    EXIT_IO,
    EXIT_OK,
    EXIT_USAGE,
    fail,
    open_store_or_exit,
    print_json,
    print_rows,
    with_progress,
)

_fail = partial(fail, "gkdata")  # _fail(message, exit_code): the one error line, then exit


_open_store = partial(open_store_or_exit, "gkdata")


@click.command()
@click.argument("fmt", metavar="cornell|jacquard", type=click.Choice(["cornell", "jacquard"]))
@click.argument("src", type=click.Path(exists=True, path_type=str))
@click.option(
    "-o",
    "--out",
    "out",
    required=True,
    type=click.Path(dir_okay=False, path_type=str),
    help="Store file to write (HDF5). It appears only when complete; an interrupted ingest keeps its "
    "finished part in OUT.partial/ for --resume.",
)
@click.option(
    "--workers",
    default=1,
    show_default=True,
    type=click.IntRange(1, 256),
    help="Processes that read and decode samples; the store is the same for any number. On 2 cores 1 is "
    "the fastest unless decoding dominates (Cornell point clouds: ~1.8x faster with 2); see BENCHMARKS.md.",
)
@click.option(
    "--resume",
    is_flag=True,
    help="Continue an interrupted ingest of the same job from OUT.partial/ "
    "(kept after a crash or kill); committed shards are kept, the rest redone.",
)
@click.option(
    "--strict",
    is_flag=True,
    help="Any problem (a dropped rectangle, a missing file...) is fatal: "
    "exit 1 and write nothing. Default: record problems, skip bad samples, go on.",
)
@click.option("--overwrite", is_flag=True, help="Replace an existing store at OUT (default: refuse).")
@click.option(
    "--codec",
    default="gzip",
    show_default=True,
    type=click.Choice(["gzip", "gzip-4", "gzip-9", "png", "lz4", "zstd"]),
    help="Store compression. gzip: readable by plain h5py; gzip-4 / gzip-9: smaller, slower to write; "
    "lz4 / zstd: faster reads, need the hdf5plugin package to write and read ('.[codecs]' extra); png: "
    "RGB and masks as PNG images (needs OpenCV to read). Sizes and speeds: BENCHMARKS.md.",
)
@click.option(
    "--object-map",
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    default=None,
    help="Cornell only: file mapping image -> object id, one '<image> <object>' per line "
    "(image as 100, 0100 or pcd0100; whitespace, comma or ';'). Default: the z.txt of the Cornell "
    "download when SRC holds one (object ids for object-wise splits), else no object ids.",
)
@click.option(
    "--shard-size",
    default=32,
    show_default=True,
    type=click.IntRange(1, 100000),
    help="Samples per shard: the most work an interruption can lose (--resume redoes it).",
)
@click.option(
    "--json", "as_json", is_flag=True, help="Print the report as one JSON object instead of a table."
)
def ingest(
    fmt: str,
    src: str,
    out: str,
    workers: int,
    resume: bool,
    strict: bool,
    overwrite: bool,
    codec: str,
    object_map: str | None,
    shard_size: int,
    as_json: bool,
) -> None:
    """Read a Cornell or Jacquard dataset from SRC into one HDF5 store.

    SRC is the dataset folder as downloaded, a zip or tar archive of it (.zip, .tar, .tar.gz,
    .tgz), or a folder of such archives (Jacquard's parts are read straight from the zips).
    Nothing is extracted, and no disk space beyond the store is used; a .tar.gz costs about one
    gunzip of it more than the folder would. Archive members that are symbolic or hard links,
    devices, or named outside the archive are refused and reported. Cornell object ids come from the download's z.txt when SRC
    holds one. Bad samples are skipped and every problem is recorded with its file, line and
    value; the summary counts them by kind. Source files are read under size caps (text files 16 MB,
    PCD point clouds 64 MB, images 256 MB; real ones are far smaller): a larger one skips its sample
    with a too_large problem. Numbers must be plain decimals that fit float32. -o may not be the
    source, the object map or a file inside the source folder, and --overwrite replaces only a
    regular file (exit 2).
    """
    from gkdata.ingest import IngestError, IngestOptions, StrictError
    from gkdata.ingest import ingest as run_ingest
    from gkdata.outputs import OutputConflictError

    opts = IngestOptions(
        fmt=fmt,
        src=src,
        out=out,
        workers=workers,
        resume=resume,
        strict=strict,
        overwrite=overwrite,
        codec=codec,
        object_map=object_map,
        shard_size=shard_size,
    )
    try:
        report = with_progress(lambda cb: run_ingest(opts, progress=cb), quiet=as_json)
    except StrictError as exc:
        _fail(str(exc), EXIT_CHECK)
    except OutputConflictError as exc:
        _fail(str(exc), EXIT_USAGE)
    except IngestError as exc:
        _fail(str(exc), EXIT_IO)
    except OSError as exc:  # a full disk: the store is not written (OUT.partial/ keeps the committed shards)
        _fail(
            f"{out}: could not write the store ({exc.strerror or exc}); --resume continues after space is freed",
            EXIT_IO,
        )
    if as_json:
        print_json(report)
    else:
        _print_ingest_table(report)
        if report.get("problem_list"):
            _print_problems(report["problem_list"], limit=PROBLEMS_SHOWN, store=out)


#: rows of the problem table printed after an ingest (the rest: gkdata info STORE --problems)
PROBLEMS_SHOWN = 20


def _print_problems(
    rows: list[dict[str, Any]], *, limit: int | None, store: str, title: str | None = None
) -> None:
    """The problems as a table (file:line, kind, value, what was done, message), the first
    ``limit`` of them, then a line naming how many more there are and the command that lists them."""
    from rich import box
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    t = Table(
        title=title or f"{_count(_skipped(rows), 'sample')} skipped; {_count(len(rows), 'problem')}",
        title_justify="left",
        box=box.SIMPLE_HEAD,
    )
    t.add_column("file:line", overflow="fold", ratio=3)
    t.add_column("kind", overflow="fold", ratio=2)
    t.add_column("value", overflow="fold", ratio=2)
    t.add_column("what was done", overflow="fold", ratio=2)
    t.add_column("message", overflow="fold", ratio=5)
    shown = rows if limit is None else rows[:limit]
    for r in shown:
        where = r["file"] + (f":{r['line']}" if r["line"] is not None else "")
        t.add_row(
            *(
                escape("" if v is None else str(v))
                for v in (where, r["kind"], r["value"], r["action"], r["message"])
            )
        )
    Console().print(t)
    if len(rows) > len(shown):
        click.echo(f"... and {len(rows) - len(shown)} more: gkdata info {shlex.quote(store)} --problems")


def _count(n: int, noun: str) -> str:
    """``1 error``, ``2 errors``, ``0 errors``."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _skipped(rows: list[dict[str, Any]]) -> int:
    return len({r["key"] for r in rows if r["action"] == "sample skipped"})


def _print_ingest_table(r: dict[str, Any]) -> None:
    rows = [
        ("samples ingested", f"{r['samples']} of {r['found']} found"),
        ("samples skipped", str(r["skipped"])),
        ("positive grasps", str(r["grasps"])),
        ("negative grasps", str(r["neg_grasps"])),
        ("dropped rectangles / lines", str(r["dropped_grasps"])),
        ("problems", f"{r['problems']} ({_count(r['errors'], 'error')}, {_count(r['warnings'], 'warning')})"),
    ]
    rows += [(f"  {k}", str(v)) for k, v in r["problems_by_kind"].items()]
    if r.get("backgrounds"):
        rows.append(("background frames", str(r["backgrounds"])))
    if r.get("object_ids"):
        o = r["object_ids"]
        rows.append(
            (
                "object ids",
                f"from {o['source']}: {_count(o['objects'], 'object')}"
                + (f"; {_count(o['missing'], 'frame')} not in it" if o["missing"] else "")
                if o["source"]
                else "none (no z.txt in SRC, no --object-map): splits are image-wise",
            )
        )
    rows += [
        ("bytes in / out", f"{_human_bytes(r['bytes_in'])} / {_human_bytes(r['bytes_out'])}"),
        ("codec, workers", f"{r['codec']}, {r['workers']}"),
        ("time", f"{r['seconds']:.1f} s"),
    ]
    if r.get("resumed_shards"):
        rows.append(("resumed shards", str(r["resumed_shards"])))
    if r.get("damaged_shards"):
        rows.append(("damaged shards redone", f"{len(r['damaged_shards'])}: {r['damaged_shards'][0]}"))
    if r.get("note"):
        rows.append(("note", r["note"]))
    print_rows(f"ingest {r['format']} -> {r['output']}", rows)


def _human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1024 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return str(n)


@click.command()
@click.argument("store", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option(
    "--problems",
    "list_problems",
    is_flag=True,
    help="List every problem recorded at ingest (file, line, kind, value, what was done, message), "
    "the skipped samples first, instead of the summary.",
)
@click.option(
    "--kind",
    "kinds",
    multiple=True,
    metavar="KIND",
    help="With --problems: only problems of this kind (e.g. unreadable_image, malformed_line); repeatable.",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
def info(store: str, list_problems: bool, kinds: tuple[str, ...], as_json: bool) -> None:
    """Summarise a store: samples, objects, grasps, image sizes, problems recorded at ingest.

    With --problems, list the problems themselves: --json prints {store, problems, kinds,
    problem_list}, each record as in `gkdata ingest --json` (schemas/ingest-report.schema.json)."""
    from gkdata.store import StoreError

    if kinds and not list_problems:
        _fail("--kind filters the problem list: add --problems", EXIT_USAGE)
    if list_problems:
        _info_problems(store, kinds, as_json)
        return
    try:
        d = _open_store(store).summary()
    except (StoreError, OSError) as exc:  # a damaged store: its own message, no traceback
        _fail(str(exc).strip("'\""), EXIT_IO)
    if as_json:
        print_json(d)
        _fail_damaged(store, d["damaged"])
        return
    gps = d["grasps_per_sample"]
    rows = [
        ("source", d["source"]),
        ("format version", d["format_version"]),
        ("codec", d["codec"]),
        ("samples", str(d["samples"])),
        ("objects", str(d["objects"])),
        ("grasps", str(d["grasps"])),
        ("grasps per sample", f"min {gps['min']}, mean {gps['mean']:.1f}, max {gps['max']}"),
        ("image sizes", ", ".join(f"{s['width']}x{s['height']}" for s in d["image_sizes"])),
        ("background frames", str(d["backgrounds"])),
        ("problems at ingest", str(d["problems"])),
        *[(f"  {k}", str(v)) for k, v in d["problems_by_kind"].items()],
        ("size", _human_bytes(d["bytes"])),
        ("created", d["created"]),
    ]
    if d["damaged"]:
        n = len(d["damaged"])
        rows.append(("damaged metadata", f"{n} path{'s' if n > 1 else ''}, not counted above"))
    print_rows(d["path"], rows)
    _fail_damaged(store, d["damaged"])


def _fail_damaged(store: str, damaged: list[str]) -> None:
    """One error line naming the first damaged path of a store (exit 3); nothing when none."""
    if damaged:
        more = f" (and {len(damaged) - 1} more: gkdata validate lists them)" if len(damaged) > 1 else ""
        _fail(f"{store}: damaged metadata: {damaged[0]}{more}", EXIT_IO)


def _info_problems(store: str, kinds: tuple[str, ...], as_json: bool) -> None:
    from gkdata.ingest import problem_records
    from gkdata.store import StoreError

    try:
        s = _open_store(store)
        rows = problem_records(s.problems, set(s.keys))
    except (StoreError, OSError) as exc:
        _fail(str(exc).strip("'\""), EXIT_IO)
    recorded = sorted({r["kind"] for r in rows})
    if kinds:
        rows = [r for r in rows if r["kind"] in kinds]
    if as_json:
        print_json(
            {"store": store, "problems": len(rows), "kinds": list(kinds) or None, "problem_list": rows}
        )
        return
    of_kind = f" of kind {', '.join(kinds)}" if kinds else ""
    if not rows:
        click.echo(
            f"{store}: no problems{of_kind} recorded at ingest"
            + (f" (kinds recorded: {', '.join(recorded)})" if kinds and recorded else "")
        )
        return
    _print_problems(
        rows,
        limit=None,
        store=store,
        title=f"{store}: {_count(len(rows), 'problem')}{of_kind}; {_count(_skipped(rows), 'sample')} skipped",
    )


@click.command()
@click.argument("store", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option("--json", "as_json", is_flag=True, help="Print {valid, errors} as JSON.")
def validate(store: str, as_json: bool) -> None:
    """Check a store against schemas/store.schema.json and its data invariants (exit 1 if invalid)."""
    from gkdata.store import StoreError, validate_store

    try:
        errors = validate_store(store)
    except StoreError as exc:
        _fail(str(exc), EXIT_IO)
    if as_json:
        print_json({"store": store, "valid": not errors, "errors": errors})
    else:
        for e in errors:
            click.echo(e)
        click.echo(f"{store}: valid" if not errors else f"{store}: INVALID ({_count(len(errors), 'error')})")
    sys.exit(EXIT_CHECK if errors else EXIT_OK)


COMMANDS = [ingest, info, validate]
