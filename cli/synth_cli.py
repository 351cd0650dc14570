"""``gkdata synth`` and ``gkdata demo``: synthetic datasets in the real formats, and the README's
main job on one."""

from __future__ import annotations

import os
from functools import partial
from typing import Any

import click

from .common import (
    EXIT_IO,
    EXIT_USAGE,
    echo_wrapped,
    fail,
    print_json,
    with_progress,
)

_fail = partial(fail, "gkdata")  # _fail(message, exit_code): the one error line, then exit


@click.command()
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
    "--grasp-defects",
    "grasp_defect_rate",
    default=0.0,
    show_default=True,
    type=click.FloatRange(0, 1),
    help="Jacquard: share of grasp lines planted with a per-grasp defect (moved off the object, turned 90 "
    "degrees, opening shrunk, degenerate, repeated exactly or nearly, removed), each recorded in manifest.json "
    "(grasp_defects, missing_grasps) for gkdata check-grasps. 0: none, the files as without the option.",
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
    help="Processes generating images; the files are the same for any number. On 2 cores more than 1 gains "
    "~10 % for Cornell and nothing for Jacquard (BENCHMARKS.md).",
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
    grasp_defect_rate: float,
    compression: str,
    workers: int,
    as_json: bool,
) -> None:
    """Write a synthetic dataset in the real on-disk format, with its ground truth in manifest.json.

    Procedural objects (boxes, cylinders, L and T shapes, mugs, thin tools) on a table, seen
    through the real datasets' cameras (tilted tables), with depth, mask and shading consistent
    with each other and analytic antipodal grasps. Every quirk of the real files is reproduced
    (CRLF, corner winding, NaN rectangles, empty cneg, PCD point clouds, stereo holes, jaw-size
    repeats, 31-character object ids). The -o folder appears only when complete: a failed or
    interrupted run leaves no files.
    """
    import time

    from gkdata.synth import SynthOptions, synth_dataset

    t0 = time.perf_counter()
    try:
        manifest = with_progress(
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
                    grasp_defect_rate=grasp_defect_rate,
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
    if "grasp_defect_rate" in manifest:  # per-grasp defects planted (--grasp-defects)
        summary["grasp_defects"] = dict(Counter(d["kind"] for i in imgs for d in i["grasp_defects"]))
        summary["missing_grasps"] = sum(len(i["missing_grasps"]) for i in imgs)
    if as_json:
        print_json(summary)
    else:
        click.echo(
            f"wrote {_count(summary['images'], f'{fmt} image')} of {_count(summary['objects'], 'object')} "
            f"({_count(summary['grasps'], 'grasp line')}) to {out} in {summary['seconds']:.1f} s; "
            f"defects planted: {_kinds(summary['defects'])}"
            + (
                f"; per-grasp defects: {_kinds(summary['grasp_defects'])}, "
                f"{_count(summary['missing_grasps'], 'grasp')} removed"
                if "grasp_defects" in summary
                else ""
            )
        )


def _count(n: int, noun: str) -> str:
    """``1 image``, ``2 images``, ``0 images``."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _kinds(counts: dict[str, int]) -> str:
    """``one_sided 3, sparse 1`` (most first), or ``none``."""
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))) or "none"


@click.command()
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
@click.option(
    "--curation",
    is_flag=True,
    help="The per-grasp curation loop instead (Jacquard): synth --grasp-defects, train, check-grasps and "
    "suggest, the per-grasp queue answered from the manifest (review --grasps --apply, reviewer 'manifest'), "
    "build-ajd again, train again from the same start; top-1 on the clean test labels before and after. "
    "Its own defaults: 300 images, 6 epochs, --out gkdata-demo-curation (191-227 CPU seconds).",
)
@click.option(
    "--grasp-defects",
    "grasp_defects",
    default=0.5,
    show_default=True,
    type=click.FloatRange(0.0, 1.0),
    help="With --curation: share of grasp lines planted with a per-grasp defect (0.5: ~23 % of the "
    "annotations wrong, ~13 % repeated, ~9 % of the grasps removed).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON object.")
def demo(
    out: str,
    fmt: str,
    n: int,
    seed: int,
    train_epochs: int,
    curation: bool,
    grasp_defects: float,
    as_json: bool,
) -> None:
    """Run the whole pipeline on a generated dataset and show that GKNet learns: synth, ingest,
    build-ajd (the review queue answered from the generator's manifest), render-gt, gknet eval
    --oracle, gknet train (a line per epoch: loss, val top-1), and gknet eval of its best
    checkpoint on objects it never saw; then a summary table, OUT/demo.png (training curves, test
    images with the model's grasps: hits green, misses red), OUT/demo.rrd (the same for rerun),
    the run's wall and CPU time and load, and one sentence saying what the model reached.

    With the defaults: top-1 91-96 % on 39-59 images of unseen objects (five seeds,
    BENCHMARKS.md) for 155-190 CPU seconds; the wall time follows the machine's load: 85-92 s on 2
    cores at a load of 1.4-1.7, 267-277 s at 3-5, 721 s at 14-16. The demo prints its own."""
    # torch's OpenMP threads sleep instead of spinning while they wait: on a shared 2-core machine a
    # spinning pool made a training step up to 30x slower; idle, passive waiting costs ~25 % (BENCHMARKS.md)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if curation:
        _curation_demo(out, fmt, n, seed, train_epochs, grasp_defects, as_json)
        return
    from gknet.demo import DemoOptions, run_demo

    try:
        summary = run_demo(
            DemoOptions(out=out, fmt=fmt, n=n, seed=seed, train_epochs=train_epochs),
            say=(lambda m: None) if as_json else echo_wrapped,
            progress=not as_json,
        )
    except FileExistsError as exc:
        _fail(str(exc), EXIT_IO)
    if as_json:
        print_json(summary)
        return
    from rich.console import Console

    from gknet.demo import timing_line

    t = _demo_table(summary, fmt, n)
    console = Console()
    console.print(t)
    echo_wrapped(timing_line(summary["timing"]))
    click.echo(f"see the run: {summary['picture']} (any image viewer)")
    click.echo(f"or open the recording with: {_rerun_command()} {summary['recording']}")
    console.print(
        summary["headline"],
        style="bold green" if summary["verdict"] == "learned" else "bold",
        highlight=False,
    )


def _curation_demo(
    out: str, fmt: str, n: int, seed: int, train_epochs: int, rate: float, as_json: bool
) -> None:
    """``gkdata demo --curation``: -n, --train-epochs and --out keep the loop's own defaults unless given."""
    from click.core import ParameterSource

    from gknet.demo_curation import CurationDemoOptions, run_curation_demo

    ctx = click.get_current_context()
    if fmt != "jacquard":
        _fail("--curation runs on Jacquard (the per-grasp defects are planted there)", EXIT_USAGE)
    given = {
        k: v
        for k, v in (("out", out), ("n", n), ("train_epochs", train_epochs))
        if ctx.get_parameter_source(k) != ParameterSource.DEFAULT
    }
    try:
        summary = run_curation_demo(
            CurationDemoOptions(seed=seed, grasp_defect_rate=rate, **given),
            say=(lambda m: None) if as_json else echo_wrapped,
            progress=not as_json,
        )
    except FileExistsError as exc:
        _fail(str(exc), EXIT_IO)
    if as_json:
        print_json(summary)
        return
    b, a = summary["runs"]["before"], summary["runs"]["after"]
    click.echo(
        f"curation: top-1 on the clean test labels {100 * b['top1_clean']:.1f} % -> {100 * a['top1_clean']:.1f} % "
        f"({100 * summary['gain_top1']:+.1f} points, the same start); summary: {summary['out']}/summary.json"
    )


def _rerun_command() -> str:
    """The rerun viewer of this Python: the ``rerun`` script beside the interpreter (a venv's
    bin/), else ``python -m rerun``, so the hint runs without an activated venv."""
    import shlex
    import sys
    from pathlib import Path

    script = Path(sys.executable).parent / "rerun"
    if script.is_file() and os.access(script, os.X_OK):
        return shlex.quote(str(script))
    return f"{shlex.quote(sys.executable)} -m rerun"


def _demo_table(summary: dict[str, Any], fmt: str, n: int) -> Any:
    """The demo's summary table: one row per step, what it did and how long it took."""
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
        or f"kept {b['kept']}, dropped {b['dropped']}; the rules vs the planted defects: precision "
        f"{b['precision']:.2f} (flagged images that are defective), recall {b['recall']:.2f} (defects flagged)",
        f"{b['seconds']}",
    )
    r = st["render_gt"]
    t.add_row(
        "render-gt",
        f"{r['kept']} of {r['distinct_grasps']} distinct grasps kept ({100 * r['collision_drop_rate']:.1f} % lost "
        f"to collisions: a keypoint pixel of the {summary['options']['train_input'] // 4} px map already used; "
        f"{r['duplicate_keypoints']} of {r['grasps']} repeat another's keypoints)",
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
    return t


COMMANDS = [synth, demo]
