"""``gknet train``: GKNet training on a gkdata store (the paper's section "Training").

Adam at ``lr`` (1.25e-4), dropped 10x at the ``lr_steps`` epochs (20, 25 of 30), batch size 8, the
loss of :func:`gknet.losses.gknet_loss` (focal on lm / rm / ct, pull / push, offsets; weights 1).
Input RG-D from :mod:`gknet.data`, whitened with the mean and std of the training split (computed
once, saved in every checkpoint). Splits are object-wise (:func:`gknet.data.split_keys`); the
model kept as ``best.pt`` is the best on **val** (top-1 with the orientation filter; ties go to the
later epoch), never on test.

Outputs in ``out`` (``runs/NAME``)::

    config.json        the resolved configuration
    last.pt            the latest checkpoint (every epoch, and every ``save_every`` steps)
    best.pt            the checkpoint with the best val top-1 so far
    steps.csv          per optimizer step: epoch, step, lr, loss parts, seconds
    epochs.csv         per epoch: train loss means, val accuracies, seconds
    metrics-N.rrd      the same as rerun scalars (one file per (re)start; open them together)
    summary.json       the final summary

Resume (``resume=True``) reads ``last.pt`` and continues with the same model, optimizer,
scheduler, RNG state and data order: the sampler's order is a function of (seed, epoch) and
augmentation of (seed, epoch, index), so skipping the batches already done reproduces the run an
uninterrupted process would have made. Rows of the CSVs after the checkpoint are dropped first.

A NaN or inf loss stops training with :class:`TrainingError` naming the step and the loss parts;
nothing is saved after it, so ``last.pt`` stays the last good state.

Multi-GPU / multi-process: run under ``torchrun --nproc_per_node N``; each rank gets its share
of every epoch (DistributedSampler), gradients are averaged by DistributedDataParallel (gloo on
CPU, nccl on CUDA), and only rank 0 validates and writes.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch

from gkdata.outputs import atomic_write, dumps

__all__ = ["TrainConfig", "TrainingError", "train", "load_config", "TARGET_KEYS"]

#: batch fields the loss reads
TARGET_KEYS = (
    "lm",
    "rm",
    "ct",
    "lm_offset",
    "rm_offset",
    "ct_offset",
    "lm_index",
    "rm_index",
    "ct_index",
    "mask",
)

PRESET_DEFAULTS = {
    "cornell": {"num_classes": 18, "input_size": 256, "max_grasps": 32},
    "ajd": {"num_classes": 36, "input_size": 512, "max_grasps": 128},
}


class TrainingError(Exception):
    """Training cannot go on (NaN loss, incompatible resume, unusable store or output folder)."""


@dataclass
class TrainConfig:
    """Everything a training run depends on (``gknet train --help`` explains each).

    ``preset`` (cornell / ajd) comes from the store's source when not given, and sets the default
    ``num_classes``, ``input_size`` and ``max_grasps``; decoder thresholds for validation are the
    preset's (:data:`gknet.decode.PRESETS`).
    """

    store: str = ""
    out: str = "runs/gknet"
    arch: str = "dla34"
    width: float | None = None
    non_local: bool = True
    preset: str | None = None
    num_classes: int | None = None
    input_size: int | None = None
    max_grasps: int | None = None
    radius: str = "corrected"
    epochs: int = 30
    lr: float = 1.25e-4
    lr_steps: list[int] = field(default_factory=lambda: [20, 25])
    batch_size: int = 8
    device: str = "auto"
    amp: bool = False
    workers: int = 0
    seed: int = 0
    augment: bool = True
    aug_scale: list[float] = field(default_factory=lambda: [0.6, 1.3])
    aug_shift: float = 0.25
    aug_rotate: float = 0.0
    aug_flip: float = 0.0
    init: str | None = None
    init_partial: bool = False
    save_every: int = 0
    val_every: int = 1
    val_batch_size: int = 4
    depth_array: str = "depth"
    train_split: str = "train"
    val_split: str = "val"
    image_wise_split: bool = False
    folds: int = 0
    fold: int = 0
    fold_mode: str = "image"

    def resolved(self, source: str) -> TrainConfig:
        """A copy with the preset and its defaults filled in from the store's ``source``."""
        preset = self.preset or ("cornell" if source == "cornell" else "ajd")
        if preset not in PRESET_DEFAULTS:
            raise ValueError(f"preset must be cornell or ajd, got {preset!r}")
        d = PRESET_DEFAULTS[preset]
        return replace(
            self,
            preset=preset,
            num_classes=self.num_classes or d["num_classes"],
            input_size=self.input_size or d["input_size"],
            max_grasps=self.max_grasps or d["max_grasps"],
        )

    def check(self) -> None:
        if not self.store:
            raise ValueError("a store is needed (--store)")
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or not math.isfinite(self.lr):
            raise ValueError(
                f"epochs and batch size must be >= 1 and lr > 0 (got {self.epochs}, {self.batch_size}, {self.lr})"
            )
        if self.input_size is not None and self.input_size % 32:
            raise ValueError(f"input size must be a multiple of 32, got {self.input_size}")
        if any(s < 1 for s in self.lr_steps) or sorted(self.lr_steps) != list(self.lr_steps):
            raise ValueError(f"lr steps must be increasing epochs >= 1, got {self.lr_steps}")
        for name in ("train_split", "val_split"):
            if getattr(self, name) not in ("train", "val", "test", "all"):
                raise ValueError(f"{name} must be train, val, test or all, got {getattr(self, name)!r}")
        if self.folds and (
            self.folds < 2 or not 0 <= self.fold < self.folds or self.fold_mode not in ("image", "object")
        ):
            raise ValueError(
                f"k-fold needs folds >= 2, 0 <= fold < folds and fold_mode image or object "
                f"(got {self.folds}, {self.fold}, {self.fold_mode!r})"
            )
        if self.val_split == "test":
            raise ValueError(
                "val_split 'test' would select checkpoints on the test split; use val (or all for overfit checks)"
            )
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")
        for name, low in (
            ("val_every", 1),
            ("val_batch_size", 1),
            ("save_every", 0),
            ("workers", 0),
            ("seed", 0),
        ):
            if getattr(self, name) < low:
                raise ValueError(f"{name} must be >= {low}, got {getattr(self, name)}")
        if len(self.aug_scale) != 2 or not 0 < self.aug_scale[0] <= self.aug_scale[1]:
            raise ValueError(f"aug_scale must be [low, high] with 0 < low <= high, got {self.aug_scale}")
        if not (self.aug_shift >= 0 and 0 <= self.aug_flip <= 1 and self.aug_rotate >= 0):
            raise ValueError(
                f"aug_shift and aug_rotate must be >= 0 and aug_flip in [0, 1] "
                f"(got {self.aug_shift}, {self.aug_rotate}, {self.aug_flip})"
            )
        if self.depth_array not in ("depth", "stereo_depth"):
            raise ValueError(f"depth_array must be depth or stereo_depth, got {self.depth_array!r}")
        from gkdata.render import RenderSettings
        from gknet.models import ARCHS

        if self.arch not in ARCHS:
            raise ValueError(f"unknown arch {self.arch!r}; known: {', '.join(ARCHS)}")
        RenderSettings((32, 32), 1, 4, self.radius)  # raises ValueError naming a bad radius rule


# the types a config file may give each TrainConfig field (ints are accepted where floats are)
_FIELD_TYPES: dict[str, tuple[type, ...]] = {
    "str": (str,),
    "int": (int,),
    "float": (int, float),
    "bool": (bool,),
    "float | None": (int, float, type(None)),
    "int | None": (int, type(None)),
    "str | None": (str, type(None)),
    "list[int]": (list,),
    "list[float]": (list,),
}


def _check_types(data: dict[str, Any], where: str) -> None:
    for f in fields(TrainConfig):
        if f.name not in data:
            continue
        v = data[f.name]
        want = _FIELD_TYPES[str(f.type)]
        ok = isinstance(v, want) and not (isinstance(v, bool) and bool not in want)
        if ok and str(f.type).startswith("list["):
            elem = (int,) if f.type == "list[int]" else (int, float)
            ok = all(isinstance(x, elem) and not isinstance(x, bool) for x in v)
        if not ok:
            raise ValueError(f"{where}: setting {f.name!r} must be {f.type}, got {type(v).__name__} {v!r}")


def fold_keys(cfg: TrainConfig | dict[str, Any], part: str) -> list[str]:
    """The keys of ``part`` (train / val / test) of the k-fold split a config asks for
    (:func:`gkdata.splits.kfold_split`; Cornell's image-wise or object-wise protocol)."""
    from gkdata.splits import kfold_keys
    from gkdata.store import open_store

    c = asdict(cfg) if isinstance(cfg, TrainConfig) else cfg
    s = open_store(c["store"])
    try:
        objs = [(k, s.object_id(k)) for k in s.keys]
    finally:
        s.close()
    objs = [(k, None if o is None else str(o)) for k, o in objs]
    return kfold_keys(objs, int(c["folds"]), int(c["fold"]), object_wise=c["fold_mode"] == "object")[part]


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A config file (JSON, or TOML by its ``.toml`` suffix) -> a dict of :class:`TrainConfig` fields.

    Raises ValueError naming the file and the unknown key or bad value."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ValueError(f"{p}: cannot read the config ({exc.strerror or exc})") from None
    try:
        if p.suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except Exception as exc:
        raise ValueError(f"{p}: not valid {'TOML' if p.suffix == '.toml' else 'JSON'} ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{p}: the config must be an object of settings")
    names = {f.name for f in fields(TrainConfig)}
    for k in data:
        if k not in names:
            raise ValueError(f"{p}: unknown setting {k!r}; known: {', '.join(sorted(names))}")
    _check_types(data, str(p))
    return data


# --------------------------------------------------------------------------------------------
# process group
# --------------------------------------------------------------------------------------------


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_kind: str) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return _Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def _device(cfg: TrainConfig, d: _Dist) -> torch.device:
    if cfg.device == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    else:
        kind = cfg.device
    if kind.startswith("cuda"):
        if not torch.cuda.is_available():
            raise TrainingError("--device cuda asked for, but torch sees no CUDA device")
        return torch.device(f"cuda:{d.local_rank}" if kind == "cuda" else kind)
    return torch.device("cpu")


# --------------------------------------------------------------------------------------------
# logs
# --------------------------------------------------------------------------------------------


STEP_FIELDS = [
    "epoch",
    "step",
    "lr",
    "total",
    "focal_lm",
    "focal_rm",
    "focal_ct",
    "pull",
    "push",
    "offset_lm",
    "offset_rm",
    "seconds",
]
EPOCH_FIELDS = [
    "epoch",
    "steps",
    "lr",
    "train_loss",
    "val_top1",
    "val_top5",
    "val_top1_no_filter",
    "val_top5_no_filter",
    "val_samples",
    "seconds",
    "best",
]


class _Csv:
    """An append-only CSV with a header; rows after a resume point are cut first."""

    def __init__(self, path: Path, names: list[str], *, keep: Callable[[dict[str, str]], bool] | None = None):
        self.path = path
        self.names = names
        rows: list[dict[str, str]] = []
        if path.exists() and keep is not None:
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if keep(r)]
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, names)
            w.writeheader()
            w.writerows(rows)
        self._f = open(path, "a", newline="")
        self._w = csv.DictWriter(self._f, names, extrasaction="ignore")

    def write(self, row: dict[str, Any]) -> None:
        self._w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        self._f.flush()

    def close(self) -> None:
        self._f.close()


class _Scalars:
    """Rerun scalars under ``train/...`` and ``val/...``, saved to an .rrd (rank 0 only)."""

    def __init__(self, path: Path, recording_id: str):
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream("gknet-train", recording_id=recording_id)
        self.rec.save(str(path))

    def log(self, step: int, values: dict[str, float], prefix: str) -> None:
        self.rec.set_time("step", sequence=int(step))
        for k, v in values.items():
            if isinstance(v, (int, float)) and math.isfinite(v):
                self.rec.log(f"{prefix}/{k}", self.rr.Scalars(float(v)))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


# --------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------


class _Skip(torch.utils.data.Sampler):
    """An epoch sampler that leaves out its first ``skip`` items (resume in the middle of an epoch)."""

    def __init__(self, inner: Any):
        self.inner = inner
        self.skip = 0

    def set_epoch(self, epoch: int) -> None:
        self.inner.set_epoch(epoch)

    def __len__(self) -> int:
        return max(0, len(self.inner) - self.skip)

    def __iter__(self) -> Iterator[Any]:
        for i, x in enumerate(self.inner):
            if i >= self.skip:
                yield x


def _loader(ds: Any, cfg: TrainConfig, d: _Dist) -> torch.utils.data.DataLoader:
    from gknet.data import EpochSampler, collate, worker_init

    sampler = _Skip(
        EpochSampler(
            ds,
            shuffle=True,
            seed=cfg.seed,
            distributed=d.world > 1,
            num_replicas=d.world if d.world > 1 else None,
            rank=d.rank if d.world > 1 else None,
        )
    )
    g = torch.Generator()
    g.manual_seed(cfg.seed)
    # forkserver, not fork: a forked worker inherits OpenCV's and OpenMP's thread pools mid-state and
    # can deadlock on its first cv2 call (seen here: pthread_cond_destroy in cv2.setNumThreads)
    kw: dict[str, Any] = (
        {
            "persistent_workers": True,
            "prefetch_factor": 4,
            "multiprocessing_context": torch.multiprocessing.get_context("forkserver"),
        }
        if cfg.workers > 0
        else {}
    )
    return torch.utils.data.DataLoader(
        ds,
        batch_size=cfg.batch_size,
        sampler=sampler,
        num_workers=cfg.workers,
        collate_fn=collate,
        worker_init_fn=worker_init,
        generator=g,
        **kw,
    )


def _rng_state() -> dict[str, Any]:
    st: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict[str, Any]) -> None:
    torch.set_rng_state(st["torch"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def _check_resume(old: dict[str, Any], new: TrainConfig) -> TrainConfig:
    """The run's config on resume: the checkpoint's, with only ``epochs``, ``workers``,
    ``device``, ``save_every`` and ``val_batch_size`` taken from the new command line."""
    merged = TrainConfig(**old)
    for k in ("epochs", "workers", "device", "save_every", "val_batch_size"):
        setattr(merged, k, getattr(new, k))
    return merged


def train(
    cfg: TrainConfig,
    *,
    resume: bool = False,
    say: Callable[[str], None] = print,
    progress: bool = True,
    stop_after_steps: int | None = None,
    max_seconds: float | None = None,
) -> dict[str, Any]:
    """Train GKNet as configured; returns the summary (also ``out/summary.json``).

    Args:
        cfg: the configuration (``store`` required).
        resume: continue from ``out/last.pt``.
        say: where progress lines go (rank 0).
        progress: show a rich progress bar on a terminal.
        stop_after_steps: stop (after saving) once this many optimizer steps are done in total
            (tests and quick experiments; the run can then be resumed).
        max_seconds: stop at the end of the first epoch that ends after this many seconds of
            training (a time budget; the run can be resumed with more epochs).

    Raises:
        TrainingError: NaN / inf loss, nothing to train on, a resume that does not match, an
            output folder holding another run.
    """
    from gkdata.store import open_store
    from gknet.checkpoint import load_checkpoint, save_checkpoint
    from gknet.data import AugmentOptions, GraspDataset, Normalization, compute_normalization
    from gknet.decode import PRESETS
    from gknet.evaluate import evaluate_model, mean_height
    from gknet.losses import gknet_loss
    from gknet.models import build_model, count_parameters, load_init_weights

    t_start = time.perf_counter()
    out = Path(cfg.out)
    last_path, best_path = out / "last.pt", out / "best.pt"
    ck: dict[str, Any] | None = None
    if resume:
        if not last_path.exists():
            raise TrainingError(f"{last_path}: nothing to resume (no checkpoint); start without --resume")
        ck = load_checkpoint(last_path)
        cfg = _check_resume(ck["config"], cfg)
    elif last_path.exists():
        raise TrainingError(
            f"{out} already holds a run ({last_path}); pass --resume to continue it or choose another --out"
        )
    cfg.check()
    d = _init_distributed(
        "cuda"
        if cfg.device.startswith("cuda") or (cfg.device == "auto" and torch.cuda.is_available())
        else "cpu"
    )
    device = _device(cfg, d)
    store = open_store(cfg.store)
    source = store.source
    store.close()
    cfg = cfg.resolved(source)
    assert cfg.num_classes and cfg.input_size and cfg.max_grasps and cfg.preset
    params = replace(PRESETS[cfg.preset], num_classes=cfg.num_classes)

    aug = AugmentOptions(
        scale=(float(cfg.aug_scale[0]), float(cfg.aug_scale[1])),
        shift=cfg.aug_shift,
        rotation=(-float(cfg.aug_rotate), float(cfg.aug_rotate)),
        flip=cfg.aug_flip,
    )
    common = dict(
        input_size=cfg.input_size,
        num_classes=cfg.num_classes,
        radius=cfg.radius,
        max_grasps=cfg.max_grasps,
        depth_array=cfg.depth_array,
        image_wise_split=cfg.image_wise_split,
    )
    train_split = None if cfg.train_split == "all" else cfg.train_split
    val_split = None if cfg.val_split == "all" else cfg.val_split
    train_keys = val_keys = None
    if cfg.folds:
        train_keys, val_keys = fold_keys(cfg, "train"), fold_keys(cfg, "val")
        train_split = val_split = None
    probe = GraspDataset(cfg.store, train_keys, split=train_split, **common)
    if ck is not None:
        norm = Normalization.from_dict(ck["normalization"])
        height = float(ck["height"])
    else:
        norm = Normalization.coerce(
            compute_normalization(
                cfg.store, probe.keys, input_size=cfg.input_size, depth_array=cfg.depth_array, max_images=500
            )
        )
        s = open_store(cfg.store)
        height = mean_height(s, probe.keys)
        s.close()
    train_ds = GraspDataset(
        cfg.store,
        train_keys,
        split=train_split,
        augment=cfg.augment,
        aug=aug,
        norm=norm,
        seed=cfg.seed,
        **common,
    )
    try:
        val_ds: GraspDataset | None = (
            GraspDataset(cfg.store, val_keys, split=val_split, norm=norm, **common)
            if val_keys != []
            else None
        )
    except ValueError:
        val_ds = None  # an empty val split: no model selection possible, last == best
    arch = {"arch": cfg.arch, "num_classes": cfg.num_classes, "width": cfg.width, "non_local": cfg.non_local}
    torch.manual_seed(cfg.seed)  # the initial weights are a function of the seed (same on every rank)
    model = build_model(cfg.arch, cfg.num_classes, width=cfg.width, non_local=cfg.non_local).to(device)
    init_doc: dict[str, Any] | None = None
    if cfg.init and ck is None:
        rep = load_init_weights(model, cfg.init, partial=cfg.init_partial)
        init_doc = {
            "path": cfg.init,
            "partial": cfg.init_partial,
            "loaded": len(rep.loaded),
            "missing": rep.missing,
            "skipped": rep.skipped,
        }
        if d.main:
            say(f"init weights from {cfg.init}: {rep}")
            if rep.missing or rep.skipped:
                say("  left at their initial values: " + (", ".join(rep.missing) or "none"))
                say(
                    "  file tensors not used: "
                    + (", ".join(f"{k} ({why})" for k, why in rep.skipped.items()) or "none")
                )
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=list(cfg.lr_steps), gamma=0.1)
    epoch, step, batch_in_epoch = 0, 0, 0
    best: dict[str, Any] = {"metric": "val_top1", "value": None, "epoch": None}
    if ck is not None:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        _set_rng_state(ck["rng"])
        epoch, step, batch_in_epoch = int(ck["epoch"]), int(ck["step"]), int(ck.get("batch_in_epoch", 0))
        best = dict(ck.get("best", best))
    ddp_model: torch.nn.Module = model
    if d.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        ddp_model = DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    amp_dtype = (torch.bfloat16 if device.type == "cpu" else torch.float16) if cfg.amp else None
    scaler = torch.amp.GradScaler("cuda") if (cfg.amp and device.type == "cuda") else None

    if (
        d.main
    ):  # only once the data and the weights are known to be usable: a run that cannot start leaves nothing
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "config.json", dumps(asdict(cfg), indent=1))
    loader = _loader(train_ds, cfg, d)
    n_params = count_parameters(model)
    steps_csv = epochs_csv = scalars = None
    if d.main:
        steps_csv = _Csv(out / "steps.csv", STEP_FIELDS, keep=lambda r: int(r["step"]) <= step)
        epochs_csv = _Csv(out / "epochs.csv", EPOCH_FIELDS, keep=lambda r: int(r["epoch"]) <= epoch)
        seg = len(list(out.glob("metrics-*.rrd")))
        scalars = _Scalars(out / f"metrics-{seg}.rrd", recording_id=f"gknet-train/{out.name}")
        say(
            f"training {cfg.arch} ({n_params / 1e6:.2f}M parameters) on {cfg.store}: {len(train_ds)} train / "
            f"{len(val_ds) if val_ds else 0} val images, input {cfg.input_size}, {cfg.num_classes} classes, "
            f"device {device}{' x' + str(d.world) if d.world > 1 else ''}"
            + (f"; resuming at epoch {epoch + 1}, step {step}" if ck is not None else "")
        )

    def payload(ep: int, st: int, bie: int, metrics: dict[str, Any]) -> dict[str, Any]:
        return {
            "model": model.state_dict(),
            "arch": arch,
            "config": asdict(cfg),
            "normalization": norm.to_dict(),
            "input_size": cfg.input_size,
            "num_classes": cfg.num_classes,
            "stride": 4,
            "preset": cfg.preset,
            "height": height,
            "epoch": ep,
            "step": st,
            "batch_in_epoch": bie,
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "rng": _rng_state(),
            "metrics": metrics,
            "best": best,
            "parameters": n_params,
        }

    def barrier() -> None:
        if d.world > 1:
            import torch.distributed as dist

            dist.barrier()

    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = Console(stderr=True)
    bar = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[loss]}"),
        console=console,
        disable=not (progress and d.main and console.is_terminal),
    )
    last_metrics: dict[str, Any] = dict(ck.get("metrics", {})) if ck is not None else {}
    stopped = False
    try:
        with bar:
            while epoch < cfg.epochs and not stopped:
                loader.sampler.skip = batch_in_epoch * cfg.batch_size  # type: ignore[attr-defined]
                loader.sampler.set_epoch(epoch)  # type: ignore[attr-defined]
                train_ds.set_epoch(epoch)
                task = bar.add_task(
                    f"epoch {epoch + 1}/{cfg.epochs}",
                    total=len(loader) + batch_in_epoch,
                    completed=batch_in_epoch,
                    loss="",
                )
                t_epoch = time.perf_counter()
                losses: list[float] = []
                ddp_model.train()
                for batch in loader:
                    t_step = time.perf_counter()
                    x = batch["input"].to(device, non_blocking=True)
                    targets = {k: batch[k].to(device, non_blocking=True) for k in TARGET_KEYS}
                    if amp_dtype is not None:
                        with torch.autocast(device.type, dtype=amp_dtype):
                            outputs = ddp_model(x)
                        outputs = (
                            {k: v.float() for k, v in outputs.items()}
                            if isinstance(outputs, dict)
                            else [{k: v.float() for k, v in o.items()} for o in outputs]
                        )  # hg104: per stack
                    else:
                        outputs = ddp_model(x)
                    loss, parts = gknet_loss(outputs, targets)
                    if not math.isfinite(parts["total"]):
                        bad = ", ".join(f"{k} {v:.4g}" for k, v in parts.items())
                        raise TrainingError(
                            f"non-finite loss at epoch {epoch + 1}, step {step + 1} ({bad}); stopped. "
                            f"{last_path} holds the last good state (step {step}); lower --lr or check the data"
                        )
                    opt.zero_grad(set_to_none=True)
                    if scaler is not None:
                        scaler.scale(loss).backward()
                        scaler.step(opt)
                        scaler.update()
                    else:
                        loss.backward()
                        opt.step()
                    step += 1
                    batch_in_epoch += 1
                    losses.append(parts["total"])
                    lr = opt.param_groups[0]["lr"]
                    if d.main:
                        assert steps_csv is not None and scalars is not None
                        steps_csv.write(
                            {
                                "epoch": epoch + 1,
                                "step": step,
                                "lr": lr,
                                **parts,
                                "seconds": time.perf_counter() - t_step,
                            }
                        )
                        scalars.log(step, {**parts, "lr": lr}, "train")
                    bar.update(task, advance=1, loss=f"loss {parts['total']:.3f}")
                    if cfg.save_every and step % cfg.save_every == 0:
                        if d.main:
                            save_checkpoint(last_path, payload(epoch, step, batch_in_epoch, last_metrics))
                        barrier()
                    if stop_after_steps is not None and step >= stop_after_steps:
                        stopped = True
                        break
                bar.remove_task(task)
                n_batches = math.ceil(len(loader.sampler.inner) / cfg.batch_size)  # type: ignore[attr-defined]
                if batch_in_epoch < n_batches:  # stopped in the middle of the epoch: save where it stands
                    if d.main:
                        save_checkpoint(last_path, payload(epoch, step, batch_in_epoch, last_metrics))
                    barrier()
                    break
                sched.step()
                epoch += 1
                batch_in_epoch = 0
                metrics: dict[str, Any] = {
                    "epoch": epoch,
                    "steps": step,
                    "lr": opt.param_groups[0]["lr"],
                    "train_loss": sum(losses) / max(1, len(losses)),
                }
                is_best = False
                if d.main:
                    if val_ds is not None and (epoch % cfg.val_every == 0 or epoch == cfg.epochs):
                        ev = evaluate_model(
                            model,
                            val_ds,
                            params=params,
                            height=height,
                            device=device,
                            batch_size=cfg.val_batch_size,
                            amp_dtype=amp_dtype,
                        )
                        metrics.update(
                            {
                                "val_top1": ev["top1_accuracy"],
                                "val_top5": ev["top5_accuracy"],
                                "val_top1_no_filter": ev["top1_accuracy_no_filter"],
                                "val_top5_no_filter": ev["top5_accuracy_no_filter"],
                                "val_samples": ev["samples"],
                            }
                        )
                        # ties go to the later epoch: equally good on val and trained longer
                        if best["value"] is None or ev["top1_accuracy"] >= best["value"]:
                            best = {"metric": "val_top1", "value": ev["top1_accuracy"], "epoch": epoch}
                            is_best = True
                    elif val_ds is None:
                        best = {"metric": "last (no val split)", "value": None, "epoch": epoch}
                        is_best = True
                    metrics["seconds"] = time.perf_counter() - t_epoch
                    metrics["best"] = is_best
                    last_metrics = metrics
                    assert epochs_csv is not None and scalars is not None
                    epochs_csv.write(metrics)
                    scalars.log(
                        step,
                        {k: v for k, v in metrics.items() if k.startswith("val_") or k == "train_loss"},
                        "epoch",
                    )
                    ckp = payload(epoch, step, 0, metrics)
                    save_checkpoint(last_path, ckp)
                    if is_best:
                        save_checkpoint(best_path, ckp)
                    val = (
                        f", val top-1 {100 * metrics['val_top1']:.1f} % (no filter {100 * metrics['val_top1_no_filter']:.1f} %), "
                        f"top-5 {100 * metrics['val_top5']:.1f} %"
                        if "val_top1" in metrics
                        else ""
                    )
                    say(
                        f"epoch {epoch}/{cfg.epochs}: loss {metrics['train_loss']:.4f}{val} in {metrics['seconds']:.1f} s"
                        + ("  [best]" if is_best else "")
                    )
                barrier()
                if max_seconds is not None and time.perf_counter() - t_start > max_seconds:
                    break
    finally:
        for x in (steps_csv, epochs_csv, scalars):
            if x is not None:
                x.close()
    summary = {
        "out": str(out),
        "store": cfg.store,
        "arch": cfg.arch,
        "parameters": n_params,
        "epochs": epoch,
        "steps": step,
        "finished": epoch >= cfg.epochs,
        "best": best,
        "last": last_metrics,
        "device": str(device),
        "world_size": d.world,
        "seconds": round(time.perf_counter() - t_start, 2),
        "train_samples": len(train_ds),
        "val_samples": len(val_ds) if val_ds else 0,
    }
    if init_doc is not None:
        summary["init"] = init_doc
    if d.main:
        atomic_write(out / "summary.json", dumps(summary, indent=1))
    return summary
