"""Timing helpers shared by the benchmark scripts (imported as ``benchtime``: each script runs
with ``benchmarks/`` first on ``sys.path``).

The machine these benchmarks run on is shared, so one timing of one route, then one of the
other, measures the load as much as the code. :func:`interleaved` runs the routes round by round
(A, B, C, A, B, C, ...), so a slow spell hits every route; :func:`spread` gives (min, median,
max) of each route's rounds, and ratios are quoted from the same run (best against best, and the
median of the per-round ratios).
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable, Mapping

__all__ = ["interleaved", "load_average", "round_ratios", "spread", "spread_text"]


def interleaved(
    routes: Mapping[str, Callable[[], object]], *, rounds: int, warmup: int = 1
) -> dict[str, list[float]]:
    """Wall time in ms of each route, ``rounds`` times, interleaved round by round after
    ``warmup`` untimed interleaved rounds. Returns {name: [ms of round 0, round 1, ...]}."""
    times: dict[str, list[float]] = {name: [] for name in routes}
    for r in range(warmup + rounds):
        for name, fn in routes.items():
            t0 = time.perf_counter()
            fn()
            dt = (time.perf_counter() - t0) * 1e3
            if r >= warmup:
                times[name].append(dt)
    return times


def spread(values: list[float]) -> dict[str, float]:
    """{"min", "median", "max"} of ``values``."""
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def spread_text(values: list[float], fmt: str = ".2f") -> str:
    """``min / median / max`` of ``values`` as text."""
    s = spread(values)
    return f"{s['min']:{fmt}} / {s['median']:{fmt}} / {s['max']:{fmt}}"


def round_ratios(slow: list[float], fast: list[float]) -> dict[str, float]:
    """The ratio of two interleaved routes: best against best (``best``), and the spread of the
    per-round ratios (``min``, ``median``, ``max``): each round's two timings were taken within
    moments of each other."""
    per_round = [a / b for a, b in zip(slow, fast, strict=True)]
    return {"best": min(slow) / min(fast), **spread(per_round)}


def load_average() -> float:
    """The 1-minute load average (how busy the machine was)."""
    return os.getloadavg()[0]
