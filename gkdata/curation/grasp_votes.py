"""Per-grasp votes of the review journal (format 1.2): the decisions a line can record about one
grasp, the check of an accepted suggestion, and how the reviewers' votes on a grasp settle it.

Imported by :mod:`gkdata.curation.journal` (which has the line format); nothing here reads files.
A grasp is named by ``(sample key, content id)`` (:mod:`gkdata.grasp_ids`).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from typing import Any

from gkdata.inputs import excerpt

__all__ = [
    "GRASP_DECISIONS",
    "GRASP_VOTES",
    "GraspTarget",
    "check_suggestion",
    "check_grasp_id",
    "settle_grasp",
    "checkpoint_label",
    "checkpoint_identity",
]

#: What a journal line can record about one grasp of an image (the line's ``grasp``).
GRASP_DECISIONS = ("grasp_keep", "grasp_drop", "grasp_add", "grasp_skip", "grasp_undo")

#: The decisions that are votes (skip and undo are none).
GRASP_VOTES = ("grasp_keep", "grasp_add", "grasp_drop")

#: A grasp the journal decides on: (sample key, the grasp's content id).
GraspTarget = tuple[str, str]

_GRASP_ID_RE = re.compile(r"^[0-9a-f]{12}(~[1-9][0-9]{0,5})?$")


def check_grasp_id(grasp: Any) -> str:
    """``grasp`` if it is a content id as :func:`gkdata.grasp_ids.grasp_ids` writes it (12 hex
    digits, ``~k`` for the k-th exact repeat); ValueError otherwise."""
    if not isinstance(grasp, str) or not _GRASP_ID_RE.match(grasp):
        raise ValueError(f"grasp {excerpt(grasp)} is not a grasp content id (12 hex digits, ~k for a repeat)")
    return grasp


def check_suggestion(s: Any) -> dict[str, Any]:
    """``s`` if it is a ``grasp_add``'s suggestion: ``values`` 5 finite numbers ``(cx, cy, w, h,
    theta)`` (pixels, radians; ``w``, ``h`` > 0), ``score`` a finite number or null, ``checkpoint``
    an object of printable strings of at most 256 characters (its ``sha256`` and file ``name``);
    the same with the numbers as floats. ValueError otherwise."""
    if not isinstance(s, dict) or set(s) - {"values", "score", "checkpoint"}:
        raise ValueError(f"a suggestion is an object with values, score, checkpoint; got {excerpt(s)}")
    v = s.get("values")
    if (
        not isinstance(v, list)
        or len(v) != 5
        or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        or not (v[2] > 0 and v[3] > 0)
    ):
        raise ValueError(
            f"a suggestion's values must be 5 finite numbers cx, cy, w > 0, h > 0, theta; got {excerpt(v)}"
        )
    score = s.get("score")
    if score is not None and (
        not isinstance(score, (int, float)) or isinstance(score, bool) or not math.isfinite(score)
    ):
        raise ValueError(f"a suggestion's score must be a finite number or null; got {excerpt(score)}")
    ck = s.get("checkpoint")
    if not isinstance(ck, dict) or not all(
        isinstance(k, str) and isinstance(x, str) and len(x) <= 256 and x.isprintable() for k, x in ck.items()
    ):
        raise ValueError(f"a suggestion's checkpoint must be an object of short strings; got {excerpt(ck)}")
    return {
        "values": [float(x) for x in v],
        "score": None if score is None else float(score),
        "checkpoint": dict(ck),
    }


def checkpoint_identity(ck: Mapping[str, Any]) -> dict[str, str]:
    """What a ``grasp_add`` line records of the checkpoint behind a suggestion (``gknet suggest``'s
    identity: ``sha256`` of the file, ``path``...): its ``sha256`` and file ``name``, as short
    printable strings (:func:`check_suggestion`)."""
    import os.path

    out = {}
    if ck.get("sha256"):
        out["sha256"] = str(ck["sha256"])[:64]
    name = ck.get("name") or (os.path.basename(str(ck["path"])) if ck.get("path") else "")
    if name:
        out["name"] = "".join(c for c in str(name) if c.isprintable())[:256]
    return out


def checkpoint_label(ck: Mapping[str, Any]) -> str:
    """A checkpoint identity in words: ``NAME (sha256 1a2b3c4d5e6f)``, or what of it there is."""
    name = str(ck.get("name") or ck.get("path") or "a checkpoint")
    sha = str(ck.get("sha256") or "")
    return f"{name} (sha256 {sha[:12]})" if sha else name


def settle_grasp(decisions: Mapping[str, Any]) -> Any:
    """The entry in force for one grasp from each reviewer's decision on it (``reviewer ->``
    :class:`~gkdata.curation.journal.JournalEntry`), as
    :func:`~gkdata.curation.journal.settle` for an image: ``grasp_keep`` and ``grasp_add`` vote for
    the grasp, ``grasp_drop`` against it. The majority wins: the entry returned is the last winning
    vote's with the winning voters' names sorted and joined by ``,`` and, when the grasp is kept
    and one of them added it, the decision ``grasp_add`` with the last adder's suggestion. A tie is
    a ``conflict`` entry (every voter named, no reason). Without votes: the latest ``grasp_skip``,
    or None."""
    ordered = sorted(decisions.values(), key=lambda e: e.line)
    votes = [e for e in ordered if e.decision in GRASP_VOTES]
    if not votes:
        skips = [e for e in ordered if e.decision == "grasp_skip"]
        return skips[-1] if skips else None
    against = sum(e.decision == "grasp_drop" for e in votes)
    in_favour = len(votes) - against
    if in_favour == against:
        names = ",".join(sorted(e.reviewer for e in votes))
        return dataclasses.replace(
            votes[-1], decision="conflict", reviewer=names, reason=None, suggestion=None
        )
    dropped = against > in_favour
    won = [e for e in votes if (e.decision == "grasp_drop") == dropped]
    adds = [e for e in won if e.decision == "grasp_add"]
    decision = "grasp_drop" if dropped else ("grasp_add" if adds else "grasp_keep")
    return dataclasses.replace(
        won[-1],
        decision=decision,
        reviewer=",".join(sorted(e.reviewer for e in won)),
        suggestion=adds[-1].suggestion if adds else None,
    )
