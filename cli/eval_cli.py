"""``gknet eval``: a checkpoint (:func:`gknet.checkpoint_eval.evaluate_checkpoint`) or the oracle
(:func:`gknet.evaluate.evaluate_oracle`) scored by the rectangle metric on a store split."""

from __future__ import annotations

from functools import partial

import click

from .common import EXIT_IO, EXIT_USAGE, device_or_exit, fail, guard_folder, guard_outputs, print_rows
from .common import dumps as _dumps

_fail = partial(fail, "gknet")  # _fail(message, exit_code): the one error line, then exit


_device = partial(device_or_exit, "gknet")


@click.command("eval")
@click.option(
    "--checkpoint",
    "checkpoint",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Checkpoint to evaluate (gknet train's best.pt / last.pt).",
)
@click.option(
    "--oracle",
    is_flag=True,
    help="Evaluate the ground truth itself through the real decoder and metric "
    "instead of a checkpoint: the ceiling the representation allows.",
)
@click.option(
    "--store",
    "store_path",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Store to evaluate (gkdata ingest / build-ajd output).",
)
@click.option(
    "--split",
    default=None,
    type=click.Choice(["all", "train", "val", "test"]),
    help="Samples to evaluate: object-wise hash split (image-wise without object ids), or all. "
    "Default: test with --checkpoint, all with --oracle.",
)
@click.option(
    "--preset",
    default=None,
    type=click.Choice(["cornell", "ajd"]),
    help="Decoder thresholds and class count from the paper (--oracle only: a checkpoint carries its own). "
    "Default: cornell for Cornell stores, else ajd.",
)
@click.option(
    "--input-size",
    default=None,
    type=click.IntRange(16, 4096),
    help="Square network input size; images are letterboxed to it (--oracle only: a checkpoint carries its own). "
    "Default: 256 cornell, 512 ajd.",
)
@click.option(
    "--height",
    default=None,
    type=float,
    help="Fixed height h of predicted rectangles, store pixels. Default: mean h of the train split.",
)
@click.option(
    "--radius",
    default="corrected",
    show_default=True,
    help="Gaussian radius of the ground truth: corrected, legacy or fixed:N (--oracle only).",
)
@click.option(
    "--no-orientation-filter",
    is_flag=True,
    help="Switch the orientation filter off (the paper's ablation; --oracle only: --checkpoint reports "
    "top-1 with and without it).",
)
@click.option(
    "--device",
    default="auto",
    show_default=True,
    help="auto (CUDA when available), cpu or cuda (--checkpoint).",
)
@click.option(
    "--per-sample",
    "per_sample",
    default=None,
    type=click.Path(dir_okay=False, path_type=str),
    help="Write per-sample results as JSON lines (schemas/eval-row.schema.json): with --checkpoint each image's "
    "hits and its --top-k grasps (cx, cy, w, h, theta; store pixels) with their scores, default "
    "CHECKPOINT_DIR/eval-SPLIT.jsonl; with --oracle only when given.",
)
@click.option(
    "--top-k",
    "top_k",
    default=5,
    show_default=True,
    type=click.IntRange(0, 100),
    help="Grasps per image written to --per-sample, best first, with and without the orientation filter "
    "(--checkpoint; 0: none).",
)
@click.option(
    "--split-file",
    "split_file",
    default=None,
    type=click.Path(path_type=str),  # a folder or device: gkdata.inputs says so in one line
    help="Evaluate the --split part of a split file (as gknet train --split-file: train / val / test lists, a "
    "fold file: the checkpoint's fold, or one key a line: test) instead of the checkpoint's split "
    "(--checkpoint; a checkpoint trained with a split file uses its own unless this is given).",
)
@click.option(
    "--summary",
    "summary",
    default=None,
    type=click.Path(dir_okay=False, path_type=str),
    help="Write the report without its per-sample rows as JSON, what gknet report reads (--checkpoint; "
    "default: CHECKPOINT_DIR/eval-SPLIT.json; schemas/eval-summary.schema.json).",
)
@click.option(
    "--speed-runs",
    default=20,
    show_default=True,
    type=click.IntRange(0, 10000),
    help="Batch-1 forward + decode runs timed after 3 warm-up runs (--checkpoint; 0 = no timing).",
)
@click.option(
    "--split-mode",
    default=None,
    type=click.Choice(["object", "image"]),
    help="--checkpoint: draw the split by object or by image (for a store without object ids).  "
    "[default: the checkpoint's training split mode]",
)
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="Print the summary as one JSON object (the per-sample rows go to --per-sample only).",
)
def eval_cmd(
    checkpoint: str | None,
    oracle: bool,
    store_path: str,
    split: str | None,
    preset: str | None,
    input_size: int | None,
    height: float | None,
    radius: str,
    no_orientation_filter: bool,
    device: str,
    per_sample: str | None,
    top_k: int,
    split_file: str | None,
    summary: str | None,
    speed_runs: int,
    split_mode: str | None,
    as_json: bool,
) -> None:
    """Rectangle-metric accuracy (top-1 and any-of-top-5) of a checkpoint, or of the oracle, on a store split.

    With --checkpoint: both of the paper's accuracy columns (with and without the orientation
    filter), the speed of forward + decode at batch 1 on the device (named), and per-sample
    results as JSON lines. The fixed prediction height is the checkpoint's (mean h of its training
    split) unless --height is given.
    """
    if (checkpoint is None) == (not oracle):
        _fail("give either --checkpoint CKPT or --oracle", EXIT_USAGE)
    if checkpoint is not None:
        _eval_checkpoint(
            checkpoint,
            store_path,
            split or "test",
            height,
            device,
            per_sample,
            speed_runs,
            as_json,
            split_mode=split_mode,
            summary=summary,
            top_k=top_k,
            split_file=split_file,
        )
        return
    if split_file is not None:
        _fail(
            "--split-file goes with --checkpoint (the oracle's split is the store's hashed one)", EXIT_USAGE
        )
    split = split or "all"
    if per_sample is not None:
        guard_outputs(
            "gknet", [("--per-sample", per_sample)], [("the store", store_path)], stores=[store_path]
        )
        guard_folder("gknet", "--per-sample", per_sample)
    from gkdata.store import StoreError, open_store
    from gknet.evaluate import evaluate_oracle

    try:
        store = open_store(store_path)
        rep = evaluate_oracle(
            store,
            split=split,
            preset=preset,
            input_size=input_size,
            height=height,
            radius=radius,
            orientation_filter=not no_orientation_filter,
        )
    except StoreError as exc:
        _fail(str(exc), EXIT_IO)
    except ValueError as exc:
        _fail(str(exc), EXIT_IO)
    if per_sample is not None:
        from gkdata.outputs import atomic_write

        try:
            atomic_write(per_sample, "".join(_dumps(row) + "\n" for row in rep["per_sample"]))
        except OSError as exc:
            _fail(f"{per_sample}: could not write the per-sample results: {exc}", EXIT_IO)
        rep["per_sample_file"] = per_sample
    if as_json:
        click.echo(_dumps({k: v for k, v in rep.items() if k != "per_sample"}, indent=2))
        return
    _print_oracle(rep, f"oracle evaluation of {store_path} ({split})")


def _print_oracle(rep: dict, title: str) -> None:
    print_rows(
        title,
        [
            *_sample_rows(rep),
            ("top-1 accuracy", f"{100 * rep['top1_accuracy']:.2f} %"),
            ("any-of-top-5 accuracy", f"{100 * rep['top5_accuracy']:.2f} %"),
            ("grasps / kept", f"{rep['grasps']} / {rep['kept_grasps']}"),
            (
                "repeating another's keypoints",
                f"{rep['duplicate_keypoints']} (jaw-size variants: not collisions)",
            ),
            ("distinct grasps", str(rep["distinct_grasps"])),
            (
                "dropped by collisions",
                f"{rep['dropped_collision']} ({100 * rep['collision_drop_rate']:.1f} % of distinct grasps)",
            ),
            ("dropped outside the map", str(rep["dropped_outside"])),
            ("fixed height h", f"{rep['height']:.2f} px ({rep['height_source']})"),
            (
                "preset, classes, input",
                f"{rep['decode']['preset']}, {rep['decode']['num_classes']}, {rep['render']['input_size'][0]} px",
            ),
            (
                "failures",
                ", ".join(rep["failures"][:10]) + (" ..." if len(rep["failures"]) > 10 else "") or "none",
            ),
            ("time", f"{rep['seconds']:.1f} s"),
        ],
    )


def _sample_rows(rep: dict) -> list[tuple[str, str]]:
    """Table rows that say how many images the accuracies are over, and which could not be evaluated."""
    from gknet.evaluate import NO_GRASPS  # loaded already: the evaluation ran

    unusable = rep["unusable"]
    if not unusable:
        return [("samples", str(rep["samples"]))]
    by_reason: dict[str, list[str]] = {}
    for u in unusable:
        by_reason.setdefault(u["reason"], []).append(u["key"])
    parts = []
    for reason, keys in list(by_reason.items())[:3]:
        names = ", ".join(keys[:10]) + (f" ... and {len(keys) - 10} more" if len(keys) > 10 else "")
        parts.append(f"{len(keys)} with {reason}: {names}" if reason == NO_GRASPS else f"{names} ({reason})")
    if len(by_reason) > 3:
        parts.append(f"{sum(len(k) for k in list(by_reason.values())[3:])} more for other reasons")
    return [
        (
            "samples",
            f"{rep['samples']} of the {rep['selected']} selected: the accuracies below are over these {rep['samples']}",
        ),
        ("could not be evaluated", f"{len(unusable)}, left out of the accuracies: " + "; ".join(parts)),
    ]


def _eval_checkpoint(
    checkpoint: str,
    store_path: str,
    split: str,
    height: float | None,
    device_name: str,
    per_sample: str | None,
    speed_runs: int,
    as_json: bool,
    *,
    split_mode: str | None = None,
    summary: str | None = None,
    top_k: int = 5,
    split_file: str | None = None,
) -> None:
    from pathlib import Path

    from gkdata.outputs import dumps
    from gkdata.splits import SplitFileError
    from gkdata.store import StoreError
    from gknet.checkpoint import CheckpointError
    from gknet.checkpoint_eval import evaluate_checkpoint, write_eval_files

    out = Path(per_sample) if per_sample else Path(checkpoint).parent / f"eval-{split}.jsonl"
    summary_out = Path(summary) if summary else Path(checkpoint).parent / f"eval-{split}.json"
    guard_outputs(
        "gknet",
        [("--per-sample", out), ("--summary", summary_out)],
        [("the checkpoint", checkpoint), ("the store", store_path)],
        stores=[store_path],
    )
    guard_folder("gknet", "--per-sample", out)
    guard_folder("gknet", "--summary", summary_out)
    _device(device_name)  # a bad --device is a usage error, before any work
    try:
        rep = evaluate_checkpoint(
            checkpoint,
            store_path,
            split,
            height=height,
            device=device_name,
            speed_runs=speed_runs,
            split_mode=split_mode,
            split_file=split_file,
            top_k=top_k,
        )
    except SplitFileError as exc:  # a split file that cannot be used: a usage error
        _fail(str(exc), EXIT_USAGE)
    except (CheckpointError, StoreError, ValueError, KeyError) as exc:
        _fail(str(exc).strip("'\""), EXIT_IO)
    split = rep["split"]
    try:
        summary_doc = write_eval_files(rep, out, summary_out)
    except OSError as exc:
        _fail(str(exc), EXIT_IO)
    if as_json:
        click.echo(dumps(summary_doc, indent=2))
        return
    _print_checkpoint_report(rep, f"{checkpoint} on {store_path} ({split})")


def _print_checkpoint_report(rep: dict, title: str) -> None:
    """The checkpoint evaluation as a table: samples, both accuracy columns, h, speed, the files."""
    rows = [
        *_sample_rows(rep),
        (
            "top-1 accuracy",
            f"{100 * rep['top1_accuracy']:.2f} % (without the orientation filter "
            f"{100 * rep['top1_accuracy_no_filter']:.2f} %)",
        ),
        (
            "any-of-top-5 accuracy",
            f"{100 * rep['top5_accuracy']:.2f} % (without the filter {100 * rep['top5_accuracy_no_filter']:.2f} %)",
        ),
        ("fixed height h", f"{rep['height']:.2f} px ({rep['height_source']})"),
    ]
    if "speed" in rep:
        sp = rep["speed"]
        rows.append(
            (
                "speed, batch 1",
                f"{sp['total_ms']:.1f} ms = {sp['fps']:.1f} fps (forward {sp['forward_ms']:.1f} ms, "
                f"decode {sp['decode_ms']:.1f} ms) at {sp['input_size']} px on {sp['device']}",
            )
        )
    rows.append(("per-sample results", rep["per_sample_file"]))
    rows.append(("summary", rep["summary_file"]))
    print_rows(title, rows)


COMMANDS = [eval_cmd]
