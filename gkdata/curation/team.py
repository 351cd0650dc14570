"""A team's review in numbers (``gkdata review STORE --stats``): per reviewer what they decided
and how fast, how well they agree on the images two of them saw, and the images they disagree on.

- decided / kept / rejected / skipped: each reviewer's decisions in force (undone ones left out);
- images per minute: each reviewer's answers (keep, reject, skip) typed in a session, in time
  order; an answer is timed by the gap since the reviewer's previous one, gaps over ``idle_gap``
  (5 min) start a new sitting and the first answer of a sitting is untimed; the rate is the timed
  answers over their summed gaps. Decisions applied from a CSV (``review --apply``, journal lines
  with ``"source": "csv"``) are no reviewer's pace: they are counted apart (``applied``) and left
  out of the rate;
- agreement: over the images with votes (keeps and rejects) of at least two reviewers, the first
  two votes of each image compared: the raw share that agree, and Cohen's kappa with rater A the
  one of the two whose name sorts first (categories keep / reject; chance agreement from the two
  raters' marginal shares; None when chance agreement is 1). With two reviewers these are their
  pair's numbers. ``pairs``: the same per pair of reviewers
  over the images both voted on;
- conflicts: the images whose votes disagree, with the votes, and whether a majority settled them
  (:func:`gkdata.curation.journal.settle`: a tie stays open, held out of the AJD, until a
  further reviewer votes).
- grasps (since stats 1.2, the per-grasp review): per reviewer the grasps kept, dropped, added
  (suggestions accepted) and skipped, the undos, the rows applied from a CSV; agreement per grasp
  over the grasps with votes of at least two reviewers (first two votes; categories *stays*:
  ``grasp_keep`` or ``grasp_add``, and *goes*: ``grasp_drop``), raw and Cohen's kappa, and per pair;
  the grasps whose votes disagree, and whether a majority settled them.

The object is ``schemas/review-stats.schema.json``.
"""

from __future__ import annotations

import datetime as _dt
import itertools
import os
from collections.abc import Sequence
from typing import Any

from .journal import JournalEntry, JournalState, journal_path, read_journal, settle

__all__ = [
    "STATS_FORMAT",
    "STATS_VERSION",
    "CONFLICT_RULE",
    "cohen_kappa",
    "review_stats",
    "stats_of",
    "grasp_stats",
]

STATS_FORMAT = "gkdata-review-stats"
STATS_VERSION = "1.2"

#: How a disagreement is settled (printed by --stats and stated in review --help).
CONFLICT_RULE = (
    "the majority of the reviewers' votes decides; a tie (one keep, one reject) is a conflict, held "
    "out of the AJD as pending until a further reviewer's vote settles it"
)

_VOTES = ("keep", "reject")


def cohen_kappa(a: Sequence[str], b: Sequence[str]) -> float | None:
    """Cohen's kappa of two raters' labels on the same items (None without items, or when chance
    agreement is 1: both raters always gave the one same label)."""
    n = len(a)
    if n == 0 or n != len(b):
        return None
    observed = sum(x == y for x, y in zip(a, b)) / n
    labels = set(a) | set(b)
    chance = sum((list(a).count(c) / n) * (list(b).count(c) / n) for c in labels)
    if chance >= 1.0:
        return None
    return (observed - chance) / (1.0 - chance)


def _time(text: str) -> _dt.datetime | None:
    for fmt in ("%Y-%m-%dT%H:%M:%S.%fZ", "%Y-%m-%dT%H:%M:%SZ"):
        try:
            return _dt.datetime.strptime(text, fmt)
        except ValueError:
            continue
    return None


def _rate(entries: Sequence[JournalEntry], idle_gap: float) -> tuple[float, float | None]:
    """(active minutes, answers per minute) of one reviewer's answers, as the module says."""
    times = sorted(
        t
        for e in entries
        if e.decision in (*_VOTES, "skip") and e.source is None and (t := _time(e.time)) is not None
    )
    gaps = [(b - a).total_seconds() for a, b in zip(times, times[1:])]
    timed = [g for g in gaps if g <= idle_gap]
    seconds = sum(timed)
    return seconds / 60.0, (len(timed) / (seconds / 60.0) if seconds > 0 else None)


def _reviewers(state: JournalState, idle_gap: float) -> list[dict[str, Any]]:
    names = sorted({e.reviewer for e in state.entries})
    rows = []
    for name in names:
        mine = [v[name] for v in state.votes.values() if name in v]
        kept = sum(e.decision == "keep" for e in mine)
        rejected = sum(e.decision == "reject" for e in mine)
        minutes, rate = _rate([e for e in state.entries if e.reviewer == name], idle_gap)
        rows.append(
            {
                "reviewer": name,
                "decided": kept + rejected,
                "kept": kept,
                "rejected": rejected,
                "skipped": sum(e.decision == "skip" for e in mine),
                "undone": sum(e.decision == "undo" and e.reviewer == name for e in state.entries),
                "applied": sum(e.source == "csv" and e.reviewer == name for e in state.entries),
                "active_minutes": round(minutes, 3),
                "images_per_minute": None if rate is None else round(rate, 3),
            }
        )
    return rows


def _agreement(a: list[str], b: list[str]) -> dict[str, Any]:
    kappa = cohen_kappa(a, b)
    return {
        "images": len(a),
        "agreeing": sum(x == y for x, y in zip(a, b)),
        "agreement": (sum(x == y for x, y in zip(a, b)) / len(a)) if a else None,
        "kappa": None if kappa is None else round(kappa, 6),
    }


def stats_of(state: JournalState, *, store: str, idle_gap: float = 300.0) -> dict[str, Any]:
    """The statistics of a replayed journal (``schemas/review-stats.schema.json``)."""
    votes = {
        k: sorted((e for e in v.values() if e.decision in _VOTES), key=lambda e: e.line)
        for k, v in state.votes.items()
    }
    overlapping = {k: v for k, v in votes.items() if len(v) >= 2}
    # each image's first two votes, rater A the reviewer whose name sorts first: with two
    # reviewers the overall numbers are theirs
    two = [sorted(v[:2], key=lambda e: e.reviewer) for v in overlapping.values()]
    first = [a.decision for a, _ in two]
    second = [b.decision for _, b in two]
    overlap = _agreement(first, second)
    pairs = []
    names = sorted({e.reviewer for v in overlapping.values() for e in v})
    for x, y in itertools.combinations(names, 2):
        both = [
            (d[x], d[y])
            for v in overlapping.values()
            if x in (d := {e.reviewer: e.decision for e in v}) and y in d
        ]
        if both:
            pairs.append({"reviewers": [x, y], **_agreement([p[0] for p in both], [p[1] for p in both])})
    overlap["pairs"] = pairs
    conflicts = []
    for key in sorted(overlapping):
        v = overlapping[key]
        if len({e.decision for e in v}) < 2:
            continue
        settled = settle(state.votes[key])
        open_ = settled is None or settled.decision == "conflict"
        conflicts.append(
            {
                "key": key,
                "votes": {e.reviewer: e.decision for e in v},
                "settled": not open_,
                "decision": None if open_ else settled.decision,
            }
        )
    return {
        "format": STATS_FORMAT,
        "format_version": STATS_VERSION,
        "store": store,
        "journal": str(state.path),
        "entries": len(state.entries),
        "rule": CONFLICT_RULE,
        "reviewers": _reviewers(state, idle_gap),
        "overlap": overlap,
        "conflicts": conflicts,
        "open_conflicts": sum(not c["settled"] for c in conflicts),
        "grasps": grasp_stats(state),
    }


_GRASP_VOTE_SIDE = {"grasp_keep": "stays", "grasp_add": "stays", "grasp_drop": "goes"}


def grasp_stats(state: JournalState) -> dict[str, Any]:
    """The per-grasp part of :func:`stats_of` (module docstring)."""
    rows = []
    for name in sorted({e.reviewer for e in state.entries if e.grasp is not None}):
        mine = [v[name] for v in state.grasp_votes.values() if name in v]
        rows.append(
            {
                "reviewer": name,
                **{
                    k: sum(e.decision == d for e in mine)
                    for k, d in (
                        ("kept", "grasp_keep"),
                        ("dropped", "grasp_drop"),
                        ("added", "grasp_add"),
                        ("skipped", "grasp_skip"),
                    )
                },
                "undone": sum(e.decision == "grasp_undo" and e.reviewer == name for e in state.entries),
                "applied": sum(
                    e.grasp is not None and e.source == "csv" and e.reviewer == name for e in state.entries
                ),
            }
        )
    votes = {
        t: sorted((e for e in v.values() if e.decision in _GRASP_VOTE_SIDE), key=lambda e: e.line)
        for t, v in state.grasp_votes.items()
    }
    overlapping = {t: v for t, v in votes.items() if len(v) >= 2}
    two = [sorted(v[:2], key=lambda e: e.reviewer) for v in overlapping.values()]
    overlap = _agreement(
        [_GRASP_VOTE_SIDE[a.decision] for a, _ in two], [_GRASP_VOTE_SIDE[b.decision] for _, b in two]
    )
    overlap["grasps"] = overlap.pop("images")
    pairs = []
    names = sorted({e.reviewer for v in overlapping.values() for e in v})
    for x, y in itertools.combinations(names, 2):
        both = [
            (d[x], d[y])
            for v in overlapping.values()
            if x in (d := {e.reviewer: _GRASP_VOTE_SIDE[e.decision] for e in v}) and y in d
        ]
        if both:
            agree = _agreement([p[0] for p in both], [p[1] for p in both])
            agree["grasps"] = agree.pop("images")
            pairs.append({"reviewers": [x, y], **agree})
    overlap["pairs"] = pairs
    conflicts = []
    for (key, gid), v in sorted(overlapping.items()):
        if len({_GRASP_VOTE_SIDE[e.decision] for e in v}) < 2:
            continue
        settled = state.grasp_effective.get((key, gid))
        open_ = settled is None or settled.decision == "conflict"
        conflicts.append(
            {
                "key": key,
                "grasp_id": gid,
                "votes": {e.reviewer: e.decision for e in v},
                "settled": not open_,
                "decision": None if open_ or settled is None else settled.decision,
            }
        )
    return {
        "reviewers": rows,
        "overlap": overlap,
        "conflicts": conflicts,
        "open_conflicts": sum(not c["settled"] for c in conflicts),
    }


def review_stats(store: str | os.PathLike[str], *, idle_gap: float = 300.0) -> dict[str, Any]:
    """:func:`stats_of` the journal of ``store`` (JournalError when it cannot be read)."""
    return stats_of(read_journal(journal_path(store)), store=str(store), idle_gap=idle_gap)
