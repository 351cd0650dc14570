"""The logs of a training run: ``steps.csv`` and ``epochs.csv`` (append-only, cut back to the resume
point) and the rerun scalars of ``metrics-N.rrd`` (:mod:`gknet.training.run` writes them on rank 0)."""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["STEP_FIELDS", "EPOCH_FIELDS", "CsvLog", "ScalarLog"]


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
    "offset_ct",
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


class CsvLog:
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


class ScalarLog:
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
