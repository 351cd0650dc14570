"""One training run: :class:`_Run` holds its state (model, optimizer, scheduler, counters, best,
logs) and its steps; :func:`train` strings the steps together (the behaviour is documented in
:mod:`gknet.training`)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch

from gkdata.outputs import atomic_write, dumps
from gknet.losses import TARGET_KEYS  # the batch fields the loss reads

from .config import TrainConfig, TrainingError
from .logs import EPOCH_FIELDS, STEP_FIELDS, CsvLog, ScalarLog
from .setup import (
    DistContext,
    RunData,
    build_datasets,
    build_run_model,
    device_kind_of,
    init_distributed,
    make_loader,
    make_progress_bar,
    open_or_resume,
    restore_rng,
    rng_snapshot,
    store_source_of,
    train_device,
)

__all__ = ["train"]


class _Run:
    """One training run's state (model, optimizer, scheduler, counters, best so far, logs) and
    its steps: :meth:`epoch_pass` trains over an epoch's batches, :meth:`end_epoch` validates and
    saves, :meth:`summary` reports. Only rank 0 (``d.main``) writes."""

    def __init__(
        self,
        cfg: TrainConfig,
        data: RunData,
        model: torch.nn.Module,
        device: torch.device,
        d: DistContext,
        ck: dict[str, Any] | None,
        say: Callable[[str], None],
    ):
        from gknet.decode import PRESETS
        from gknet.losses import gknet_loss
        from gknet.models import count_parameters

        self.cfg, self.data, self.model, self.device, self.d, self.say = cfg, data, model, device, d, say
        self.loss_fn = gknet_loss
        self.params = replace(PRESETS[cfg.preset], num_classes=cfg.num_classes)
        self.out = Path(cfg.out)
        self.last_path, self.best_path = self.out / "last.pt", self.out / "best.pt"
        self.arch = {
            "arch": cfg.arch,
            "num_classes": cfg.num_classes,
            "width": cfg.width,
            "non_local": cfg.non_local,
        }
        self.opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        self.sched = torch.optim.lr_scheduler.MultiStepLR(self.opt, milestones=list(cfg.lr_steps), gamma=0.1)
        self.epoch, self.step, self.batch_in_epoch = 0, 0, 0
        self.best: dict[str, Any] = {"metric": "val_top1", "value": None, "epoch": None}
        self.last_metrics: dict[str, Any] = dict(ck.get("metrics", {})) if ck is not None else {}
        self.stopped = False
        if ck is not None:
            self._restore(ck)
        self.ddp_model: torch.nn.Module = model
        if d.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            self.ddp_model = DistributedDataParallel(
                model, device_ids=[device.index] if device.type == "cuda" else None
            )
        self.amp_dtype = (torch.bfloat16 if device.type == "cpu" else torch.float16) if cfg.amp else None
        self.scaler = torch.amp.GradScaler("cuda") if (cfg.amp and device.type == "cuda") else None
        self.n_params = count_parameters(model)
        self.steps_csv: CsvLog | None = None
        self.epochs_csv: CsvLog | None = None
        self.scalars: ScalarLog | None = None

    def _restore(self, ck: dict[str, Any]) -> None:
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.sched.load_state_dict(ck["scheduler"])
        restore_rng(ck["rng"])
        self.epoch, self.step = int(ck["epoch"]), int(ck["step"])
        self.batch_in_epoch = int(ck.get("batch_in_epoch", 0))
        self.best = dict(ck.get("best", self.best))

    # -- logs and checkpoints --

    def open_logs(self, resumed: bool) -> None:
        """The CSVs (cut back to the resume point), this (re)start's .rrd and the opening line."""
        if not self.d.main:
            return
        step, epoch, out, cfg = self.step, self.epoch, self.out, self.cfg
        self.steps_csv = CsvLog(out / "steps.csv", STEP_FIELDS, keep=lambda r: int(r["step"]) <= step)
        self.epochs_csv = CsvLog(out / "epochs.csv", EPOCH_FIELDS, keep=lambda r: int(r["epoch"]) <= epoch)
        seg = len(list(out.glob("metrics-*.rrd")))
        self.scalars = ScalarLog(out / f"metrics-{seg}.rrd", recording_id=f"gknet-train/{out.name}")
        val = self.data.val
        self.say(
            f"training {cfg.arch} ({self.n_params / 1e6:.2f}M parameters) on {cfg.store}: {len(self.data.train)} train / "
            f"{len(val) if val else 0} val images, input {cfg.input_size}, {cfg.num_classes} classes, "
            f"device {self.device}{' x' + str(self.d.world) if self.d.world > 1 else ''}"
            + (f"; resuming at epoch {epoch + 1}, step {step}" if resumed else "")
        )

    def close_logs(self) -> None:
        for x in (self.steps_csv, self.epochs_csv, self.scalars):
            if x is not None:
                x.close()

    def payload(self, epoch: int, batch_in_epoch: int, metrics: dict[str, Any]) -> dict[str, Any]:
        """The checkpoint of the current state (:mod:`gknet.checkpoint`)."""
        cfg = self.cfg
        return {
            "model": self.model.state_dict(),
            "arch": self.arch,
            "config": asdict(cfg),
            "normalization": self.data.norm.to_dict(),
            "input_size": cfg.input_size,
            "num_classes": cfg.num_classes,
            "stride": 4,
            "preset": cfg.preset,
            "height": self.data.height,
            "input_height": self.data.input_height,
            "epoch": epoch,
            "step": self.step,
            "batch_in_epoch": batch_in_epoch,
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "rng": rng_snapshot(),
            "metrics": metrics,
            "best": self.best,
            "parameters": self.n_params,
        }

    def barrier(self) -> None:
        if self.d.world > 1:
            import torch.distributed as dist

            dist.barrier()

    def save_mid_epoch(self) -> None:
        """``last.pt`` where the epoch stands (every rank waits for it)."""
        from gknet.checkpoint import save_checkpoint

        if self.d.main:
            save_checkpoint(self.last_path, self.payload(self.epoch, self.batch_in_epoch, self.last_metrics))
        self.barrier()

    # -- training --

    def _forward(self, x: torch.Tensor) -> Any:
        if self.amp_dtype is None:
            return self.ddp_model(x)
        with torch.autocast(self.device.type, dtype=self.amp_dtype):
            outputs = self.ddp_model(x)
        if isinstance(outputs, dict):
            return {k: v.float() for k, v in outputs.items()}
        return [{k: v.float() for k, v in o.items()} for o in outputs]  # hg104: per stack

    def train_step(self, batch: dict[str, Any]) -> dict[str, float]:
        """Forward, loss, backward and one optimizer step on ``batch``; the loss parts.

        Raises TrainingError on a non-finite loss, before the step changes any weight."""
        x = batch["input"].to(self.device, non_blocking=True)
        targets = {k: batch[k].to(self.device, non_blocking=True) for k in TARGET_KEYS}
        loss, parts = self.loss_fn(self._forward(x), targets)
        if not math.isfinite(parts["total"]):
            bad = ", ".join(f"{k} {v:.4g}" for k, v in parts.items())
            raise TrainingError(
                f"non-finite loss at epoch {self.epoch + 1}, step {self.step + 1} ({bad}); stopped. "
                f"{self.last_path} holds the last good state (step {self.step}); lower --lr or check the data",
                kind="non_finite",
            )
        self.opt.zero_grad(set_to_none=True)
        if self.scaler is not None:
            self.scaler.scale(loss).backward()
            self.scaler.step(self.opt)
            self.scaler.update()
        else:
            loss.backward()
            self.opt.step()
        self.step += 1
        self.batch_in_epoch += 1
        return parts

    def _log_step(self, parts: dict[str, float], seconds: float) -> None:
        if not self.d.main:
            return
        assert self.steps_csv is not None and self.scalars is not None
        lr = self.opt.param_groups[0]["lr"]
        self.steps_csv.write(
            {"epoch": self.epoch + 1, "step": self.step, "lr": lr, **parts, "seconds": seconds}
        )
        self.scalars.log(self.step, {**parts, "lr": lr}, "train")

    def epoch_pass(self, loader: Any, bar: Any, stop_after_steps: int | None) -> list[float] | None:
        """The rest of the current epoch's batches (those done before a resume are skipped); the
        training losses, or None when it stopped in the middle of the epoch (then saved)."""
        cfg = self.cfg
        loader.sampler.skip = self.batch_in_epoch * cfg.batch_size
        loader.sampler.set_epoch(self.epoch)
        self.data.train.set_epoch(self.epoch)
        task = bar.add_task(
            f"epoch {self.epoch + 1}/{cfg.epochs}",
            total=len(loader) + self.batch_in_epoch,
            completed=self.batch_in_epoch,
            loss="",
        )
        losses: list[float] = []
        self.ddp_model.train()
        for batch in loader:
            t_step = time.perf_counter()
            parts = self.train_step(batch)
            losses.append(parts["total"])
            self._log_step(parts, time.perf_counter() - t_step)
            bar.update(task, advance=1, loss=f"loss {parts['total']:.3f}")
            if cfg.save_every and self.step % cfg.save_every == 0:
                self.save_mid_epoch()
            if stop_after_steps is not None and self.step >= stop_after_steps:
                self.stopped = True
                break
        bar.remove_task(task)
        n_batches = math.ceil(len(loader.sampler.inner) / cfg.batch_size)
        if self.batch_in_epoch < n_batches:
            self.save_mid_epoch()
            return None
        return losses

    # -- the end of an epoch --

    def _validate(self, metrics: dict[str, Any]) -> bool:
        """Val accuracies into ``metrics`` (when due) and the best so far updated; whether this
        epoch is the best (ties go to the later epoch: equally good on val and trained longer)."""
        from gknet.evaluate import evaluate_model

        cfg, val_ds = self.cfg, self.data.val
        if val_ds is None:
            self.best = {"metric": "last (no val split)", "value": None, "epoch": self.epoch}
            return True
        if not (self.epoch % cfg.val_every == 0 or self.epoch == cfg.epochs):
            return False
        ev = evaluate_model(
            self.model,
            val_ds,
            params=self.params,
            height=self.data.height,
            device=self.device,
            batch_size=cfg.val_batch_size,
            amp_dtype=self.amp_dtype,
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
        if self.best["value"] is None or ev["top1_accuracy"] >= self.best["value"]:
            self.best = {"metric": "val_top1", "value": ev["top1_accuracy"], "epoch": self.epoch}
            return True
        return False

    def end_epoch(self, losses: list[float], t_epoch: float) -> None:
        """After a full epoch: the scheduler's step, then on rank 0 validation, the logs,
        ``last.pt`` (and ``best.pt``) and the epoch's line."""
        from gknet.checkpoint import save_checkpoint

        self.sched.step()
        self.epoch += 1
        self.batch_in_epoch = 0
        metrics: dict[str, Any] = {
            "epoch": self.epoch,
            "steps": self.step,
            "lr": self.opt.param_groups[0]["lr"],
            "train_loss": sum(losses) / max(1, len(losses)),
        }
        if self.d.main:
            is_best = self._validate(metrics)
            metrics["seconds"] = time.perf_counter() - t_epoch
            metrics["best"] = is_best
            self.last_metrics = metrics
            assert self.epochs_csv is not None and self.scalars is not None
            self.epochs_csv.write(metrics)
            self.scalars.log(
                self.step,
                {k: v for k, v in metrics.items() if k.startswith("val_") or k == "train_loss"},
                "epoch",
            )
            ckp = self.payload(self.epoch, 0, metrics)
            save_checkpoint(self.last_path, ckp)
            if is_best:
                save_checkpoint(self.best_path, ckp)
            self.say(_epoch_line(metrics, self.cfg.epochs, is_best))
        self.barrier()

    def summary(self, seconds: float, init_doc: dict[str, Any] | None) -> dict[str, Any]:
        cfg = self.cfg
        summary = {
            "out": str(self.out),
            "store": cfg.store,
            "arch": cfg.arch,
            "parameters": self.n_params,
            "epochs": self.epoch,
            "steps": self.step,
            "finished": self.epoch >= cfg.epochs,
            "best": self.best,
            "last": self.last_metrics,
            "device": str(self.device),
            "world_size": self.d.world,
            "seconds": round(seconds, 2),
            "train_samples": len(self.data.train),
            "val_samples": len(self.data.val) if self.data.val else 0,
        }
        if init_doc is not None:
            summary["init"] = init_doc
        return summary


def _epoch_line(metrics: dict[str, Any], epochs: int, is_best: bool) -> str:
    val = (
        f", val top-1 {100 * metrics['val_top1']:.1f} % (no filter {100 * metrics['val_top1_no_filter']:.1f} %), "
        f"top-5 {100 * metrics['val_top5']:.1f} %"
        if "val_top1" in metrics
        else ""
    )
    return (
        f"epoch {metrics['epoch']}/{epochs}: loss {metrics['train_loss']:.4f}{val} in {metrics['seconds']:.1f} s"
        + ("  [best]" if is_best else "")
    )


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

    Steps: open (or resume) the run, resolve the config against the store, build the datasets and
    the network, write ``config.json`` (only once both are known to be usable: a run that cannot
    start leaves nothing), then epochs of :meth:`_Run.epoch_pass` + :meth:`_Run.end_epoch`.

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
    t_start = time.perf_counter()
    cfg, ck = open_or_resume(cfg, resume)
    cfg.check()
    d = init_distributed(device_kind_of(cfg))
    device = train_device(cfg, d)
    cfg = cfg.resolved(store_source_of(cfg.store))
    assert cfg.num_classes and cfg.input_size and cfg.max_grasps and cfg.preset
    data = build_datasets(cfg, ck)
    model, init_doc = build_run_model(cfg, device, ck is not None, say if d.main else None)
    run = _Run(cfg, data, model, device, d, ck, say)
    if d.main:
        run.out.mkdir(parents=True, exist_ok=True)
        atomic_write(run.out / "config.json", dumps(asdict(cfg), indent=1))
    loader = make_loader(data.train, cfg, d)
    run.open_logs(resumed=ck is not None)
    if d.main and cfg.split_file:
        from .config import split_line

        say(split_line(cfg) or "")
    try:
        with make_progress_bar(progress and d.main) as bar:
            while run.epoch < cfg.epochs and not run.stopped:
                t_epoch = time.perf_counter()
                losses = run.epoch_pass(loader, bar, stop_after_steps)
                if losses is None:
                    break
                run.end_epoch(losses, t_epoch)
                if max_seconds is not None and time.perf_counter() - t_start > max_seconds:
                    break
    finally:
        run.close_logs()
    summary = run.summary(time.perf_counter() - t_start, init_doc)
    if d.main:
        atomic_write(run.out / "summary.json", dumps(summary, indent=1))
    return summary
