"""The ``gknet`` command: thin click wrappers over gknet.

Exit codes: 0 success; 2 usage error; 3 an input could not be used (missing or unreadable store,
checkpoint or image, empty split); 4 training stopped (NaN / inf loss).
"""

from __future__ import annotations

import json
import os
import sys

import click

from .common import dumps as _dumps
from .common import guard_folder, guard_outputs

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


@cli.command("eval")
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
    help="Write per-sample results as JSON lines (--checkpoint; default: CHECKPOINT_DIR/eval-SPLIT.jsonl).",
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
    "--json", "as_json", is_flag=True, help="Print the report as one JSON object (per-sample rows included)."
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
        )
        return
    split = split or "all"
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
    if as_json:
        click.echo(_dumps(rep, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"oracle evaluation of {store_path} ({split})", show_header=False)
    for a, b in [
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
    ]:
        t.add_row(a, b)
    Console().print(t)


def _sample_rows(rep: dict) -> list[tuple[str, str]]:
    """Table rows that say how many images the accuracies are over, and which could not be evaluated."""
    unusable = rep["unusable"]
    if not unusable:
        return [("samples", str(rep["samples"]))]
    names = ", ".join(u["key"] for u in unusable[:10]) + (
        f" ... and {len(unusable) - 10} more" if len(unusable) > 10 else ""
    )
    return [
        (
            "samples",
            f"{rep['samples']} of the {rep['selected']} selected: the accuracies below are over these {rep['samples']}",
        ),
        (
            "could not be evaluated",
            f"{len(unusable)}, left out of the accuracies: {names} (first reason: {unusable[0]['reason']})",
        ),
    ]


def _device(name: str) -> torch.device:  # noqa: F821
    from gknet.device import DeviceError, resolve_device

    try:
        return resolve_device(name)
    except DeviceError as exc:
        _fail(str(exc), EXIT_USAGE)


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
) -> None:
    from pathlib import Path

    from gkdata.outputs import atomic_write, dumps
    from gkdata.store import StoreError
    from gknet.checkpoint import CheckpointError
    from gknet.checkpoint_eval import evaluate_checkpoint

    out = Path(per_sample) if per_sample else Path(checkpoint).parent / f"eval-{split}.jsonl"
    guard_outputs(
        "gknet",
        [("--per-sample", out)],
        [("the checkpoint", checkpoint), ("the store", store_path)],
        stores=[store_path],
    )
    guard_folder("gknet", "--per-sample", out)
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
        )
    except (CheckpointError, StoreError, ValueError, KeyError) as exc:
        _fail(str(exc).strip("'\""), EXIT_IO)
    h, split = rep["height"], rep["split"]
    try:
        atomic_write(out, "".join(dumps(row) + "\n" for row in rep["per_sample"]))
    except OSError as exc:
        _fail(f"{out}: could not write the per-sample results: {exc}", EXIT_IO)
    rep["per_sample_file"] = str(out)
    if as_json:
        click.echo(dumps(rep, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{checkpoint} on {store_path} ({split})", show_header=False)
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
        ("fixed height h", f"{h:.2f} px ({rep['height_source']})"),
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
    rows.append(("per-sample results", str(out)))
    for a, b in rows:
        t.add_row(a, b)
    Console().print(t)


@cli.command("train")
@click.option(
    "--store",
    "store_path",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Training store: an AJD store (gkdata build-ajd) or a Cornell store. Splits are object-wise.",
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
@click.option("--epochs", default=None, type=click.IntRange(1, 100000), help="Epochs.  [default: 30]")
@click.option("--lr", default=None, type=float, help="Adam learning rate.  [default: 1.25e-4]")
@click.option(
    "--lr-steps", default=None, help="Epochs after which the lr drops 10x, comma-separated.  [default: 20,25]"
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

    Multi-process / multi-GPU: torchrun --nproc_per_node N -m cli.gknet_cli train ...
    """
    from dataclasses import fields

    from gkdata.store import StoreError
    from gknet.checkpoint import CheckpointError
    from gknet.train import TrainConfig, TrainingError, load_config, train

    settings: dict = {}
    if config_path:
        try:
            settings.update(load_config(config_path))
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
        "save_every": save_every,
        "out": out,
        "folds": folds,
        "fold": fold,
        "fold_mode": fold_mode,
    }
    settings.update({k: v for k, v in given.items() if v is not None})
    if lr_steps is not None:
        try:
            settings["lr_steps"] = [int(x) for x in lr_steps.split(",") if x.strip()]
        except ValueError:
            _fail(f"--lr-steps must be comma-separated epochs (value {lr_steps!r})", EXIT_USAGE)
    if no_augment:
        settings["augment"] = False
    if split_mode is not None:
        settings["image_wise_split"] = split_mode == "image"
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


@cli.command("predict")
@click.option(
    "--checkpoint",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Checkpoint to run.",
)
@click.argument("image", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option(
    "--depth",
    "depth_path",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Depth of the image: float TIFF in metres, 16-bit PNG in mm, or .npy in metres. Without it the "
    "depth channel is blank and the network (trained on RG-D) does worse.",
)
@click.option(
    "--top", default=5, show_default=True, type=click.IntRange(1, 100), help="Grasps to report, best first."
)
@click.option("--no-orientation-filter", is_flag=True, help="Switch the orientation filter off.")
@click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda.")
@click.option(
    "--save",
    "save",
    default=None,
    type=click.Path(dir_okay=False, path_type=str),
    help="Also write a rerun recording (.rrd) of the image with the predicted grasps and keypoints.",
)
@click.option(
    "--json", "as_json", is_flag=True, help="Print the grasps as JSON (schemas/prediction.schema.json)."
)
def predict_cmd(
    checkpoint: str,
    image: str,
    depth_path: str | None,
    top: int,
    no_orientation_filter: bool,
    device: str,
    save: str | None,
    as_json: bool,
) -> None:
    """Grasps for IMAGE from a checkpoint, in the image's pixels: (cx, cy, w, h, theta) with h the
    checkpoint's evaluation height, score, and the left / right keypoints behind each."""
    from gknet.checkpoint import CheckpointError
    from gknet.predict import PREDICTION_FORMAT, load_model, predict, read_depth, read_image

    guard_outputs(
        "gknet",
        [("--save", save)],
        [("the checkpoint", checkpoint), ("the image", image), ("the depth", depth_path)],
    )
    guard_folder("gknet", "--save", save)
    dev = _device(device)
    try:
        model, ck = load_model(checkpoint, dev)
        rgb = read_image(image)
        depth = read_depth(depth_path, rgb.shape[:2]) if depth_path else None
    except (CheckpointError, ValueError) as exc:
        _fail(str(exc), EXIT_IO)
    if depth is None:
        click.echo(
            "gknet: warning: no --depth; the depth channel is blank (the network was trained on RG-D)",
            err=True,
        )
    res = predict(model, ck, rgb, depth, top=top, orientation_filter=not no_orientation_filter, device=dev)
    doc = {
        "format": PREDICTION_FORMAT,
        "format_version": "1.0",
        "image": image,
        "depth": depth_path,
        "checkpoint": checkpoint,
        "image_size": [int(rgb.shape[1]), int(rgb.shape[0])],
        **res,
    }
    if save:
        from gkdata.outputs import atomic_path

        try:
            with atomic_path(save) as tmp:
                _save_prediction(str(tmp), rgb, depth, res)
        except OSError as exc:
            _fail(f"{save}: cannot write the recording ({exc.strerror or exc})", EXIT_IO)
        doc["recording"] = save
    if as_json:
        click.echo(_dumps(doc, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{image}: {len(res['grasps'])} grasps ({res['seconds'] * 1e3:.0f} ms)")
    for c in ("#", "cx", "cy", "w", "h", "theta (deg)", "score"):
        t.add_column(c, justify="right")
    import math

    for i, (g, sc) in enumerate(zip(res["grasps"], res["scores"])):
        t.add_row(
            str(i + 1),
            f"{g[0]:.1f}",
            f"{g[1]:.1f}",
            f"{g[2]:.1f}",
            f"{g[3]:.1f}",
            f"{math.degrees(g[4]):.1f}",
            f"{sc:.3f}",
        )
    Console().print(t)
    if save:
        click.echo(f"wrote {save} (open it with: rerun {save})")


def _save_prediction(path: str, rgb: np.ndarray, depth: np.ndarray | None, res: dict) -> None:  # noqa: F821
    import numpy as np
    import rerun as rr

    from gkdata.geometry import grasps_to_corners

    rec = rr.RecordingStream("gknet-predict", recording_id=f"predict/{path}")
    rec.save(path)
    rec.log("predict/rgb", rr.Image(rgb, color_model="RGB"), static=True)
    if depth is not None:
        rec.log("predict/depth", rr.DepthImage(np.nan_to_num(depth, nan=0.0), meter=1.0), static=True)
    g = np.asarray(res["grasps"], np.float32).reshape(-1, 5)
    c = grasps_to_corners(g)
    strips = np.concatenate([c, c[:, :1]], axis=1)
    rec.log(
        "predict/grasps",
        rr.LineStrips2D(
            strips,
            labels=[f"{i + 1}: {s:.2f}" for i, s in enumerate(res["scores"])],
            colors=[(255, 220, 0)] * len(g),
        ),
        static=True,
    )
    rec.log(
        "predict/keypoints/lm",
        rr.Points2D(np.asarray(res["lm"]).reshape(-1, 2), colors=(255, 0, 0), radii=3.0),
        static=True,
    )
    rec.log(
        "predict/keypoints/rm",
        rr.Points2D(np.asarray(res["rm"]).reshape(-1, 2), colors=(0, 0, 255), radii=3.0),
        static=True,
    )
    rec.flush()
    rec.disconnect()


@cli.command("import-official")
@click.argument("checkpoint", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option(
    "--arch",
    required=True,
    type=click.Choice(["dla34", "resnet18", "resnet50", "vgg16", "alexnet", "hg52", "hg104"]),
    help="The release network the file holds (its name: model_ARCH_DATASET.pth).",
)
@click.option(
    "--dataset",
    required=True,
    type=click.Choice(["ajd", "cornell"]),
    help="What it was trained on: ajd (36 classes, input 512) or cornell (18 classes, input 256).",
)
@click.option(
    "-o",
    "--out",
    "out",
    required=True,
    type=click.Path(dir_okay=False, path_type=str),
    help="The gknet checkpoint to write (for gknet eval / predict / pick).",
)
@click.option(
    "--depth-range",
    "depth_range",
    default=None,
    help="NEAR,FAR metres: scale depth linearly over this range into the depth channel instead of "
    "per image (min to max).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the report as one JSON object.")
def import_official_cmd(
    checkpoint: str, arch: str, dataset: str, out: str, depth_range: str | None, as_json: bool
) -> None:
    """Turn a checkpoint of the GKNet release (ivalab/GraspKpNet: model_{dla34,resnet18,resnet50,vgg16,
    alexnet,hg52,hg104}_{ajd,cornell}.pth) into a gknet checkpoint with the release's test-time input
    (size, letterbox, channel order, mean / std) and fixed grasp height. Every tensor must match the
    network exactly: anything missing, extra or of the wrong shape is refused (exit 3) and nothing is written.
    """
    from gknet.models.release_import import import_release_checkpoint

    rng = None
    if depth_range is not None:
        try:
            rng = tuple(float(x) for x in depth_range.split(","))
            assert len(rng) == 2
        except (ValueError, AssertionError):
            _fail(f"--depth-range must be NEAR,FAR metres (value {depth_range!r})", EXIT_USAGE)
    guard_outputs("gknet", [("-o", out)], [("the release checkpoint", checkpoint)])
    guard_folder("gknet", "-o", out)
    try:
        rep = import_release_checkpoint(checkpoint, arch=arch, dataset=dataset, out=out, depth_range=rng)
    except (ValueError, OSError) as exc:
        _fail(str(exc), EXIT_IO)
    if as_json:
        click.echo(_dumps(rep))
        return
    dropped = f", {len(rep['dropped'])} never-used release tensors dropped" if rep["dropped"] else ""
    click.echo(
        f"{out}: {arch} ({dataset}, epoch {rep['epoch']}), {rep['tensors']} tensors{dropped}; "
        f"orientation channels mapped (release channel j -> class {'(j + 1) mod 36' if dataset == 'ajd' else '17 - j'}); "
        f"input {rep['input_size']} px, channels {rep['preprocess']['channels']}, height {rep['height']} px"
    )


@cli.command("archs")
@click.option("--json", "as_json", is_flag=True, help="Print the table as a JSON list of objects.")
def archs_cmd(as_json: bool) -> None:
    """List the networks --arch accepts, with their parameter counts.

    Per network: the whole network for AJD (36 classes) and Cornell (18), and the backbone as the
    paper's backbone table counts it (the ImageNet classifier network: 15.74M for DLA-34), beside
    the paper's figure where it gives one. Takes a few seconds: every network is built.
    """
    from gknet.models import arch_table

    rows = arch_table()
    if as_json:
        click.echo(json.dumps(rows, indent=1))
        return
    click.echo(
        f"{'arch':<15} {'release':<7} {'total AJD':>12} {'total Cornell':>14} {'backbone':>12} {'paper':>7}  description"
    )
    for r in rows:
        paper = f"{r['paper_backbone'] / 1e6:.2f}M" if r["paper_backbone"] else "-"
        click.echo(
            f"{r['arch']:<15} {'yes' if r['release'] else 'no':<7} {r['total_ajd']:>12,} {r['total_cornell']:>14,} "
            f"{r['backbone']:>12,} {paper:>7}  {r['description']}"
        )


from .pick_cli import COMMANDS as _PICK_COMMANDS  # noqa: E402  (pick)

for _command in _PICK_COMMANDS:
    cli.add_command(_command)


def main() -> None:
    cli(prog_name="gknet")


if __name__ == "__main__":
    main()
