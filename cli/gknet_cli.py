"""The ``gknet`` command: thin click wrappers over gknet.

Exit codes: 0 success; 2 usage error; 3 an input could not be used (missing or unreadable store,
checkpoint or image, empty split); 4 training stopped (NaN / inf loss).
"""

from __future__ import annotations

import os
import sys
from typing import Any

import click

from .common import device_or_exit
from .common import dumps as _dumps

EXIT_OK, EXIT_USAGE, EXIT_IO, EXIT_TRAIN = 0, 2, 3, 4


def _fail(message: str, code: int) -> None:
    click.echo(f"gknet: error: {message}", err=True)
    sys.exit(code)


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(package_name="gkdata-gknet", prog_name="gknet")
def cli() -> None:
    """gknet: train, evaluate and run GKNet, the grasp keypoint network (Xu, Chu and Vela).

    `gknet train` trains on a gkdata store (AJD or Cornell), `gknet eval` scores a checkpoint (or,
    with --oracle, the ground truth itself) on a split, `gknet predict` runs a checkpoint on an image.
    Exit codes: 0 success; 2 usage error; 3 an input could not be used; 4 training stopped (NaN loss).
    """


def _device(name: str) -> Any:
    return device_or_exit("gknet", name)


@cli.command("train")
@click.option(
    "--store",
    "store_path",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Training store: an AJD store (gkdata build-ajd) or a Cornell store. Splits are object-wise.",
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
    help="JSON or TOML file of settings (the names of gknet.train.TrainConfig); options given here override it.",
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
@click.option("--lr", default=None, type=float, help="Adam learning rate.  [default: 1.25e-4]")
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
    arch: str | None,
    width: float | None,
    epochs: int | None,
    lr: float | None,
    lr_steps: str | None,
    batch_size: int | None,
    input_size: int | None,
    device: str | None,
    amp: bool | None,
    workers: int | None,
    seed: int | None,
    no_augment: bool,
    init: str | None,
    init_partial: bool | None,
    init_layout: str | None,
    color_aug: bool | None,
    color_aug_depth: bool | None,
    split_mode: str | None,
    folds: int | None,
    fold: int | None,
    fold_mode: str | None,
    save_every: int | None,
    out: str | None,
    resume: bool,
    as_json: bool,
) -> None:
    """Train GKNet (Adam, step lr, the paper's losses) with per-step and per-epoch metrics to CSV and
    rerun, atomic checkpoints (last.pt, and best.pt selected on the val split, never on test).

    Multi-process / multi-GPU: torchrun --nproc_per_node N -m gkcli.gknet_cli train ...
    """
    from dataclasses import fields

    from gkdata.store import StoreError
    from gknet.checkpoint import CheckpointError
    from gknet.train import TrainConfig, TrainingError, load_config, train
    from gknet.training.recipes import compose_settings

    file_settings: dict = {}
    if config_path:
        try:
            file_settings.update(load_config(config_path))
        except ValueError as exc:
            _fail(str(exc), EXIT_USAGE)
    given = {
        "arch": arch,
        "width": width,
        "epochs": epochs,
        "lr": lr,
        "batch_size": batch_size,
        "input_size": input_size,
        "device": device,
        "amp": amp,
        "workers": workers,
        "seed": seed,
        "init": init,
        "init_partial": init_partial,
        "init_layout": init_layout,
        "color_aug": color_aug,
        "color_aug_depth": color_aug_depth,
        "save_every": save_every,
        "out": out,
        "folds": folds,
        "fold": fold,
        "fold_mode": fold_mode,
    }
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
        settings = compose_settings(recipe=recipe, config_file=file_settings, command_line=given)
    except ValueError as exc:  # an unknown or invalid recipe
        _fail(str(exc), EXIT_USAGE)
    settings["store"] = store_path
    known = {f.name for f in fields(TrainConfig)}
    try:
        cfg = TrainConfig(**{k: v for k, v in settings.items() if k in known})
        cfg.check()
    except (TypeError, ValueError) as exc:  # a bad option value or config file entry
        _fail(str(exc), EXIT_USAGE)
    if cfg.device.startswith("cuda"):
        _device(cfg.device)  # no CUDA: a usage error, as in eval / predict / pick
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
        _fail(str(exc), EXIT_TRAIN if "non-finite" in str(exc) else EXIT_IO)
    if int(os.environ.get("RANK", "0")) != 0:
        return  # under torchrun rank 0 reports; the other ranks' summaries know no validation
    if as_json:
        click.echo(_dumps(summary, indent=2))
    else:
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


from .cv_cli import COMMANDS as _CV_COMMANDS  # noqa: E402  (cv)
from .deploy_cli import COMMANDS as _DEPLOY_COMMANDS  # noqa: E402  (export)
from .eval_cli import COMMANDS as _EVAL_COMMANDS  # noqa: E402  (eval)
from .models_cli import COMMANDS as _MODEL_COMMANDS  # noqa: E402  (import-official, archs)
from .pick_cli import COMMANDS as _PICK_COMMANDS  # noqa: E402  (pick)
from .predict_cli import COMMANDS as _PREDICT_COMMANDS  # noqa: E402  (predict)
from .report_cli import COMMANDS as _REPORT_COMMANDS  # noqa: E402  (report)

for _command in (
    *_EVAL_COMMANDS,
    *_MODEL_COMMANDS,
    *_PICK_COMMANDS,
    *_PREDICT_COMMANDS,
    *_DEPLOY_COMMANDS,
    *_REPORT_COMMANDS,
    *_CV_COMMANDS,
):
    cli.add_command(_command)


def main() -> None:
    cli(prog_name="gknet")


if __name__ == "__main__":
    main()
