"""``gknet cv``: k-fold cross-validation of a training recipe on a store (:func:`gknet.cv.run_cv`)."""

from __future__ import annotations

from functools import partial

import click

from .common import EXIT_IO, EXIT_USAGE, fail, print_json

_fail = partial(fail, "gknet")


@click.command("cv")
@click.option(
    "--store",
    "store_path",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="The store to cross-validate (Cornell: the paper's protocol).",
)
@click.option(
    "--folds",
    default=None,
    type=click.IntRange(2, 100),
    help="k: the number of folds.  [default: 5; a --split-file's own count]",
)
@click.option(
    "--mode",
    default=None,
    type=click.Choice(["image", "object"]),
    help="Image-wise folds, or object-wise (every image of an object in one fold; needs object ids).  "
    "[default: image; a --split-file's folds are object-wise only when they are]",
)
@click.option(
    "--split-file",
    "split_file",
    default=None,
    type=click.Path(path_type=str),  # a folder or device: gkdata.inputs says so in one line
    help='The folds as given: JSON {"folds": [[keys], [keys], ...]}, fold I\'s test keys the I-th list, its '
    "training keys the others (val a hashed 10 % of them). Keys must be the store's, each in one fold; at most "
    "64 MB; schemas/split-file.schema.json. cv.json records its path and sha256, config.json its lists.",
)
@click.option(
    "--recipe",
    default=None,
    help="Training recipe of every fold: paper-cornell, paper-ajd or a recipe .json file.  [default: none]",
)
@click.option(
    "--config",
    "config_path",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="JSON or TOML file of training settings over the recipe's (as gknet train --config; at most 1 MB).",
)
@click.option(
    "--arch",
    default=None,
    help="Network of every fold (as gknet train --arch).  [default: the recipe's, else dla34]",
)
@click.option(
    "--epochs",
    default=None,
    type=click.IntRange(1, 100000),
    help="Epochs per fold.  [default: the recipe's, else the preset's]",
)
@click.option(
    "--batch-size",
    default=None,
    type=click.IntRange(1, 4096),
    help="Batch size.  [default: the recipe's, else 8]",
)
@click.option(
    "--input-size",
    default=None,
    type=click.IntRange(32, 4096),
    help="Square input size, a multiple of 32.  [default: the preset's]",
)
@click.option(
    "--device", default=None, help="auto, cpu or cuda (training and the fps figure).  [default: auto]"
)
@click.option("--seed", default=None, type=int, help="Seed of every fold's training.  [default: 0]")
@click.option(
    "--init",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Initial weights of every fold (as gknet train --init; known layouts recognised).",
)
@click.option(
    "--speed-runs",
    default=20,
    show_default=True,
    type=click.IntRange(0, 10000),
    help="Batch-1 timings per fold for fps (0: none).",
)
@click.option(
    "--out",
    required=True,
    type=click.Path(file_okay=False, path_type=str),
    help="Folder of the folds' runs and cv.json.",
)
@click.option("--json", "as_json", is_flag=True, help="Print cv.json's document instead of the table.")
def cv_cmd(
    store_path: str,
    folds: int | None,
    mode: str | None,
    split_file: str | None,
    recipe: str | None,
    config_path: str | None,
    arch: str | None,
    epochs: int | None,
    batch_size: int | None,
    input_size: int | None,
    device: str | None,
    seed: int | None,
    init: str | None,
    speed_runs: int,
    out: str,
    as_json: bool,
) -> None:
    """Cross-validate: train every fold (model selection on a validation part of its training
    images, never its test fold), evaluate it on its test fold, and print per fold and mean +- std
    top-1 with and without the orientation filter, top-5 and fps. Resumable: run it again to go on."""
    from gkdata.store import StoreError
    from gknet.checkpoint import CheckpointError
    from gknet.cv import CVError, format_cv, run_cv
    from gknet.training import TrainingError, load_config

    try:
        settings = load_config(config_path) if config_path else {}
    except ValueError as exc:
        _fail(str(exc), EXIT_USAGE)
    given = {"arch": arch, "epochs": epochs, "batch_size": batch_size, "input_size": input_size}
    given.update({"device": device, "seed": seed, "init": init})
    settings.update({k: v for k, v in given.items() if v is not None})
    say = (lambda m: click.echo(m, err=True)) if as_json else click.echo
    try:
        doc = run_cv(
            store_path,
            out=out,
            folds=folds,
            mode=mode,
            recipe=recipe,
            split_file=split_file,
            settings=settings,
            speed_runs=speed_runs,
            say=say,
        )
    except CVError as exc:
        _fail(str(exc), EXIT_USAGE)
    except (TrainingError, CheckpointError, StoreError, OSError, ValueError) as exc:
        _fail(str(exc), EXIT_IO)
    if as_json:
        print_json(doc)
    else:
        click.echo(format_cv(doc), nl=False)


COMMANDS = (cv_cmd,)
