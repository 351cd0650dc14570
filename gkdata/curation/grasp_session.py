"""One per-grasp review session (``gkdata review STORE --grasps``): each queued image claimed
(:mod:`.claims`, as the image review does), shown in rerun with every annotation coloured by its
findings and the model's suggestions drawn apart, and each of its open grasps asked about through
a callback; every answer recorded in the journal (fsync'd) at once.

Recording layout (under ``review/<key>/``, the image review's root): ``rgb``, ``mask``,
``grasps/ok`` (annotations without a finding, green), ``grasps/<rule>`` (the annotations a rule
flags, in :data:`gkdata.curation.grasp_checks_view.RULE_COLORS`; ``unsupported`` grey),
``suggestions`` (the model's predictions, white, labelled with their score), ``current`` (the
grasp asked about, thick, yellow) and ``info`` (a text panel); the ``queue`` timeline counts the
questions asked. rerun is imported inside the functions.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gkdata.geometry import grasps_to_corners

from .claims import try_claim
from .decisions import CurationError
from .grasp_review import GraspImage, GraspItem, GraspReview, open_items
from .writer import JournalWriter

__all__ = ["GRASP_ACTIONS", "GraspSummary", "parse_grasp_action", "log_grasp_image", "run_grasp_review"]

#: What a typed answer means at the per-grasp prompt.
GRASP_ACTIONS = {
    "k": "keep",
    "keep": "keep",
    "d": "drop",
    "drop": "drop",
    "a": "add",
    "add": "add",
    "s": "skip",
    "skip": "skip",
    "u": "undo",
    "undo": "undo",
    "r": "reject",
    "reject": "reject",
    "n": "next",
    "next": "next",
    "q": "quit",
    "quit": "quit",
}

#: colour of annotations without a finding, of suggestions, of the grasp asked about
_OK, _SUGGESTION, _CURRENT, _UNSUPPORTED = (0, 200, 0), (255, 255, 255), (255, 230, 0), (160, 160, 160)


def parse_grasp_action(text: str) -> str | None:
    """``keep``, ``drop``, ``add``, ``skip``, ``undo``, ``reject`` (the whole image), ``next``
    (leave the image for now), ``quit``, or None for a typed answer that is none of them."""
    return GRASP_ACTIONS.get(text.strip().lower())


@dataclass
class GraspSummary:
    """What a per-grasp session did: grasp decisions, image rejects and undos recorded, images
    of the queue left."""

    decided: int
    rejected: int
    undone: int
    left: int
    total: int
    journal: Path
    rrd: Path | None = None


#: ``ask(item, image, position, total) -> (action, reason)``: the reviewer's answer on one grasp
#: (``position`` of ``total`` open grasps of the image); ``drop`` and ``reject`` carry a reason.
GraspAsk = Callable[[GraspItem, GraspImage, int, int], tuple[str, "str | None"]]
Say = Callable[[str, bool], None]


def _strips(grasps: np.ndarray) -> np.ndarray:
    c = grasps_to_corners(np.asarray(grasps, np.float32).reshape(-1, 5))
    return np.concatenate([c, c[:, :1]], axis=1)


def log_grasp_image(rec: Any, sample: Any, im: GraspImage, *, position: int, total: int) -> None:
    """Log one image of the per-grasp queue (module docstring's layout)."""
    import rerun as rr

    from .grasp_checks_view import RULE_COLORS
    from .viewer import review_paths

    root = review_paths(im.key)["rgb"].rsplit("/", 1)[0]
    rec.set_time("queue", sequence=int(position))
    if sample.rgb is not None:
        rec.log(f"{root}/rgb", rr.Image(np.asarray(sample.rgb), color_model="RGB"))
    if sample.mask is not None:
        rec.log(
            f"{root}/mask",
            rr.SegmentationImage((np.asarray(sample.mask) > 0).astype(np.uint8), draw_order=1.0),
        )
    by_rule: dict[str, list[int]] = {}
    flagged = set()
    for t in im.items:
        if t.kind == "annotation":
            flagged.add(t.index)
            by_rule.setdefault(t.findings[0], []).append(t.index)
    ok = [i for i in range(len(im.grasps)) if i not in flagged]
    radius = rr.Radius.ui_points(1.5)
    if ok:
        rec.log(
            f"{root}/grasps/ok",
            rr.LineStrips2D(_strips(im.grasps[ok]), colors=_OK, radii=radius, draw_order=10.0),
        )
    for rule, idx in by_rule.items():
        colour = RULE_COLORS.get(rule, _UNSUPPORTED)
        labels = [f"{im.ids[i]} {rule}" for i in idx]
        rec.log(
            f"{root}/grasps/{rule}",
            rr.LineStrips2D(
                _strips(im.grasps[idx]), colors=colour, labels=labels, radii=radius, draw_order=11.0
            ),
        )
    if len(im.predictions):
        labels = [f"suggestion {j} score {float(s):.2f}" for j, s in enumerate(im.scores)]
        rec.log(
            f"{root}/suggestions",
            rr.LineStrips2D(
                _strips(im.predictions),
                colors=_SUGGESTION,
                labels=labels,
                radii=rr.Radius.ui_points(1.0),
                draw_order=12.0,
            ),
        )
    lines = [
        f"## `{im.key}`",
        "",
        f"- queue: {position} of {total}",
        f"- annotations: {len(im.grasps)}, flagged: {im.flagged}",
        f"- without a supporting suggestion: {im.unsupported}",
        f"- suggestions to consider: {im.candidates}",
    ]
    rec.log(f"{root}/info", rr.TextDocument("\n".join(lines) + "\n", media_type=rr.MediaType.MARKDOWN))


def _log_current(rec: Any, t: GraspItem, step: int) -> None:
    import rerun as rr

    from .viewer import review_paths

    root = review_paths(t.key)["rgb"].rsplit("/", 1)[0]
    rec.set_time("queue", sequence=int(step))
    label = f"{t.kind} {t.grasp} {', '.join(t.findings)}".strip()
    rec.log(
        f"{root}/current",
        rr.LineStrips2D(
            _strips(np.asarray(t.values)),
            colors=_CURRENT,
            labels=[label],
            radii=rr.Radius.ui_points(3.0),
            draw_order=20.0,
        ),
    )


def run_grasp_review(
    store_path: str,
    writer: JournalWriter,
    review: GraspReview,
    queue: list[GraspImage],
    *,
    ask: GraspAsk,
    say: Say,
    viewer: str = "spawn",
    rrd: str | None = None,
    web_port: int = 9090,
    grpc_port: int = 9876,
    overlap: float = 0.0,
    poll: float = 0.25,
) -> GraspSummary:
    """One per-grasp session over ``queue`` (:func:`~gkdata.curation.grasp_review.grasp_queue`),
    alone or beside other reviewers' sessions.

    Each step claims the next image that still has a grasp needing this reviewer's vote and that
    no other session holds, reads (under the claim) what the others recorded, logs the image and
    asks about its open grasps one by one: ``keep`` (an annotation), ``add`` (a suggestion
    accepted, recorded with its values and the checkpoint's identity), ``drop`` (with a reason:
    an annotation removed, a suggestion declined), ``skip``, ``undo`` (this reviewer's most recent
    decision, grasp or image, taken back; its grasp is asked again), ``reject`` (the whole image,
    with a reason), ``next`` (leave the image for now), ``quit``. Every answer is recorded before
    the next question; the claim is given back when the image is done. Waits (polling every
    ``poll`` s) while every image left is held by others. Ends when nothing needs this
    reviewer's vote, on ``quit``, or on Ctrl-C.

    Raises:
        CurationError: the store cannot be opened, or the viewer not started.
    """
    from gkdata.store import StoreError, open_store

    from .grasp_votes import checkpoint_identity
    from .viewer import start_review_viewer

    if viewer == "save" and rrd is None:
        rrd = f"{store_path}.review.rrd"
    if viewer == "save" and rrd is not None and Path(rrd).is_symlink():
        raise CurationError(
            f"{rrd}: is a symbolic link; the review's recording is never written through a link"
        )
    try:
        store = open_store(store_path)
    except StoreError as exc:
        raise CurationError(str(exc)) from None
    v = start_review_viewer(
        store,
        viewer,
        path=rrd,
        web_port=web_port,
        grpc_port=grpc_port,
        recording_id=f"review-grasps/{Path(store_path).name}",
        say=say,
    )
    ck = checkpoint_identity(review.checkpoint) if review.checkpoint is not None else {}
    try:
        s = _GraspSession(store_path, store, writer, review, queue, v, ask, say, overlap, poll, ck)
        summary = s.run()
    finally:
        v.close()
        store.close()
        if v.path is not None:
            say(f"wrote {v.path} (open it with: rerun {v.path})", True)
    summary.rrd = v.path
    return summary


class _GraspSession:
    def __init__(
        self,
        store_path: str,
        store: Any,
        writer: JournalWriter,
        review: GraspReview,
        queue: list[GraspImage],
        v: Any,
        ask: GraspAsk,
        say: Say,
        overlap: float,
        poll: float,
        checkpoint: dict[str, str],
    ):
        self.store_path, self.store, self.writer, self.v = store_path, store, writer, v
        self.ask, self.say, self.overlap, self.poll, self.checkpoint = ask, say, overlap, poll, checkpoint
        self.order = list(queue)
        self.by_key = {im.key: im for im in review.images}
        self.total = len(queue)
        self.decided = self.rejected = self.undone = self.steps = 0
        self.passed: set[str] = set()  # images left (next) or fully skipped in this session
        self.skipped: set[tuple[str, str]] = set()  # grasps skipped in this session
        self.again: str | None = None  # the image an undo brought back

    def _open(self, im: GraspImage) -> list[GraspItem]:
        items = open_items(im, self.writer.state, self.writer.reviewer, overlap=self.overlap)
        return [t for t in items if (t.key, t.grasp) not in self.skipped]

    def _wanted(self) -> list[GraspImage]:
        wanted = [im for im in self.order if im.key not in self.passed and self._open(im)]
        if self.again is not None:
            back = [im for im in wanted if im.key == self.again]
            wanted = back + [im for im in wanted if im.key != self.again]
        self.again = None
        return wanted

    def run(self) -> GraspSummary:
        waiting = False
        try:
            while True:
                self.writer.refresh()
                wanted = self._wanted()
                if not wanted:
                    break
                claim = None
                for im in wanted:
                    claim = try_claim(self.store_path, im.key, self.writer.reviewer)
                    if claim is None:
                        continue
                    self.writer.refresh()
                    if self._open(im):
                        break
                    claim.release()
                    claim = None
                if claim is None:
                    if not waiting:
                        self.say(
                            "  the images left are held by other reviewers: waiting (Ctrl-C stops)", False
                        )
                        waiting = True
                    time.sleep(self.poll)
                    continue
                waiting = False
                try:
                    if not self._image(self.by_key[claim.key]):
                        break
                finally:
                    claim.release()
        except KeyboardInterrupt:
            self.say("", False)
        left = sum(
            1
            for im in self.order
            if open_items(im, self.writer.state, self.writer.reviewer, overlap=self.overlap)
        )
        self.say(
            f"{self.decided} grasp decision{'s' if self.decided != 1 else ''}"
            + (
                f", {self.rejected} image{'s' if self.rejected != 1 else ''} rejected"
                if self.rejected
                else ""
            )
            + (f", {self.undone} undo{'s' if self.undone != 1 else ''}" if self.undone else "")
            + f" recorded in {self.writer.path}; {left} of {self.total} images left"
            + ("; run review --grasps again to continue" if left else ""),
            False,
        )
        return GraspSummary(self.decided, self.rejected, self.undone, left, self.total, self.writer.path)

    def _image(self, im: GraspImage) -> bool:
        """Ask about the open grasps of the claimed image ``im``; False on quit."""
        position = self.order.index(im) + 1 if im in self.order else self.total
        log_grasp_image(self.v.rec, self.store[im.key], im, position=position, total=self.total)
        self.v.rec.flush()
        self.say(
            f"[{position} of {self.total}] {im.key}  {len(im.grasps)} grasps, {im.flagged} flagged, "
            f"{im.candidates} suggestions",
            False,
        )
        while True:
            items = self._open(im)
            if not items:
                if any((t.key, t.grasp) in self.skipped for t in im.items):
                    self.passed.add(im.key)
                return True
            t = items[0]
            self.steps += 1
            _log_current(self.v.rec, t, self.steps)
            self.v.rec.flush()
            self.say(_describe(t, im), False)
            action, reason = self.ask(t, im, 1, len(items))
            if action == "quit":
                return False
            if action == "next":
                self.passed.add(im.key)
                return True
            if action == "reject":
                self.writer.record(im.key, "reject", reason=reason)
                self.rejected += 1
                return True
            if action == "undo":
                self._undo(im)
                continue
            if t.kind == "suggestion" and action in ("keep", "add"):
                sugg = {"values": list(t.values), "score": t.score, "checkpoint": self.checkpoint}
                self.writer.record(im.key, "grasp_add", grasp=t.grasp, suggestion=sugg)
            elif action == "add":
                self.say("  add accepts a suggestion; this is an annotation: keep, drop or skip it", False)
                continue
            elif action == "drop":
                self.writer.record(im.key, "grasp_drop", grasp=t.grasp, reason=reason)
            elif action == "keep":
                self.writer.record(im.key, "grasp_keep", grasp=t.grasp)
            else:  # skip
                self.writer.record(im.key, "grasp_skip", grasp=t.grasp)
                self.skipped.add((t.key, t.grasp))
            self.decided += 1

    def _undo(self, im: GraspImage) -> None:
        recent = self.writer.state.recent.get(self.writer.reviewer, [])
        if not recent:
            self.say("  nothing to undo", False)
            return
        key, gid = recent[-1]
        if gid is None:
            self.writer.record(key, "undo")
        else:
            self.writer.record(key, "grasp_undo", grasp=gid)
            self.skipped.discard((key, gid))
        self.undone += 1
        self.say(f"  undone: {key}" + (f" grasp {gid}" if gid else ""), False)
        if key != im.key:
            self.passed.discard(key)
            self.again = key
            self.say(f"  {key} is asked about again after this image", False)


def _describe(t: GraspItem, im: GraspImage) -> str:
    cx, cy, w, h, theta = t.values
    where = f"({cx:.0f}, {cy:.0f}) opening {w:.0f} jaw {h:.0f} angle {np.degrees(theta):.0f} deg"
    if t.kind == "suggestion":
        iou = "" if t.best_iou is None else f", best IoU with an annotation {t.best_iou:.2f}"
        score = "" if t.score is None else f" score {t.score:.2f}"
        return f"  suggestion {t.index + 1}{score} {t.grasp}: {where}{iou}"
    return f"  grasp {t.index + 1} of {len(im.grasps)} {t.grasp}: {where}; findings: {', '.join(t.findings)}"
