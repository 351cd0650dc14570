"""Whitening of the RG-D input: :class:`Normalization` (per-channel mean / std of values in [0, 1])
and the paper's published statistics (:data:`PAPER_NORMALIZATION`). The statistics of a store are
computed by :func:`gknet.data.dataset.compute_normalization` (it reads the store).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

__all__ = ["Normalization", "PAPER_NORMALIZATION"]


class Normalization(NamedTuple):
    """Per-channel whitening of the RG-D input (values in [0, 1]): ``(v - mean) / std``.
    Unpacks as ``mean, std = norm``; :meth:`to_dict` / :meth:`from_dict` for checkpoints."""

    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    @classmethod
    def coerce(cls, value: Normalization | str | Sequence[Sequence[float]] | None) -> Normalization:
        """None -> mean 0, std 1 (input = v / 255); ``"paper-ajd"`` / ``"paper-cornell"`` -> the
        paper's published values (computed with GKNet's own, unknown, depth scaling);
        ``(mean, std)`` -> as given."""
        if value is None:
            return cls((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
        if isinstance(value, str):
            if value not in PAPER_NORMALIZATION:
                raise ValueError(
                    f"unknown normalization {value!r}; expected one of {', '.join(PAPER_NORMALIZATION)} or (mean, std)"
                )
            return PAPER_NORMALIZATION[value]
        mean, std = value
        mean_t = tuple(float(x) for x in mean)
        std_t = tuple(float(x) for x in std)
        if len(mean_t) != 3 or len(std_t) != 3:
            raise ValueError(f"normalization needs 3 means and 3 stds, got {mean_t} / {std_t}")
        if not all(s > 0 and math.isfinite(s) for s in std_t) or not all(math.isfinite(m) for m in mean_t):
            raise ValueError(f"normalization stds must be positive and finite, got {std_t}")
        return cls(mean_t, std_t)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": list(self.mean), "std": list(self.std)}

    @classmethod
    def from_dict(cls, d: dict[str, Sequence[float]]) -> Normalization:
        return cls.coerce((d["mean"], d["std"]))

    def lut(self) -> np.ndarray:
        """(3, 256) float32: the whitened value of each uint8 level, per channel."""
        v = np.arange(256, dtype=np.float64) / 255.0
        m = np.asarray(self.mean, np.float64)[:, None]
        s = np.asarray(self.std, np.float64)[:, None]
        return ((v[None] - m) / s).astype(np.float32)


#: The paper's RG-D statistics (sections "Cornell Dataset" and "Jacquard Dataset"), to 3 decimals
#: as in GKNet's released code.
PAPER_NORMALIZATION: dict[str, Normalization] = {
    "paper-cornell": Normalization((0.850, 0.805, 0.247), (0.104, 0.113, 0.089)),
    "paper-ajd": Normalization((0.711, 0.709, 0.197), (0.060, 0.068, 0.087)),
}
