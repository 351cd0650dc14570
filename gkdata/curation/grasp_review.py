"""The per-grasp review (``gkdata review STORE --grasps``): which grasps of which images a
reviewer is asked about, in what order, what a CSV of per-grasp decisions records, and what the
settled decisions do to an image's grasps.

What is asked about (the *targets* of an image):

- every annotation a chosen rule of ``gkdata check-grasps`` flags (the findings stored in the
  store: :func:`gkdata.curation.grasp_checks_store.read_grasp_checks`; all rules by default);
- with suggestions (``--suggestions``: what ``gknet suggest`` stored, read by
  :func:`gkdata.curation.suggestions.read_suggestions`): every annotation no prediction supports
  (finding ``unsupported``), and every missing-label candidate (a confident prediction no
  annotation covers) as a target of kind ``suggestion``, named by the content id of its values.

The queue (:func:`grasp_queue`) holds the images with a target that still needs the reviewer's
vote (:func:`needs_grasp_vote`: as for images, one vote each, two for the ``--overlap`` share of
the images, one more for a tie), leaving out images the reviewer rejected whole. Priority order:
most flagged annotations first, then most annotations without support, then most missing-label
candidates, then by key; an image whose open targets this reviewer all skipped comes after the
rest.

The answers are journal lines of format 1.2 (:mod:`gkdata.curation.journal`): ``grasp_keep``,
``grasp_drop`` (a reason: a rule's name or free text), ``grasp_add`` (a suggestion accepted,
with its values and the checkpoint's identity), ``grasp_skip``, ``grasp_undo``.
:func:`grasp_edits` turns the settled ones into an image's drops and additions (``build-ajd``).
"""

from __future__ import annotations

import csv
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gkdata.grasp_ids import grasp_ids

from .claims import claim_holder, in_overlap, try_claim
from .decisions import CurationError
from .grasp_votes import GRASP_VOTES
from .journal import (
    MAX_REASON,
    JournalError,
    JournalState,
    check_reviewer,
    check_text,
    journal_path,
    read_journal,
)
from .writer import JournalWriter

__all__ = [
    "GRASP_CSV_HEADER",
    "GRASP_ORDER",
    "GraspItem",
    "GraspImage",
    "GraspReview",
    "GraspEdits",
    "load_grasp_review",
    "image_targets",
    "needs_grasp_vote",
    "grasp_queue",
    "grasp_edits",
    "read_grasp_csv",
    "apply_grasp_csv",
    "grasp_queue_listing",
]

GRASP_CSV_HEADER = ["key", "grasp_id", "decision", "reason", "reviewer"]

#: The queue's priority order, in words (review --help and --list say it).
GRASP_ORDER = (
    "most flagged grasps first, then most annotations no suggestion supports, then most "
    "missing-label suggestions, then by key; images whose open grasps you skipped come last"
)

#: The finding of an annotation no prediction supports (with suggestions).
UNSUPPORTED = "unsupported"


class GraspReviewUsageError(CurationError):
    """The per-grasp review cannot start as asked (nothing stored to review, an unknown rule)."""


@dataclass(frozen=True)
class GraspItem:
    """One grasp a reviewer is asked about.

    ``kind`` ``annotation`` (``index``: its position in the image's stored order) or
    ``suggestion`` (``index``: among the image's predictions, best first); ``grasp``: its content
    id; ``values``: ``(cx, cy, w, h, theta)`` pixels and radians; ``findings``: the rules that
    flag it (and ``unsupported``); ``score``: a suggestion's ranking score; ``best_iou``: its best
    angle-gated IoU against the other side (None without suggestions)."""

    key: str
    grasp: str
    kind: str
    index: int
    values: tuple[float, float, float, float, float]
    findings: tuple[str, ...] = ()
    score: float | None = None
    best_iou: float | None = None


@dataclass
class GraspImage:
    """One image of the per-grasp queue: its annotations (N, 5) with their ids and each rule's
    flags (N,) bool, the model's predictions (K, 5) with scores (K,) (empty without
    suggestions), and the targets in the order they are asked about (annotations in stored
    order, then suggestions best first)."""

    key: str
    grasps: np.ndarray
    ids: list[str]
    flags: dict[str, np.ndarray]
    predictions: np.ndarray
    scores: np.ndarray
    items: list[GraspItem]

    @property
    def flagged(self) -> int:
        return sum(1 for t in self.items if t.kind == "annotation" and set(t.findings) - {UNSUPPORTED})

    @property
    def unsupported(self) -> int:
        return sum(1 for t in self.items if UNSUPPORTED in t.findings)

    @property
    def candidates(self) -> int:
        return sum(1 for t in self.items if t.kind == "suggestion")


@dataclass
class GraspReview:
    """What a per-grasp review works from: every image with a target (store order), the
    journal, the rules whose findings are used, and the checkpoint of the suggestions (None
    without)."""

    images: list[GraspImage]
    state: JournalState
    rules: tuple[str, ...]
    checkpoint: dict[str, Any] | None = None
    by_key: dict[str, GraspImage] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.by_key = {im.key: im for im in self.images}


def _read_suggestions(store: Any) -> Any:
    """The store's suggestions (``gknet suggest``) through gkdata's torch-free reader."""
    try:
        from .suggestions import read_suggestions
    except ImportError:  # pragma: no cover - the reader ships with gknet suggest
        raise GraspReviewUsageError(
            "this gkdata cannot read model suggestions (gkdata.curation.suggestions is missing)"
        ) from None
    try:
        return read_suggestions(store)
    except ValueError as exc:  # a newer format
        raise CurationError(str(exc)) from None


def image_targets(
    key: str,
    grasps: np.ndarray,
    ids: Sequence[str],
    flags: Mapping[str, np.ndarray],
    sugg: Any | None = None,
    *,
    iou: float = 0.2,
    min_score: float = 0.5,
) -> list[GraspItem]:
    """The targets of one image (module docstring): ``grasps`` (N, 5), their ``ids``, each rule's
    ``flags`` (N,) bool; ``sugg`` the image's :class:`~gkdata.curation.suggestions.
    ImageSuggestions` or None; ``iou`` / ``min_score``: the suggestions' support threshold and
    the score from which an unsupported prediction is a candidate."""
    out = []
    unsupported = np.zeros(len(ids), bool)
    best = None
    if sugg is not None and not sugg.status:
        unsupported = np.asarray(sugg.unsupported(iou), bool)
        best = np.asarray(sugg.ann_best_iou, np.float32)
    for i, gid in enumerate(ids):
        found = tuple(r for r, f in flags.items() if f[i]) + ((UNSUPPORTED,) if unsupported[i] else ())
        if found:
            out.append(
                GraspItem(
                    key,
                    gid,
                    "annotation",
                    i,
                    tuple(float(v) for v in grasps[i]),  # type: ignore[arg-type]
                    found,
                    None,
                    None if best is None else float(best[i]),
                )
            )
    if sugg is not None and not sugg.status:
        cand = np.flatnonzero(sugg.candidates(iou, min_score))
        pids = grasp_ids(key, sugg.grasps) if len(sugg.grasps) else []
        for j in cand:
            out.append(
                GraspItem(
                    key,
                    pids[j],
                    "suggestion",
                    int(j),
                    tuple(float(v) for v in sugg.grasps[j]),  # type: ignore[arg-type]
                    (),
                    float(sugg.scores[j]),
                    float(sugg.pred_best_iou[j]),
                )
            )
    return out


def load_grasp_review(
    store_path: str | os.PathLike[str],
    *,
    rules: Sequence[str] = (),
    suggestions: bool = False,
) -> GraspReview:
    """Every image of the store at ``store_path`` with a target, and its journal.

    Args:
        rules: the rules whose findings count (default: every rule stored).
        suggestions: also the model's suggestions (``gknet suggest``).

    Raises:
        GraspReviewUsageError: no findings stored (run ``gkdata check-grasps`` first; not needed
            with ``suggestions``), findings stale, a rule not stored, or no suggestions stored
            when asked for.
        CurationError: the store or its journal cannot be read.
    """
    from gkdata.store import StoreError, open_store

    from .grasp_checks_store import read_grasp_checks

    try:
        state = read_journal(journal_path(store_path))
        store = open_store(store_path)
    except (StoreError, JournalError) as exc:
        raise CurationError(str(exc)) from None
    with store:
        checks = read_grasp_checks(store)
        if checks is None and not suggestions:
            raise GraspReviewUsageError(
                f"{store_path}: no findings of the store's current grasps are stored; run "
                f"'gkdata check-grasps {store_path}' first (or give --suggestions)"
            )
        chosen = tuple(rules) or (checks.rules if checks is not None else ())
        if checks is not None:
            missing = [r for r in chosen if r not in checks.rules]
            if missing:
                raise GraspReviewUsageError(
                    f"{store_path}: no findings of rule {', '.join(missing)} are stored (stored: "
                    f"{', '.join(checks.rules)}); run 'gkdata check-grasps {store_path} --rule {missing[0]}'"
                )
        elif rules:
            raise GraspReviewUsageError(
                f"{store_path}: --rule needs stored findings; run gkdata check-grasps first"
            )
        sugg = _read_suggestions(store) if suggestions else None
        if suggestions and sugg is None:
            raise GraspReviewUsageError(
                f"{store_path}: no suggestions of the store's current grasps are stored; run "
                f"'gknet suggest --checkpoint CKPT --store {store_path}' first"
            )
        iou = float(sugg.settings.get("iou", 0.2)) if sugg is not None else 0.2
        min_score = float(sugg.settings.get("min_score", 0.5)) if sugg is not None else 0.5
        images = []
        for i, key in enumerate(store.keys):
            g = store.read(key, "grasps", writeable=False)["grasps"]
            g = np.zeros((0, 5), np.float32) if g is None else np.asarray(g, np.float32)
            if checks is not None:
                a, b = int(checks.offsets[i]), int(checks.offsets[i + 1])
                ids = checks.ids[a:b]
                flags = {r: checks.flags[r][a:b] for r in chosen}
            else:
                ids, flags = grasp_ids(key, g), {}
            s_im = sugg.image(key) if sugg is not None else None
            items = image_targets(key, g, ids, flags, s_im, iou=iou, min_score=min_score)
            if not items:
                continue
            have = s_im is not None and not s_im.status
            images.append(
                GraspImage(
                    key,
                    g,
                    list(ids),
                    flags,
                    np.asarray(s_im.grasps, np.float32) if have else np.zeros((0, 5), np.float32),
                    np.asarray(s_im.scores, np.float32) if have else np.zeros(0, np.float32),
                    items,
                )
            )
    return GraspReview(images, state, chosen, dict(sugg.checkpoint) if sugg is not None else None)


def needs_grasp_vote(item: GraspItem, state: JournalState, reviewer: str, *, overlap: float) -> bool:
    """Does ``item`` still need ``reviewer``'s vote? Not when they voted on it; otherwise when it
    has fewer votes than its image needs (2 for the ``overlap`` share of the images:
    :func:`gkdata.curation.claims.in_overlap`, else 1), or its votes are tied."""
    v = [e for e in state.grasp_votes.get((item.key, item.grasp), {}).values() if e.decision in GRASP_VOTES]
    if any(e.reviewer == reviewer for e in v):
        return False
    against = sum(e.decision == "grasp_drop" for e in v)
    return len(v) < (2 if in_overlap(item.key, overlap) else 1) or 2 * against == len(v) > 0


def _rejected_by(state: JournalState, key: str, reviewer: str) -> bool:
    e = state.votes.get(key, {}).get(reviewer)
    return e is not None and e.decision == "reject"


def open_items(im: GraspImage, state: JournalState, reviewer: str, *, overlap: float) -> list[GraspItem]:
    """The targets of ``im`` that still need ``reviewer``'s vote (none once they rejected the image)."""
    if _rejected_by(state, im.key, reviewer):
        return []
    return [t for t in im.items if needs_grasp_vote(t, state, reviewer, overlap=overlap)]


def _skipped_all(items: Sequence[GraspItem], state: JournalState, reviewer: str) -> bool:
    def skipped(t: GraspItem) -> bool:
        e = state.grasp_votes.get((t.key, t.grasp), {}).get(reviewer)
        return e is not None and e.decision == "grasp_skip"

    return bool(items) and all(skipped(t) for t in items)


def grasp_queue(review: GraspReview, reviewer: str, *, overlap: float = 0.0) -> list[GraspImage]:
    """The images with a target that still needs ``reviewer``'s vote, in :data:`GRASP_ORDER`."""
    rows = []
    for im in review.images:
        items = open_items(im, review.state, reviewer, overlap=overlap)
        if items:
            rows.append((im, _skipped_all(items, review.state, reviewer)))
    rows.sort(key=lambda r: (r[1], -r[0].flagged, -r[0].unsupported, -r[0].candidates, r[0].key))
    return [im for im, _ in rows]


def grasp_queue_listing(queue: Sequence[GraspImage], store: str) -> dict[str, Any]:
    """The ``review --grasps --list --json`` object: the store, the order, each queued image
    with its counts and targets."""
    return {
        "store": store,
        "order": GRASP_ORDER,
        "images": len(queue),
        "queue": [
            {
                "position": i + 1,
                "key": im.key,
                "flagged": im.flagged,
                "unsupported": im.unsupported,
                "suggestions": im.candidates,
                "grasps": [
                    {"grasp_id": t.grasp, "kind": t.kind, "index": t.index, "findings": list(t.findings)}
                    for t in im.items
                ],
            }
            for i, im in enumerate(queue)
        ],
    }


@dataclass
class GraspEdits:
    """What the settled per-grasp decisions do to one image: the content ids of annotations
    dropped, with each drop's reason and voters; the suggestions added (values (5,), the settled
    entry: voters, suggestion with its checkpoint)."""

    drops: dict[str, Any] = field(default_factory=dict)
    adds: list[Any] = field(default_factory=list)


def grasp_edits(state: JournalState) -> dict[str, GraspEdits]:
    """``key -> GraspEdits`` of the settled per-grasp decisions of a replayed journal: a settled
    ``grasp_drop`` drops the annotation of that id (a drop of a suggestion's id that is no
    annotation does nothing: the suggestion is not added); a settled ``grasp_add`` adds its
    suggestion's values (once per id, in journal order). Conflicts, keeps and skips change
    nothing."""
    out: dict[str, GraspEdits] = {}
    for (key, gid), e in sorted(state.grasp_effective.items(), key=lambda kv: kv[1].line):
        if e.decision == "grasp_drop":
            out.setdefault(key, GraspEdits()).drops[gid] = e
        elif e.decision == "grasp_add":
            out.setdefault(key, GraspEdits()).adds.append(e)
    return out


#: One CSV per-grasp decision: (key, grasp id, journal decision, reason, reviewer, suggestion, line).
GraspCsvRow = tuple[str, str, str, "str | None", str, "dict[str, Any] | None", int]


def _known_grasps(review: GraspReview, store_path: str) -> dict[str, dict[str, GraspItem]]:
    """``key -> grasp id -> item`` of every annotation of the store (kind annotation) and every
    stored suggestion target (kind suggestion)."""
    from gkdata.store import StoreError, open_store

    known: dict[str, dict[str, GraspItem]] = {}
    try:
        with open_store(store_path) as store:
            for key in store.keys:
                g = store.read(key, "grasps", writeable=False)["grasps"]
                g = np.zeros((0, 5), np.float32) if g is None else np.asarray(g, np.float32)
                known[key] = {
                    gid: GraspItem(key, gid, "annotation", i, tuple(float(v) for v in g[i]))  # type: ignore[arg-type]
                    for i, gid in enumerate(grasp_ids(key, g))
                }
    except StoreError as exc:
        raise CurationError(str(exc)) from None
    for im in review.images:
        for t in im.items:
            if t.kind == "suggestion":
                known.setdefault(t.key, {}).setdefault(t.grasp, t)
    return known


def read_grasp_csv(
    path: str | os.PathLike[str],
    reviewer: str,
    known: Mapping[str, Mapping[str, GraspItem]],
    checkpoint: Mapping[str, Any] | None,
) -> tuple[list[GraspCsvRow], list[str]]:
    """The good rows of a per-grasp CSV ``key,grasp_id,decision,reason,reviewer`` and its bad
    lines (``FILE:LINE: why``). ``decision``: ``keep`` or ``drop`` for an annotation, ``add`` or
    ``drop`` for a stored suggestion (``known``); ``drop`` needs a reason; an empty reviewer is
    ``reviewer``; a grasp on several rows of one reviewer records none of them (rows of several
    reviewers on one grasp are their votes).

    Raises:
        CurationError: the file cannot be read. GraspReviewUsageError: no header.
    """
    from gkdata.inputs import TEXT_CAPS, InputError, excerpt, read_text

    try:
        text = read_text(path, TEXT_CAPS["csv"], what="CSV file")
    except InputError as exc:
        raise CurationError(str(exc)) from None
    try:
        rows = list(csv.reader(text.splitlines()))
    except csv.Error as exc:
        raise GraspReviewUsageError(f"{path}: not a CSV file ({exc})") from None
    if not rows or [c.strip() for c in rows[0]] != GRASP_CSV_HEADER:
        got = excerpt(",".join(rows[0])) if rows else "an empty file"
        raise GraspReviewUsageError(f"{path}:1: expected the header {','.join(GRASP_CSV_HEADER)}; got {got}")
    good: list[GraspCsvRow] = []
    bad: list[str] = []
    lines: dict[tuple[str, str, str], list[int]] = {}
    for n, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        where = f"{path}:{n}"
        if len(row) != 5:
            bad.append(f"{where}: expected 5 columns {','.join(GRASP_CSV_HEADER)}; got {len(row)}")
            continue
        key, gid, decision, reason, who = (c.strip() for c in row)
        item = known.get(key, {}).get(gid)
        if key not in known:
            bad.append(f"{where}: no sample {excerpt(key)} in the store")
            continue
        if item is None:
            hint = (
                ""
                if checkpoint is not None or decision != "add"
                else " (an add names a stored suggestion: give --suggestions)"
            )
            bad.append(
                f"{where}: sample {excerpt(key)} has no grasp or stored suggestion {excerpt(gid)}{hint}"
            )
            continue
        allowed = ("keep", "drop") if item.kind == "annotation" else ("add", "drop")
        if decision not in allowed:
            bad.append(
                f"{where}: a {item.kind}'s decision must be {' or '.join(allowed)} (value {excerpt(decision)})"
            )
            continue
        if decision == "drop" and not reason:
            bad.append(f"{where}: a drop needs a reason (a rule's name or free text)")
            continue
        try:
            who = check_reviewer(who or reviewer)
            if reason:
                check_text(reason, "reason", MAX_REASON)
        except ValueError as exc:
            bad.append(f"{where}: {exc}")
            continue
        sugg = None
        if decision == "add":
            sugg = {"values": list(item.values), "score": item.score, "checkpoint": dict(checkpoint or {})}
        good.append((key, gid, f"grasp_{decision}", reason or None, who, sugg, n))
        lines.setdefault((key, gid, who), []).append(n)
    repeated = {t: ns for t, ns in lines.items() if len(ns) > 1}
    for (key, gid, who), ns in repeated.items():
        bad.append(
            f"{path}:{ns[0]}: grasp {gid} of {excerpt(key)} has {len(ns)} rows for {who} (lines "
            f"{', '.join(map(str, ns))}); none recorded"
        )
    return [g for g in good if (g[0], g[1], g[4]) not in repeated], bad


@dataclass
class GraspApplyResult:
    """What ``review --grasps --apply`` did: rows recorded, bad lines, rows left out because
    another session held their image (each ``FILE:LINE: ...``)."""

    recorded: int
    bad: list[str]
    held: list[str]


def apply_grasp_csv(
    store_path: str, path: str | os.PathLike[str], reviewer: str, *, suggestions: bool = False
) -> GraspApplyResult:
    """Record the good rows of the per-grasp CSV at ``path`` (:func:`read_grasp_csv`) in the
    journal of ``store_path`` (``"source": "csv"``), under the locks of an image ``--apply``: the
    reviewer lock of every name the rows record for, held throughout (refused while a session of
    one of them runs), and each image's claim (a row whose image another session holds is left
    out: :attr:`GraspApplyResult.held`). ``add`` rows need the stored suggestions
    (``suggestions``: read them; their checkpoint's identity goes into each line).

    Raises:
        CurationError: the CSV or the journal cannot be used; a reviewer of the CSV is reviewing
            now (nothing recorded). GraspReviewUsageError: no header, nothing stored to review.
    """
    from .grasp_votes import checkpoint_identity

    review = (
        load_grasp_review(store_path, suggestions=True)
        if suggestions
        else GraspReview([], read_journal(journal_path(store_path)), ())
    )
    known = _known_grasps(review, store_path)
    ck = checkpoint_identity(review.checkpoint) if review.checkpoint is not None else None
    good, bad = read_grasp_csv(path, reviewer, known, ck)
    names = sorted({g[4] for g in good})
    held: list[str] = []
    recorded = 0
    try:
        with JournalWriter(store_path, reviewer=names[0] if names else reviewer, also_as=names[1:]) as w:
            by_key: dict[str, list[GraspCsvRow]] = {}
            for g in good:
                by_key.setdefault(g[0], []).append(g)
            for key, rows in by_key.items():
                claim = try_claim(store_path, key, rows[0][4])
                if claim is None:
                    holder = claim_holder(store_path, key) or " (another review session)"
                    held += [
                        f"{path}:{r[6]}: sample {key!r} is held by{holder} right now; not recorded (apply again later)"
                        for r in rows
                    ]
                    continue
                with claim:
                    for _, gid, decision, reason, who, sugg, _n in rows:
                        w.record(
                            key,
                            decision,
                            reason=reason,
                            reviewer=who,
                            source="csv",
                            grasp=gid,
                            suggestion=sugg,
                        )
                        recorded += 1
    except JournalError as exc:
        raise CurationError(str(exc)) from None
    except OSError as exc:
        raise CurationError(
            f"{store_path}: could not record the decisions in its journal ({exc.strerror or exc})"
        ) from None
    return GraspApplyResult(recorded, bad, held)
