"""Decisions of the curation: the ratio rules, the reviewers' decisions over them, the review queue.

:func:`decide`: rule ``keep`` when ``ratio > keep_above``, ``drop`` when ``ratio < drop_below``,
``pending`` otherwise (the thresholds themselves are pending). A reviewer's ``keep`` or ``reject``
in the journal overrides the rule (origin: the reviewer's name); ``skip`` leaves the rule decision
in force. Images without a ratio cannot be kept by a reviewer.

Several reviewers (:func:`gkdata.curation.journal.settle`): their keeps and rejects are votes and
the majority decides (origin: the winning voters, ``"ana,cy"``). A tie is a conflict: the image
is ``pending`` (reason ``conflict``, origin the tied reviewers), whatever the rule says, until a
further reviewer's vote settles it; ``build-ajd --pending include`` puts such images in the AJD.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from .journal import JournalEntry
from .ratio import RatioTable

#: Decisions of the curation (the journal's ``reject`` is a ``drop`` here).
RULE_DECISIONS = ("keep", "drop", "pending")

#: What build-ajd does with pending images.
PENDING_MODES = ("exclude", "include")


class CurationError(Exception):
    """A curation that cannot be done as asked (bad output path, unusable store or journal)."""


@dataclass(frozen=True)
class CurationParams:
    """Settings of ``gkdata build-ajd`` (the paper's values by default).

    Attributes:
        keep_above: rule keep when ``ratio > keep_above``.
        drop_below: rule drop when ``ratio < drop_below``; between the two: pending.
        size: side of the square AJD images, pixels (the paper remaps to 512 x 512).
        pending: ``exclude`` pending images from the AJD store, or ``include`` them.
    """

    keep_above: float = 0.8
    drop_below: float = 0.2
    size: int = 512
    pending: str = "exclude"

    def __post_init__(self) -> None:
        for name in ("keep_above", "drop_below"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a number in [0, 1]; got {v!r}")
        if self.drop_below > self.keep_above:
            raise ValueError(f"drop_below ({self.drop_below}) must not exceed keep_above ({self.keep_above})")
        if isinstance(self.size, bool) or not isinstance(self.size, int) or not 16 <= self.size <= 8192:
            raise ValueError(f"size must be an integer in [16, 8192]; got {self.size!r}")
        if self.pending not in PENDING_MODES:
            raise ValueError(f"pending must be one of {', '.join(PENDING_MODES)}; got {self.pending!r}")


@dataclass(frozen=True)
class Decision:
    """The curation decision of one image.

    Attributes:
        key: sample key.
        ratio: coverage ratio, None when the image has none.
        grasps: grasp count.
        decision: ``keep``, ``drop`` or ``pending`` (in force: reviewer over rule).
        origin: ``rule`` or the name of the reviewer whose decision is in force.
        rule: what the ratio rules alone decide.
        reason: why it was dropped: a :data:`DROP_REASONS` entry, ``ratio_below`` (rule), or the
            reviewer's reason; None otherwise (a reviewer's keep may carry a note).
        reviewed: the journal's effective decision for the key (``keep``, ``reject``, ``skip``,
            ``conflict``) or None.
    """

    key: str
    ratio: float | None
    grasps: int
    decision: str
    origin: str
    rule: str
    reason: str | None = None
    reviewed: str | None = None


def rule_decision(ratio: float, *, keep_above: float = 0.8, drop_below: float = 0.2) -> str:
    """``keep`` if ``ratio > keep_above``, ``drop`` if ``ratio < drop_below``, else ``pending``."""
    if ratio > keep_above:
        return "keep"
    if ratio < drop_below:
        return "drop"
    return "pending"


def decide(
    table: RatioTable, params: CurationParams, effective: Mapping[str, JournalEntry] | None = None
) -> list[Decision]:
    """Rule decisions for every image of ``table``, with reviewers' keep / reject over them.

    Args:
        table: the store's ratios.
        params: thresholds.
        effective: the journal's effective decision per key (:attr:`JournalState.effective`);
            keys not in ``table`` are ignored.

    Returns:
        One :class:`Decision` per key, in store order.
    """
    effective = effective or {}
    out: list[Decision] = []
    for i, key in enumerate(table.keys):
        n = int(table.grasps[i])
        e = effective.get(key)
        reviewed = e.decision if e is not None else None
        if table.reason[i]:
            out.append(Decision(key, None, n, "drop", "rule", "drop", table.reason[i], reviewed))
            continue
        r = float(table.ratio[i])
        rule = rule_decision(r, keep_above=params.keep_above, drop_below=params.drop_below)
        if e is not None and e.decision == "keep":
            out.append(Decision(key, r, n, "keep", e.reviewer, rule, e.reason, reviewed))
        elif e is not None and e.decision == "reject":
            out.append(Decision(key, r, n, "drop", e.reviewer, rule, e.reason, reviewed))
        elif e is not None and e.decision == "conflict":  # tied reviewers: held out until settled
            out.append(Decision(key, r, n, "pending", e.reviewer, rule, "conflict", reviewed))
        else:
            out.append(
                Decision(key, r, n, rule, "rule", rule, "ratio_below" if rule == "drop" else None, reviewed)
            )
    return out


def review_queue(decisions: Sequence[Decision], *, order: str = "ratio") -> list[Decision]:
    """The images a reviewer still has to look at: those whose decision is ``pending``.

    Never-seen images come first, images a reviewer skipped after them (so a new session
    continues where the last one stopped); within each group by ``order``: ``ratio`` (lowest
    coverage first, ties by key) or ``key``.
    """
    if order not in ("ratio", "key"):
        raise ValueError(f"order must be 'ratio' or 'key'; got {order!r}")
    pending = [d for d in decisions if d.decision == "pending"]
    if order == "ratio":

        def sort_key(d: Decision) -> Any:
            return (d.reviewed == "skip", d.ratio if d.ratio is not None else -1.0, d.key)
    else:

        def sort_key(d: Decision) -> Any:
            return (d.reviewed == "skip", d.key)

    return sorted(pending, key=sort_key)


def ratio_histogram(ratios: npt.ArrayLike, bins: int = 10) -> dict[str, list[Any]]:
    """Histogram of ratios over ``[0, 1]`` in ``bins`` equal bins (1.0 in the last); NaN left out.

    Returns ``{"edges": [bins + 1 floats], "counts": [bins ints]}``."""
    r = np.asarray(ratios, np.float64)
    r = r[np.isfinite(r)]
    counts, edges = np.histogram(np.clip(r, 0.0, 1.0), bins=bins, range=(0.0, 1.0))
    return {"edges": [round(float(e), 6) for e in edges], "counts": [int(c) for c in counts]}
