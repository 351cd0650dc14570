"""Training GKNet on a gkdata store (the paper's section "Training"): ``gknet train``, and the
public entry for code (``from gknet.training import TrainConfig, train``).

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

The package, in the order a run uses it (each module imports only those above it)::

    config.py   TrainConfig (every setting, checked), the presets' defaults, config files, k-fold keys
    recipes.py  the paper's protocols as data, and the checked TrainConfig of a call
    logs.py     steps.csv / epochs.csv (cut back on resume) and the rerun scalars
    setup.py    process group, device, resume check, datasets, the network and its --init, the loader
    run.py      one run's state and steps (train step, epoch, validation, checkpoints), train()
"""

from __future__ import annotations

from gknet.training.config import PRESET_DEFAULTS, TrainConfig, TrainingError, fold_keys, load_config
from gknet.training.run import train

__all__ = [
    "TrainConfig",
    "TrainingError",
    "train",
    "load_config",
    "fold_keys",
    "PRESET_DEFAULTS",
]
