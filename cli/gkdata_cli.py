"""The ``gkdata`` command: thin click wrappers over the gkdata library.

Exit codes (all commands): 0 success; 1 the data failed a check (``--strict`` problem, ``validate``
found errors); 2 usage error; 3 an input or output could not be used (missing source, existing
output, unreadable store, interrupted job that does not match).
"""

from __future__ import annotations

import os
import shlex
import sys
from typing import Any

import click

from .common import dumps, guard_folder, guard_outputs

EXIT_OK, EXIT_CHECK, EXIT_USAGE, EXIT_IO = 0, 1, 2, 3


def _fail(message: str, code: int) -> None:
    click.echo(f"gkdata: error: {message}", err=True)
    sys.exit(code)


def _human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1024 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return str(n)


def _print_json(obj: Any) -> None:
    click.echo(dumps(obj, indent=2))


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(package_name="gkdata-gknet", prog_name="gkdata")
def cli() -> None:
    """gkdata: grasp datasets (Cornell, Jacquard) in one HDF5 store, and tools to inspect them.

    ingest / info / validate / show the store; build-ajd and review curate Jacquard into the AJD;
    render-gt draws GKNet's keypoint ground truth; synth writes synthetic datasets in the real
    formats; demo runs the whole pipeline on one (the README's main job).

    Exit codes: 0 success; 1 data failed a check (--strict, validate); 2 usage error;
    3 an input or output could not be used.
    """


@cli.command()
@click.argument("fmt", metavar="cornell|jacquard", type=click.Choice(["cornell", "jacquard"]))
@click.argument("src", type=click.Path(exists=True, path_type=str))
@click.option(
    "-o",
    "--out",
    "out",
    required=True,
    type=click.Path(dir_okay=False, path_type=str),
    help="Store file to write (HDF5). Written as OUT.tmp (one-shard jobs) or OUT.tmp-PID and renamed when "
    "complete; OUT.partial/ holds the committed shards until then.",
)
@click.option(
    "--workers",
    default=1,
    show_default=True,
    type=click.IntRange(1, 256),
    help="Processes that read and decode samples. 1: this process reads and decodes, and a second "
    "process compresses, writes the shards and builds the store beside it (jobs of one shard, --shard-size samples or fewer: a "
    "thread writes, the store is built at the end). N > 1: N worker processes read, decode, compress and write "
    "shards; a second process builds the store. On 2 cores 1 is the faster choice unless decoding dominates "
    "(Cornell PCD point clouds: ~1.8x with 2); see BENCHMARKS.md.",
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
    help="Store compression. gzip = deflate level 1 (+shuffle on floats), readable by plain h5py; "
    "lz4 / zstd need the hdf5plugin package to write and read ('.[codecs]' extra); png keeps "
    "RGB/mask as PNG bytes (needs OpenCV to read). See BENCHMARKS.md.",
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
    help="Samples per shard, the unit of work that a crash can lose and --resume redoes.",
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
    Nothing is extracted. A .tar.gz / .tgz is decompressed once in full to index it (about the time
    gunzip takes, and at most ~40 KB of memory per 2 MB of tar data), then read in any order: on
    the real Jacquard samples ingest from a .tgz took 1.1x the time from the folder, a .tar 1.0x
    (BENCHMARKS.md). Archive members that are symbolic or hard links, devices, or named outside
    the archive are refused and reported. Cornell object ids come from the download's z.txt when SRC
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
        report = _with_progress(lambda cb: run_ingest(opts, progress=cb), quiet=as_json)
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
        _print_json(report)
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
        title=title or f"{_skipped(rows)} samples skipped; {len(rows)} problems",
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


def _skipped(rows: list[dict[str, Any]]) -> int:
    return len({r["key"] for r in rows if r["action"] == "sample skipped"})


def _with_progress(fn: Any, *, quiet: bool) -> Any:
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
                    }.get(stage, stage),
                    total=total,
                )
            bar.update(tasks[stage], completed=done, total=total)

        return fn(cb)


def _print_ingest_table(r: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"ingest {r['format']} -> {r['output']}", show_header=False)
    rows = [
        ("samples ingested", f"{r['samples']} of {r['found']} found"),
        ("samples skipped", str(r["skipped"])),
        ("positive grasps", str(r["grasps"])),
        ("negative grasps", str(r["neg_grasps"])),
        ("dropped rectangles / lines", str(r["dropped_grasps"])),
        ("problems", f"{r['problems']} ({r['errors']} errors, {r['warnings']} warnings)"),
    ]
    rows += [(f"  {k}", str(v)) for k, v in r["problems_by_kind"].items()]
    if r.get("backgrounds"):
        rows.append(("background frames", str(r["backgrounds"])))
    if r.get("object_ids"):
        o = r["object_ids"]
        rows.append(
            (
                "object ids",
                f"from {o['source']}: {o['objects']} objects"
                + (f"; {o['missing']} frames not in it" if o["missing"] else "")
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
    for a, b in rows:
        t.add_row(a, b)
    Console().print(t)


def _open(path: str) -> Any:
    from gkdata.store import StoreError, open_store

    try:
        return open_store(path)
    except StoreError as exc:
        _fail(str(exc), EXIT_IO)


@cli.command()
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
        d = _open(store).summary()
    except (StoreError, OSError) as exc:  # a damaged store: its own message, no traceback
        _fail(str(exc).strip("'\""), EXIT_IO)
    if as_json:
        _print_json(d)
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=d["path"], show_header=False)
    gps = d["grasps_per_sample"]
    for a, b in [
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
    ]:
        t.add_row(a, b)
    Console().print(t)


def _info_problems(store: str, kinds: tuple[str, ...], as_json: bool) -> None:
    from gkdata.ingest import problem_records
    from gkdata.store import StoreError

    try:
        s = _open(store)
        rows = problem_records(s.problems, set(s.keys))
    except (StoreError, OSError) as exc:
        _fail(str(exc).strip("'\""), EXIT_IO)
    recorded = sorted({r["kind"] for r in rows})
    if kinds:
        rows = [r for r in rows if r["kind"] in kinds]
    if as_json:
        _print_json(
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
        title=f"{store}: {len(rows)} problems{of_kind}; {_skipped(rows)} samples skipped",
    )


@cli.command()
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
        _print_json({"store": store, "valid": not errors, "errors": errors})
    else:
        for e in errors:
            click.echo(e)
        click.echo(f"{store}: {'valid' if not errors else f'INVALID ({len(errors)} errors)'}")
    sys.exit(EXIT_CHECK if errors else EXIT_OK)


@cli.command()
@click.option(
    "--format",
    "fmt",
    required=True,
    type=click.Choice(["cornell", "jacquard"]),
    help="On-disk format to write.",
)
@click.option(
    "-n", "n", default=20, show_default=True, type=click.IntRange(1, 10**7), help="Number of images."
)
@click.option(
    "-o",
    "--out",
    "out",
    required=True,
    type=click.Path(file_okay=False, path_type=str),
    help="Output folder (created; must be empty or absent).",
)
@click.option(
    "--seed", default=0, show_default=True, type=int, help="Random seed: the same seed writes the same files."
)
@click.option(
    "--size",
    default=1024,
    show_default=True,
    type=click.IntRange(64, 4096),
    help="Jacquard image size in pixels (Cornell is always 640x480, its format's size).",
)
@click.option(
    "--views", default=5, show_default=True, type=click.IntRange(1, 1000), help="Views (poses) per object."
)
@click.option(
    "--defects",
    "defect_fraction",
    default=0.3,
    show_default=True,
    type=click.FloatRange(0, 1),
    help="Jacquard: share of images planted with one of the paper's four annotation failures "
    "(one_sided, implausible, sparse, orientation_dependent), recorded in manifest.json.",
)
@click.option(
    "--compression",
    default="format",
    show_default=True,
    type=click.Choice(["format", "none"]),
    help="format: PNGs deflated and depth TIFFs LZW-compressed, as the real files; none: stored PNGs and "
    "uncompressed TIFFs (valid files of the same formats; Jacquard: ~7x the disk, under half the time to write).",
)
@click.option(
    "--workers",
    default=1,
    show_default=True,
    type=click.IntRange(1, 256),
    help="Processes generating images; the files are the same for any number. 1 already encodes and writes "
    "files on 2 threads beside the generator; more processes each start an interpreter (0.3-0.4 s): on 2 cores "
    "they gain ~10 % for Cornell and nothing for Jacquard (BENCHMARKS.md).",
)
@click.option("--json", "as_json", is_flag=True, help="Print a summary as one JSON object.")
def synth(
    fmt: str,
    n: int,
    out: str,
    seed: int,
    size: int,
    views: int,
    defect_fraction: float,
    compression: str,
    workers: int,
    as_json: bool,
) -> None:
    """Write a synthetic dataset in the real on-disk format, with its ground truth in manifest.json.

    Procedural objects (boxes, cylinders, L and T shapes, mugs, thin tools) on a table, seen
    through the real datasets' cameras (tilted tables), with depth, mask and shading consistent
    with each other and analytic antipodal grasps. Every quirk of the real files is reproduced
    (CRLF, corner winding, NaN rectangles, empty cneg, PCD point clouds, stereo holes, jaw-size
    repeats, 31-character object ids). A new -o folder appears only when complete (it is written
    as a hidden .NAME.partial-* sibling and renamed); a failed or interrupted run leaves no files.
    """
    import time

    from gkdata.synth import SynthOptions, synth_dataset

    t0 = time.perf_counter()
    try:
        manifest = _with_progress(
            lambda cb: synth_dataset(
                SynthOptions(
                    fmt,
                    n,
                    out,
                    seed=seed,
                    size=size,
                    views=views,
                    defect_fraction=defect_fraction,
                    compression=compression,
                ),
                progress=lambda d, t: cb("synth", d, t),
                workers=workers,
            ),
            quiet=as_json,
        )
    except (
        OSError,
        ValueError,
    ) as exc:  # a full disk or an unwritable folder too: nothing is left half-written
        _fail(str(exc), EXIT_IO)
    from collections import Counter

    imgs = manifest["images"]
    summary = {
        "format": fmt,
        "out": out,
        "images": len(imgs),
        "objects": len({i["object_id"] for i in imgs}),
        "grasps": sum(i["grasps"] for i in imgs),
        "defects": dict(Counter(i["defect"] for i in imgs if i["defect"])),
        "seconds": round(time.perf_counter() - t0, 3),
    }
    if as_json:
        _print_json(summary)
    else:
        click.echo(
            f"wrote {summary['images']} {fmt} images of {summary['objects']} objects ({summary['grasps']} grasp lines) "
            f"to {out} in {summary['seconds']:.1f} s; defects planted: {summary['defects'] or 'none'}"
        )


@cli.command()
@click.option(
    "--out",
    default="gkdata-demo",
    show_default=True,
    type=click.Path(file_okay=False, path_type=str),
    help="Working folder for every step's output (created; must be empty or absent).",
)
@click.option(
    "--format",
    "fmt",
    default="jacquard",
    show_default=True,
    type=click.Choice(["jacquard", "cornell"]),
    help="Dataset format to generate and run through the pipeline.",
)
@click.option(
    "-n",
    "n",
    default=600,
    show_default=True,
    type=click.IntRange(5, 100000),
    help="Images to generate (Jacquard: 128 px, 2 views per object).",
)
@click.option(
    "--seed",
    default=0,
    show_default=True,
    type=int,
    help="Random seed of the generated dataset and of the training.",
)
@click.option(
    "--train-epochs",
    default=7,
    show_default=True,
    type=click.IntRange(0, 1000),
    help="Epochs of GKNet training (dla34-tiny at 128 px, Adam 3e-3, 10x lower for the last 2) and its "
    "evaluation on the test split's objects, never seen in training; 0 skips both.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON object.")
def demo(out: str, fmt: str, n: int, seed: int, train_epochs: int, as_json: bool) -> None:
    """Run the whole pipeline on a generated dataset and show that GKNet learns: synth, ingest,
    build-ajd (the review queue answered from the generator's manifest), render-gt, gknet eval
    --oracle, gknet train, and gknet eval of its best checkpoint on objects it never saw; then a
    summary table, OUT/demo.rrd to open with `rerun OUT/demo.rrd`, and one sentence saying what the
    model reached. With the defaults: top-1 91-96 % on 39-59 images of unseen objects, in 85-92 s
    on 2 CPU cores (five seeds, BENCHMARKS.md)."""
    # torch's OpenMP threads sleep instead of spinning while they wait: on a shared 2-core machine a
    # spinning pool made a training step up to 30x slower; idle, passive waiting costs ~25 % (BENCHMARKS.md)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from gknet.demo import DemoOptions, run_demo

    try:
        summary = run_demo(
            DemoOptions(out=out, fmt=fmt, n=n, seed=seed, train_epochs=train_epochs),
            say=(lambda m: None) if as_json else click.echo,
        )
    except FileExistsError as exc:
        _fail(str(exc), EXIT_IO)
    if as_json:
        _print_json(summary)
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"gkdata demo ({fmt}, {n} images) in {summary['seconds']:.0f} s")
    t.add_column("step")
    t.add_column("result")
    t.add_column("s", justify="right")
    st = summary["steps"]
    t.add_row(
        "synth",
        f"{st['synth']['images']} images, {st['synth']['defects']} with planted defects",
        f"{st['synth']['seconds']}",
    )
    t.add_row(
        "ingest",
        f"{st['ingest']['samples']} samples, {st['ingest']['grasps']} grasps, {st['ingest']['dropped_grasps']} dropped",
        f"{st['ingest']['seconds']}",
    )
    b = st["build_ajd"]
    t.add_row(
        "build-ajd",
        b.get("skipped")
        or f"kept {b['kept']}, dropped {b['dropped']}; precision {b['precision']:.2f}, "
        f"recall {b['recall']:.2f} vs the planted defects",
        f"{b['seconds']}",
    )
    r = st["render_gt"]
    t.add_row(
        "render-gt",
        f"{r['kept']} of {r['distinct_grasps']} distinct grasps kept ({100 * r['collision_drop_rate']:.1f} % "
        f"collisions; {r['duplicate_keypoints']} of {r['grasps']} repeat another's keypoints)",
        f"{r['seconds']}",
    )
    e = st["eval_oracle"]
    t.add_row(
        "eval --oracle",
        f"top-1 {100 * e['top1_accuracy']:.1f} %, top-5 {100 * e['top5_accuracy']:.1f} %",
        f"{e['seconds']}",
    )
    if "train" in st:
        tr, ev = st["train"], st["eval"]
        best = (
            "no val split"
            if tr["best_val_top1"] is None
            else f"best val top-1 {100 * tr['best_val_top1']:.1f} % (epoch {tr['best_epoch']})"
        )
        t.add_row(
            "train",
            f"{tr['arch']}, {tr['epochs']} epochs on {tr['train_samples']} images of {tr['train_objects']} "
            f"objects; {best}",
            f"{tr['seconds']}",
        )
        if ev["split"] is None:
            t.add_row("eval", "skipped: no held-out objects (use a larger -n)", "0")
        else:
            t.add_row(
                "eval",
                f"{ev['split']} ({ev['samples']} images of {ev['objects']} objects, {ev['unseen_objects']} unseen): "
                f"top-1 {100 * ev['top1_accuracy']:.1f} % (no filter {100 * ev['top1_accuracy_no_filter']:.1f} %), "
                f"top-5 {100 * ev['top5_accuracy']:.1f} %",
                f"{ev['seconds']}",
            )
    console = Console()
    console.print(t)
    click.echo(f"open the recording with: rerun {summary['recording']}")
    console.print(
        summary["headline"],
        style="bold green" if summary["verdict"] == "learned" else "bold",
        highlight=False,
    )


@cli.command("render-gt")
@click.argument("store", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option(
    "--classes",
    default=36,
    show_default=True,
    type=click.IntRange(1, 360),
    help="Orientation classes C (18 for Cornell, 36 for Jacquard / AJD).",
)
@click.option(
    "--stride",
    default=4,
    show_default=True,
    type=click.IntRange(1, 64),
    help="Output stride R of the heatmaps.",
)
@click.option(
    "--input-size",
    default=512,
    show_default=True,
    type=click.IntRange(16, 4096),
    help="Square network input; each image is letterboxed to it through one affine (stored per sample).",
)
@click.option(
    "--radius",
    default="corrected",
    show_default=True,
    help="Gaussian radius: corrected (CornerNet's fixed formula, min overlap 0.7, on the rectangle in heatmap "
    "pixels), legacy (GKNet's released code: CenterNet's formula, height fixed at 20 px), or fixed:N.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON object.")
def render_gt(store: str, classes: int, stride: int, input_size: int, radius: str, as_json: bool) -> None:
    """Render keypoint ground truth for every sample into STORE (/derived/targets).

    Collision-free mapping (first grasp in stored order wins, CONVENTIONS.md); a grasp that repeats
    an earlier one's lm and rm pixels and orientation class (a jaw-size variant) is counted as a
    duplicate, not a collision, and the collision rate is over the distinct grasps. The targets are
    kept in compact form (kept grasps' classes, peak indices, offsets, radii) with the settings
    that made them; heatmaps are re-drawn from them on demand. The store is rewritten atomically.
    """
    from gkdata.render import RenderSettings, render_store
    from gkdata.store import StoreError, write_derived

    try:
        settings = RenderSettings((input_size, input_size), classes, stride, radius)
    except ValueError as exc:
        _fail(str(exc), EXIT_USAGE)
    s = _open(store)
    import time

    t0 = time.perf_counter()
    try:
        arrays, attrs = _with_progress(
            lambda cb: render_store(s, settings, progress=lambda d, n: cb("render", d, n)), quiet=as_json
        )
    except (StoreError, KeyError) as exc:  # a damaged store: nothing is written
        _fail(str(exc).strip("'\""), EXIT_IO)
    finally:
        s.close()
    try:
        write_derived(store, "targets", arrays, attrs)
    except (OSError, StoreError) as exc:  # a full disk, a read-only folder: the store is left as it was
        _fail(f"{store}: could not write the targets: {exc}", EXIT_IO)
    summary = dict(
        attrs["summary"], settings=attrs["settings"], seconds=round(time.perf_counter() - t0, 3), store=store
    )
    if as_json:
        _print_json(summary)
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"render-gt {store}", show_header=False)
    kp = summary["kept_per_image"]
    for a, b in [
        ("samples", str(summary["samples"])),
        ("grasps / kept", f"{summary['grasps']} / {summary['kept']}"),
        (
            "repeating another's keypoints",
            f"{summary['duplicate_keypoints']} (jaw-size variants: not collisions)",
        ),
        ("distinct grasps", str(summary["distinct_grasps"])),
        (
            "dropped by collisions",
            f"{summary['dropped_collision']} ({100 * summary['collision_drop_rate']:.1f} % of distinct grasps)",
        ),
        ("dropped outside the map", str(summary["dropped_outside"])),
        ("kept per image", f"min {kp['min']}, mean {kp['mean']:.1f}, max {kp['max']}"),
        ("settings", f"{classes} classes, stride {stride}, input {input_size}, radius {radius}"),
        ("time", f"{summary['seconds']:.1f} s"),
    ]:
        t.add_row(a, b)
    Console().print(t)


@cli.command()
@click.argument("store", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option("--key", default=None, help="Sample key to show (default: the first sample).")
@click.option("--index", "index", default=None, type=int, help="Sample index to show (default: 0).")
@click.option(
    "--save",
    "save",
    default=None,
    type=click.Path(dir_okay=False, path_type=str),
    help="Write a .rrd recording to open later with 'rerun FILE' (no display needed). Default, when no "
    "viewer option is given: STORE-KEY.rrd (the store's file name without .h5) in the current folder.",
)
@click.option("--web", is_flag=True, help="Serve the rerun web viewer on 127.0.0.1 only and wait for Ctrl-C.")
@click.option("--spawn", is_flag=True, help="Start a native rerun viewer (needs a display).")
@click.option(
    "--port",
    default=9090,
    show_default=True,
    type=click.IntRange(1, 65535),
    help="Web viewer port with --web.",
)
@click.option(
    "--grpc-port",
    default=9876,
    show_default=True,
    type=click.IntRange(1, 65535),
    help="Port of the data server behind the web viewer with --web (127.0.0.1 only).",
)
@click.option(
    "--gt",
    is_flag=True,
    help="Overlay the ground truth rendered by 'gkdata render-gt' (heatmaps, kept grasps).",
)
def show(
    store: str,
    key: str | None,
    index: int | None,
    save: str | None,
    web: bool,
    spawn: bool,
    port: int,
    grpc_port: int,
    gt: bool,
) -> None:
    """Show one sample in rerun: RGB, depth, mask, grasp rectangles and lm / rm / ct keypoints.

    Exactly one of --save, --web or --spawn; default --save STORE-KEY.rrd when none is given.
    A recording is written as FILE.tmp and renamed when complete.
    """
    from gkdata.store import StoreError

    if sum(bool(x) for x in (save, web, spawn)) > 1:
        _fail("give only one of --save, --web, --spawn", EXIT_USAGE)
    if key is not None and index is not None:
        _fail("give --key or --index, not both", EXIT_USAGE)
    guard_outputs("gkdata", [("--save", save)], [("the store", store)], stores=[store])
    guard_folder("gkdata", "--save", save)
    s = _open(store)
    try:
        sample = s[key] if key is not None else s[index or 0]
    except (KeyError, IndexError) as exc:
        _fail(str(exc).strip('"'), EXIT_IO)
    except StoreError as exc:
        _fail(str(exc), EXIT_IO)
    from gkdata import viz

    overlay = None
    if gt:
        from gkdata.render import targets_from_compact
        from gkdata.store import read_derived

        derived = read_derived(s, "targets")
        if derived is None:
            _fail(f"{store}: no rendered ground truth; run 'gkdata render-gt {store}' first", EXIT_IO)
        arrays, attrs = derived
        keys = list(arrays["keys"])
        if sample.key not in keys:
            _fail(
                f"{store}: the ground truth is stale (no targets for {sample.key}); run render-gt again",
                EXIT_IO,
            )
        overlay = (targets_from_compact(arrays, attrs, sample.key), arrays["matrix"][keys.index(sample.key)])
    if not (save or web or spawn):
        save = f"{s.path.stem}-{sample.key}.rrd"
        guard_outputs("gkdata", [("the recording", save)], [("the store", store)], stores=[store])
    try:
        if save:
            from gkdata.outputs import atomic_path

            with atomic_path(save) as tmp:
                viz.show_sample(sample, store_name=s.path.stem, mode="save", path=tmp, gt=overlay)
        else:
            viz.show_sample(
                sample,
                store_name=s.path.stem,
                mode="web" if web else "spawn",
                web_port=port,
                grpc_port=grpc_port,
                gt=overlay,
            )
    except (OSError, RuntimeError) as exc:  # a full disk, a port taken, no viewer binary
        _fail(str(exc), EXIT_IO)
    if save:
        click.echo(f"wrote {save} (open it with: rerun {save})")


from .curate_cli import COMMANDS as _CURATE_COMMANDS  # noqa: E402  (build-ajd, review)

for _command in _CURATE_COMMANDS:
    cli.add_command(_command)


def main() -> None:
    cli(prog_name="gkdata")


if __name__ == "__main__":
    main()
