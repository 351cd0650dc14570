"""The settled per-grasp decisions applied to an image's grasps (``build-ajd``), and where every
grasp of the AJD comes from.

For one image (:func:`apply_grasp_edits`): its stored grasps in stored order, less those whose
content id (:mod:`gkdata.grasp_ids`) a settled ``grasp_drop`` names, then the values of each
settled ``grasp_add`` (in journal order; one whose id is already an annotation of the image is
not added twice). Each grasp kept or added gets its *origin*:

- a source grasp: ``FILE:LINE``, the ``_grasps.txt`` it was read from (the sample's provenance,
  role ``grasps``) and its line: the ingest keeps the grasps of a file in its line order and
  records the lines it dropped (the sample's problems), so the k-th grasp stored is on the k-th
  line not dropped (blank lines, which Jacquard's files do not have, are not recorded and would
  shift it). A store without that provenance: ``KEY grasp K`` (1-based, stored order);
- an added grasp: ``added by NAME from CKPT's suggestion`` (NAME: the voters who added it,
  CKPT: the checkpoint's file name and sha256 prefix, :func:`~gkdata.curation.grasp_votes.
  checkpoint_label`).

The AJD stores them as ``/derived/grasp_origins`` (keys (S,), offsets (S + 1,), origin (N,),
grasp_id (N,) the content id in the source image, added (N,) bool), samples in the AJD's order,
each sample's grasps in its stored order.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gkdata.grasp_ids import grasp_ids

from .grasp_review import GraspEdits
from .grasp_votes import checkpoint_label

__all__ = ["AppliedGrasps", "apply_grasp_edits", "edits_digest", "source_lines", "EditCounts"]


def edits_digest(e: GraspEdits | None) -> str | None:
    """A short digest of what ``e`` does (the ids dropped, the values added), None without edits:
    recorded in each AJD sample's ``extra``, so a change of the settled decisions re-derives it."""
    if e is None or (not e.drops and not e.adds):
        return None
    text = json.dumps(
        {"drop": sorted(e.drops), "add": [[a.grasp, a.suggestion["values"]] for a in e.adds]}, sort_keys=True
    )
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def source_lines(files_attr: str | None, problems_attr: str | None, n: int) -> tuple[str, list[int]] | None:
    """``(grasps file, the line of each of the n stored grasps)`` from a sample's ``files`` and
    ``problems`` attributes (module docstring), None when it has no ``grasps`` file."""
    try:
        files = json.loads(files_attr) if files_attr else []
        problems = json.loads(problems_attr) if problems_attr else []
    except ValueError:
        return None
    path = next((f.get("path") for f in files if isinstance(f, dict) and f.get("role") == "grasps"), None)
    if not path:
        return None
    dropped = {
        int(p["line"])
        for p in problems
        if isinstance(p, dict)
        and isinstance(p.get("line"), int)
        and str(p.get("file", "")).endswith(str(path))
    }
    lines, k = [], 0
    while len(lines) < n:
        k += 1
        if k not in dropped:
            lines.append(k)
    return str(path), lines


@dataclass
class EditCounts:
    """Grasps dropped and added over the AJD, by reason (a drop's settled reason; an add's
    ``suggestion of CKPT``), and drops that named no grasp of their image (its grasps changed)."""

    dropped: Counter[str] = field(default_factory=Counter)
    added: Counter[str] = field(default_factory=Counter)
    not_found: int = 0
    images: int = 0

    def to_json(self) -> dict[str, Any]:
        return {
            "images": self.images,
            "dropped": int(sum(self.dropped.values())),
            "added": int(sum(self.added.values())),
            "dropped_by_reason": dict(sorted(self.dropped.items())),
            "added_by_reason": dict(sorted(self.added.items())),
            "drops_not_found": self.not_found,
        }


@dataclass
class AppliedGrasps:
    """One image's grasps after the edits: ``grasps`` (M, 5) float32, and per grasp its
    ``origin``, its content id in the source image (``ids``) and whether it was ``added``."""

    grasps: np.ndarray
    origins: list[str]
    ids: list[str]
    added: list[bool]


def apply_grasp_edits(
    key: str,
    grasps: np.ndarray | None,
    edits: GraspEdits | None,
    *,
    files_attr: str | None = None,
    problems_attr: str | None = None,
    counts: EditCounts | None = None,
) -> AppliedGrasps:
    """The grasps of image ``key`` (N, 5) with the settled ``edits`` applied (module docstring);
    ``counts`` (when given) is added to."""
    g = np.zeros((0, 5), np.float32) if grasps is None else np.asarray(grasps, np.float32).reshape(-1, 5)
    ids = grasp_ids(key, g)
    src = source_lines(files_attr, problems_attr, len(g))
    origins = [f"{src[0]}:{src[1][i]}" if src else f"{key} grasp {i + 1}" for i in range(len(g))]
    keep = np.ones(len(g), bool)
    rows: list[np.ndarray] = []
    out_ids, out_origins, added = [], [], []
    if edits is not None:
        index = {gid: i for i, gid in enumerate(ids)}
        for gid, e in edits.drops.items():
            i = index.get(gid)
            if i is None:
                if counts is not None and not any(a.grasp == gid for a in edits.adds):
                    counts.not_found += 1
                continue
            keep[i] = False
            if counts is not None:
                counts.dropped[e.reason or "no reason"] += 1
        seen = set(ids)
        for a in edits.adds:
            if a.grasp in seen or a.suggestion is None:
                continue
            seen.add(a.grasp)
            label = checkpoint_label(a.suggestion.get("checkpoint") or {})
            rows.append(np.asarray(a.suggestion["values"], np.float32))
            out_ids.append(a.grasp)
            out_origins.append(f"added by {a.reviewer} from {label}'s suggestion")
            added.append(True)
            if counts is not None:
                counts.added[a.reason or f"suggestion of {label}"] += 1
        if counts is not None and (not keep.all() or rows):
            counts.images += 1
    kept = np.flatnonzero(keep)
    new = np.concatenate([g[kept], np.asarray(rows, np.float32).reshape(-1, 5)]) if rows else g[kept]
    return AppliedGrasps(
        new.astype(np.float32),
        [origins[i] for i in kept] + out_origins,
        [ids[i] for i in kept] + out_ids,
        [False] * len(kept) + added,
    )
