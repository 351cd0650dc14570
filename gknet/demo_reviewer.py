"""The reviewer of ``gkdata demo --curation``: the per-grasp queue answered from the generator's
manifest (``gkdata synth --grasp-defects``), as a reviewer who knows the truth would answer it.

For every grasp the queue shows (:func:`gkdata.curation.grasp_review.grasp_queue`):

- an annotation the manifest planted as wrong or repeated (``grasp_defects``) -> ``drop``, its
  reason the check-grasps rule that kind is made to trip
  (:data:`gkdata.curation.grasp_checks_store.PLANTED_KIND_RULES`);
- any other annotation -> ``keep``;
- a suggestion (a confident prediction no annotation covers) that matches a grasp the manifest
  removed (``missing_grasps``: angle within 30 degrees, IoU above the suggestions' threshold) ->
  ``add``; each removed grasp is added once, by its best-scored matching suggestion;
- any other suggestion -> ``drop`` (reason :data:`NOT_MISSING`: it adds nothing).

The answers are rows of the per-grasp CSV (``key,grasp_id,decision,reason,reviewer``) that
``gkdata review --grasps --apply`` records. Nothing here reads files or imports torch.
"""

from __future__ import annotations

import csv
import io
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

from gkdata.curation.grasp_checks_store import PLANTED_KIND_RULES
from gkdata.curation.grasp_review import GRASP_CSV_HEADER, GraspImage
from gkdata.curation.suggestions import DEFAULT_IOU, best_ious

__all__ = ["NOT_MISSING", "manifest_answers", "answers_csv", "answer_counts"]

#: the reason of a rejected suggestion
NOT_MISSING = "no grasp is missing there (manifest)"


def manifest_answers(
    manifest: dict[str, Any],
    queue: Sequence[GraspImage],
    reviewer: str = "manifest",
    *,
    iou: float = DEFAULT_IOU,
) -> list[tuple[str, str, str, str, str]]:
    """The rows ``(key, grasp_id, decision, reason, reviewer)`` answering every target of the
    queued images (module docstring), in queue order; ``reason`` is ``""`` for a keep or add."""
    planted: dict[tuple[str, str], str] = {}
    missing: dict[str, np.ndarray] = {}
    for img in manifest["images"]:
        for d in img.get("grasp_defects") or []:
            planted[(img["key"], d["id"])] = d["kind"]
        miss = img.get("missing_grasps") or []
        if miss:
            missing[img["key"]] = np.asarray([m["grasp"] for m in miss], np.float32).reshape(-1, 5)
    rows: list[tuple[str, str, str, str, str]] = []
    for im in queue:
        sugg = [t for t in im.items if t.kind == "suggestion"]
        added: dict[str, bool] = {}
        gone = missing.get(im.key)
        if sugg and gone is not None:
            vals = np.asarray([t.values for t in sugg], np.float32).reshape(-1, 5)
            # IoU of each suggestion with each removed grasp: best_ious gives, per suggestion (as
            # the "annotations" side), its best removed grasp and that IoU
            best, which, _, _ = best_ious(gone, vals)
            taken: set[int] = set()
            for j in sorted(range(len(sugg)), key=lambda j: -(sugg[j].score or 0.0)):
                m = int(which[j])
                if best[j] > iou and m >= 0 and m not in taken:
                    taken.add(m)
                    added[sugg[j].grasp] = True
        for t in im.items:
            if t.kind == "annotation":
                kind = planted.get((im.key, t.grasp))
                if kind is not None and PLANTED_KIND_RULES.get(kind):
                    rows.append((im.key, t.grasp, "drop", str(PLANTED_KIND_RULES[kind]), reviewer))
                else:
                    rows.append((im.key, t.grasp, "keep", "", reviewer))
            elif added.get(t.grasp):
                rows.append((im.key, t.grasp, "add", "", reviewer))
            else:
                rows.append((im.key, t.grasp, "drop", NOT_MISSING, reviewer))
    return rows


def answers_csv(rows: Sequence[tuple[str, str, str, str, str]]) -> str:
    """The per-grasp CSV text of ``rows`` (its header first)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(GRASP_CSV_HEADER)
    w.writerows(rows)
    return buf.getvalue()


def answer_counts(rows: Sequence[tuple[str, str, str, str, str]]) -> dict[str, Any]:
    """The reviewer's work: images shown, grasps answered, decisions by kind (``keep``,
    ``drop`` of an annotation, ``add``, ``reject`` of a suggestion) and drops by reason."""
    kinds: Counter[str] = Counter()
    reasons: Counter[str] = Counter()
    for _, _, decision, reason, _ in rows:
        if decision == "drop" and reason == NOT_MISSING:
            kinds["reject_suggestion"] += 1
        elif decision == "drop":
            kinds["drop"] += 1
            reasons[reason] += 1
        else:
            kinds[decision] += 1
    return {
        "images_shown": len({r[0] for r in rows}),
        "grasps_answered": len(rows),
        "decisions": {k: kinds.get(k, 0) for k in ("keep", "drop", "add", "reject_suggestion")},
        "drops_by_reason": dict(sorted(reasons.items())),
    }
