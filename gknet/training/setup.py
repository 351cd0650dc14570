"""The setting-up steps of a training run: the process group and device, the resume check, the
datasets (k-fold or named splits, whitening, grasp height), the network with its ``--init``
weights, the train loader (resumable in the middle of an epoch), RNG state and the progress bar.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from .config import TrainConfig, TrainingError, fold_keys

# --------------------------------------------------------------------------------------------
# process group
# --------------------------------------------------------------------------------------------


@dataclass
class DistContext:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_kind: str) -> DistContext:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def train_device(cfg: TrainConfig, d: DistContext) -> torch.device:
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


def make_loader(ds: Any, cfg: TrainConfig, d: DistContext) -> torch.utils.data.DataLoader:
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


def rng_snapshot() -> dict[str, Any]:
    st: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def restore_rng(st: dict[str, Any]) -> None:
    torch.set_rng_state(st["torch"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def _check_resume(old: dict[str, Any], new: TrainConfig) -> TrainConfig:
    """The run's config on resume: the checkpoint's, with only ``epochs``, ``workers``,
    ``device``, ``save_every`` and ``val_batch_size`` taken from the new command line."""
    merged = TrainConfig(**old)
    for k in ("epochs", "workers", "device", "save_every", "val_batch_size"):
        if getattr(new, k) is not None:  # epochs None: the run's own
            setattr(merged, k, getattr(new, k))
    return merged


# --------------------------------------------------------------------------------------------
# the steps of a run
# --------------------------------------------------------------------------------------------


def open_or_resume(cfg: TrainConfig, resume: bool) -> tuple[TrainConfig, dict[str, Any] | None]:
    """The run's config and, on resume, the checkpoint it continues (``out/last.pt``); refuses an
    output folder that already holds a run unless resuming."""
    from gknet.checkpoint import load_checkpoint

    last_path = Path(cfg.out) / "last.pt"
    if resume:
        if not last_path.exists():
            raise TrainingError(f"{last_path}: nothing to resume (no checkpoint); start without --resume")
        ck = load_checkpoint(last_path)
        return _check_resume(ck["config"], cfg), ck
    if last_path.exists():
        raise TrainingError(
            f"{Path(cfg.out)} already holds a run ({last_path}); pass --resume to continue it or choose another --out"
        )
    return cfg, None


def device_kind_of(cfg: TrainConfig) -> str:
    wants_cuda = cfg.device.startswith("cuda") or (cfg.device == "auto" and torch.cuda.is_available())
    return "cuda" if wants_cuda else "cpu"


def store_source_of(path: str) -> str:
    from gkdata.store import open_store

    store = open_store(path)
    try:
        return store.source
    finally:
        store.close()


@dataclass
class RunData:
    """The datasets of a run and what the checkpoints record about the input."""

    train: Any  # GraspDataset
    val: Any | None  # GraspDataset, None without a val split
    norm: Any  # Normalization
    height: float
    input_height: float | None = None  # the mean h in network-input pixels (gknet.predict.input_height)


def build_datasets(cfg: TrainConfig, ck: dict[str, Any] | None) -> RunData:
    """The train and val datasets (a split file's keys, k-fold keys or named splits), the whitening (the checkpoint's
    on resume, else the training images') and the mean grasp height used at validation."""
    from gkdata.store import open_store
    from gknet.data import AugmentOptions, ColorOptions, GraspDataset, Normalization, compute_normalization
    from gknet.evaluate import mean_height
    from gknet.predict import mean_input_height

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
    if cfg.folds or cfg.split_file:  # the k-fold split's, or the split file's, keys exactly
        train_keys, val_keys = fold_keys(cfg, "train"), fold_keys(cfg, "val")
        train_split = val_split = None
    probe = GraspDataset(cfg.store, train_keys, split=train_split, **common)
    if ck is not None:
        norm = Normalization.from_dict(ck["normalization"])
        height = float(ck["height"])
        input_h = ck.get("input_height")
    else:
        norm = Normalization.coerce(
            compute_normalization(
                cfg.store, probe.keys, input_size=cfg.input_size, depth_array=cfg.depth_array, max_images=500
            )
        )
        s = open_store(cfg.store)
        height = mean_height(s, probe.keys)
        input_h = mean_input_height(s, probe.keys, cfg.input_size)
        s.close()
    train_ds = GraspDataset(
        cfg.store,
        train_keys,
        split=train_split,
        augment=cfg.augment,
        aug=aug,
        norm=norm,
        seed=cfg.seed,
        color=ColorOptions(depth=cfg.color_aug_depth) if cfg.color_aug else None,
        **common,
    )
    try:
        val_ds = (
            GraspDataset(cfg.store, val_keys, split=val_split, norm=norm, **common)
            if val_keys != []
            else None
        )
    except ValueError:
        val_ds = None  # an empty val split: no model selection possible, last == best
    return RunData(train_ds, val_ds, norm, height, input_h)


def build_run_model(
    cfg: TrainConfig, device: torch.device, resuming: bool, say: Callable[[str], None] | None
) -> tuple[torch.nn.Module, dict[str, Any] | None]:
    """The network (its initial weights a function of the seed, the same on every rank), with
    ``cfg.init``'s weights loaded unless resuming; the init's record for the summary (or None).
    ``say``: where the init report goes (None: not on this rank)."""
    from gknet.models import build_model

    torch.manual_seed(cfg.seed)
    model = build_model(cfg.arch, cfg.num_classes, width=cfg.width, non_local=cfg.non_local).to(device)
    if not cfg.init or resuming:
        return model, None
    return model, _load_init(model, cfg, say)


def _load_init(model: torch.nn.Module, cfg: TrainConfig, say: Callable[[str], None] | None) -> dict[str, Any]:
    """``cfg.init`` into ``model``: by its key layout when it has a known one (or ``init_layout``
    names it; :mod:`gknet.models.init_layouts`), else complete or refused unless ``init_partial``
    (:func:`gknet.models.load_init_weights`). Returns the summary's ``init`` record."""
    from gknet.models import ARCHS, load_init_weights
    from gknet.models.init_layouts import detect_layout, init_from_layout
    from gknet.models.loading import read_weights

    assert cfg.init is not None
    state = read_weights(cfg.init)
    layout = cfg.init_layout or detect_layout(state)
    if layout is not None:
        spec = ARCHS[cfg.arch]
        lrep = init_from_layout(model, state, layout, family=spec.family, release=spec.release, path=cfg.init)
        if say is not None:
            for line in lrep.lines():
                say(line)
        return {
            "path": cfg.init,
            "partial": cfg.init_partial,
            "layout": layout,
            "loaded": len(lrep.loaded),
            "loaded_parts": lrep.loaded_parts(),
            "missing": lrep.new,
            "skipped": lrep.unused,
        }
    rep = load_init_weights(model, cfg.init, partial=cfg.init_partial)
    if say is not None:
        say(f"init weights from {cfg.init}: {rep}")
        if rep.missing or rep.skipped:
            say("  left at their initial values: " + (", ".join(rep.missing) or "none"))
            say(
                "  file tensors not used: "
                + (", ".join(f"{k} ({why})" for k, why in rep.skipped.items()) or "none")
            )
    return {
        "path": cfg.init,
        "partial": cfg.init_partial,
        "loaded": len(rep.loaded),
        "missing": rep.missing,
        "skipped": rep.skipped,
    }


def make_progress_bar(enabled: bool) -> Any:
    """A rich progress bar on stderr (epoch, batches, times, loss), disabled off a terminal."""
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
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[loss]}"),
        console=console,
        disable=not (enabled and console.is_terminal),
    )
