"""``gknet train``: GKNet trained on a store (:func:`gknet.training.train`), its settings layered by
:func:`gknet.training.recipes.build_config` (defaults, recipe, config file, command line)."""

from __future__ import annotations

import os
from functools import partial
from typing import Any

import click

from .common import EXIT_IO, EXIT_TRAIN, EXIT_USAGE, device_or_exit, fail, print_json

_fail = partial(fail, "gknet")  # _fail(message, exit_code): the one error line, then exit
_device = partial(device_or_exit, "gknet")


@click.command("train")
@click.option(
    "--store",
    "store_path",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Training store: an AJD store (gkdata build-ajd) or a Cornell store. The train / val / test split is "
    "object-wise (by object id) unless --split-mode image; a store without object ids (Cornell ingested "
    "without z.txt or an object map) needs --split-mode image.",
)
@click.option(
    "--recipe",
    default=None,
    help="A training protocol: paper-cornell or paper-ajd (the paper's schedule, batch, optimiser, input size, "
    "classes and the release's augmentation; `gknet/recipes/*.json`) or a recipe .json file. --config and the "
    "options given here override it; config.json records the recipe and each override.  [default: none]",
)
@click.option(
    "--config",
    "config_path",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="JSON or TOML file of settings (the keys of a run's config.json, e.g. epochs, lr, batch_size; at most 1 MB); options given here "
    "override it.",
)
@click.option(
    "--arch",
    default=None,
    help="Network: dla34 (the paper's GKNet, deformable nodes), resnet18, resnet50, "
    "vgg16, alexnet, hg52, hg104 (the paper's other backbones, as the release builds them), dla34-plain "
    "(plain-conv nodes, faster on a CPU) and the other *-plain networks, or the small CPU variants "
    "dla34-tiny, resnet18-tiny; `gknet archs` lists them with their sizes.  [default: dla34]",
)
@click.option(
    "--width", default=None, type=float, help="Channel multiplier of the backbone (default: the arch's)."
)
@click.option(
    "--epochs", default=None, type=click.IntRange(1, 100000), help="Epochs.  [default: 20 Cornell, 30 AJD]"
)
@click.option(
    "--lr",
    default=None,
    type=float,
    help="Adam learning rate (1.25e-4, the paper's, assumes starting weights from --init; 1e-3 trains from "
    "scratch).  [default: 1.25e-4]",
)
@click.option(
    "--lr-steps",
    default=None,
    help="Epochs after which the lr drops 10x, comma-separated.  [default: 10,15 Cornell; 20,25 AJD]",
)
@click.option(
    "--batch-size", default=None, type=click.IntRange(1, 4096), help="Batch size (per process).  [default: 8]"
)
@click.option(
    "--input-size",
    default=None,
    type=click.IntRange(32, 4096),
    help="Square input size, multiple of 32.  [default: 512 AJD, 256 Cornell]",
)
@click.option("--device", default=None, help="auto, cpu or cuda.  [default: auto]")
@click.option(
    "--amp", is_flag=True, default=None, help="Mixed precision (bf16 on CPU, fp16 + grad scaling on CUDA)."
)
@click.option(
    "--workers", default=None, type=click.IntRange(0, 256), help="DataLoader worker processes.  [default: 0]"
)
@click.option("--seed", default=None, type=int, help="Seed of data order and augmentation.  [default: 0]")
@click.option(
    "--no-augment", is_flag=True, default=False, help="Train without the random affine augmentation."
)
@click.option(
    "--init",
    "init",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Initial weights from a local file (CenterNet / GKNet / release checkpoint keys mapped). Refused "
    "unless it sets every model tensor and uses every file tensor (see --init-partial). Nothing is ever downloaded.",
)
@click.option(
    "--init-partial",
    "init_partial",
    is_flag=True,
    default=None,
    help="Accept an --init that sets only some tensors (CenterNet's COCO weights, an ImageNet backbone): "
    "the tensors that fit are copied, the rest keep their initial values, and both lists are printed and "
    "kept in summary.json.",
)
@click.option(
    "--init-layout",
    "init_layout",
    default=None,
    help="Name the key layout of --init instead of recognising it from its keys: centernet-coco-dla34, "
    "imagenet-dla34, torchvision-resnet18, torchvision-resnet50, torchvision-vgg16-bn, torchvision-alexnet.  "
    "[default: recognised]",
)
@click.option(
    "--color-aug/--no-color-aug",
    "color_aug",
    default=None,
    help="The release's colour augmentation (CenterNet's: brightness, contrast, saturation, PCA lighting).  "
    "[default: the recipe's; off without one]",
)
@click.option(
    "--color-aug-depth/--no-color-aug-depth",
    "color_aug_depth",
    default=None,
    help="Let the colour augmentation change the depth channel too, as the release does (off: depth stays "
    "exactly as it was).  [default: on]",
)
@click.option(
    "--folds",
    default=None,
    type=click.IntRange(0, 100),
    help="k-fold cross-validation (Cornell): train on the other folds, val a hashed 10 % of them, "
    "fold --fold is the test fold (gknet eval --split test uses it). 0: the train/val/test split.  [default: 0]",
)
@click.option(
    "--fold", default=None, type=click.IntRange(0, 99), help="Which fold is held out.  [default: 0]"
)
@click.option(
    "--split-mode",
    default=None,
    type=click.Choice(["object", "image"]),
    help="How the train / val / test split is drawn: by object (the paper's; needs object ids) or by image "
    "(for a store without object ids, e.g. Cornell ingested without z.txt).  [default: object]",
)
@click.option(
    "--fold-mode",
    default=None,
    type=click.Choice(["image", "object"]),
    help="Image-wise or object-wise folds (object-wise needs object ids: an object map for Cornell).  [default: image]",
)
@click.option(
    "--split-file",
    "split_file",
    default=None,
    type=click.Path(path_type=str),  # a folder or device: gkdata.inputs says so in one line
    help='The split as given: JSON {"train": [keys], "val": [...], "test": [...]} (a part left out: train = '
    'the keys in no other part; val, test = none), JSON {"folds": [[keys], ...]} (train on the others of '
    "--fold, val a hashed 10 % of them), or one key a line (the test keys; train = the rest). Keys must be the "
    "store's, each in one part; at most 64 MB; schemas/split-file.schema.json. Recorded in config.json.",
)
@click.option(
    "--save-every",
    default=None,
    type=click.IntRange(0, 10**9),
    help="Also checkpoint every N optimizer steps (0: at each epoch's end only).  [default: 0]",
)
@click.option(
    "--out",
    default=None,
    type=click.Path(file_okay=False, path_type=str),
    help="Run folder.  [default: runs/gknet]",
)
@click.option(
    "--resume",
    is_flag=True,
    help="Continue the run in --out from its last.pt (model, optimizer, scheduler, "
    "RNG and data order), e.g. after a crash or kill -9. Only --epochs, --workers, --device and --save-every may change.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the final summary as one JSON object.")
def train_cmd(
    store_path: str,
    recipe: str | None,
    config_path: str | None,
    lr_steps: str | None,
    no_augment: bool,
    split_mode: str | None,
    split_file: str | None,
    resume: bool,
    as_json: bool,
    **settings: Any,
) -> None:
    """Train GKNet (Adam, step lr, the paper's losses) with per-step and per-epoch metrics to CSV and
    rerun, atomic checkpoints (last.pt, and best.pt selected on the val split, never on test).

    Multi-process / multi-GPU: torchrun --nproc_per_node N -m gkcli.gknet_cli train ...
    """
    from gkdata.store import StoreError
    from gknet.checkpoint import CheckpointError
    from gknet.training import TrainingError, train
    from gknet.training.recipes import build_config, scratch_note

    # the other options are TrainConfig fields by name (None: not given, the recipe / config / default wins)
    given = dict(settings)
    if lr_steps is not None:
        try:
            given["lr_steps"] = [int(x) for x in lr_steps.split(",") if x.strip()]
        except ValueError:
            _fail(f"--lr-steps must be comma-separated epochs (value {lr_steps!r})", EXIT_USAGE)
    if no_augment:
        given["augment"] = False
    if split_mode is not None:
        given["image_wise_split"] = split_mode == "image"
    try:
        cfg = build_config(
            store_path, recipe=recipe, config_path=config_path, command_line=given, split_file=split_file
        )
    except ValueError as exc:  # an unknown recipe, a bad config file entry, option value or split file
        _fail(str(exc), EXIT_USAGE)
    except StoreError as exc:
        _fail(str(exc), EXIT_IO)
    if cfg.device.startswith("cuda"):
        _device(cfg.device)  # no CUDA: a usage error, as in eval / predict / pick
    note = scratch_note(cfg)
    if note and not resume:
        click.echo(note, err=True)
    try:
        summary = train(
            cfg, resume=resume, say=(lambda m: click.echo(m, err=True)) if as_json else click.echo
        )
    except (
        CheckpointError,
        StoreError,
        OSError,
        ValueError,
    ) as exc:  # the store, a split, a checkpoint, the disk
        _fail(str(exc), EXIT_IO)
    except TrainingError as exc:
        _fail(str(exc), EXIT_TRAIN if exc.kind == "non_finite" else EXIT_IO)
    if int(os.environ.get("RANK", "0")) != 0:
        return  # under torchrun rank 0 reports; the other ranks' summaries know no validation
    _print_summary(summary, as_json)


def _print_summary(summary: dict[str, Any], as_json: bool) -> None:
    """One line (or, with --json, the summary as JSON): epochs, steps, time, the best val top-1."""
    if as_json:
        print_json(summary)
        return
    b = summary["best"]
    best = (
        f"best val top-1 {100 * b['value']:.1f} % at epoch {b['epoch']}"
        if b.get("value") is not None
        else "no val split"
    )
    click.echo(
        f"done: {summary['epochs']} epochs, {summary['steps']} steps in {summary['seconds']:.0f} s; {best}; "
        f"checkpoints in {summary['out']}"
    )


COMMANDS = [train_cmd]
