"""What ``gkdata demo`` shows of its model: the held-out test images with the trained model's best
grasp beside their annotations (hit or miss), and the training curves (loss, validation top-1 per
epoch), as rerun entities in ``OUT/demo.rrd`` and as one picture, ``OUT/demo.png``, to look at
without a viewer.

Entities (rerun, beside the first sample's ``/{store}/{key}/...`` of :func:`gkdata.viz.log_sample`):

* ``demo/test/rgb``, ``demo/test/annotations`` (every ground-truth rectangle, blue),
  ``demo/test/prediction`` (the model's top-1, green when it is correct by the rectangle metric,
  red when not; labelled ``hit 0.87`` / ``miss 0.42`` with its score), ``demo/test/key`` (a text
  line: the sample key and the result), one test image per step of the ``test_image`` timeline;
* ``demo/train/loss`` and ``demo/train/val_top1`` (percent): scalars on the ``epoch`` timeline.

Coordinates are the store's pixels (CONVENTIONS.md); a prediction's ``h`` is the evaluation's
fixed height, as the metric scores it.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gkdata.geometry import grasps_to_corners
from gkdata.inputs import TEXT_CAPS, read_text

__all__ = ["HeldOutView", "read_curves", "heldout_views", "log_demo", "draw_demo_png", "PNG_WIDTH"]

#: width of demo.png in pixels (its height follows from the number of test images shown)
PNG_WIDTH = 1000
_THUMB, _COLS, _CAPTION, _SHOWN = 160, 6, 18, 12
_HIT, _MISS, _GT = (30, 170, 30), (225, 30, 30), (40, 110, 255)  # RGB


@dataclass
class HeldOutView:
    """One held-out image: ``rgb`` (H, W, 3) uint8, ``annotations`` (N, 5) and ``prediction``
    (5,) or None (no grasp decoded) in store pixels, ``hit`` (top-1 correct) and its ``score``."""

    key: str
    rgb: np.ndarray
    annotations: np.ndarray
    prediction: np.ndarray | None
    hit: bool
    score: float | None


def read_curves(run_dir: str | Path) -> dict[str, list[Any]]:
    """The per-epoch curves of a training run from its ``epochs.csv``: ``{"epoch": [int],
    "train_loss": [float], "val_top1": [float or None]}`` (val_top1 a fraction; None without a
    val split)."""
    path = Path(run_dir) / "epochs.csv"
    rows = list(csv.DictReader(io.StringIO(read_text(path, TEXT_CAPS["json"], what="epochs log"))))

    def num(v: str | None) -> float | None:
        try:
            x = float(v) if v not in (None, "") else None
        except ValueError:
            return None
        return x if x is not None and math.isfinite(x) else None

    return {
        "epoch": [int(r["epoch"]) for r in rows],
        "train_loss": [num(r.get("train_loss")) for r in rows],
        "val_top1": [num(r.get("val_top1")) for r in rows],
    }


def heldout_views(store: Any, per_sample: list[dict[str, Any]]) -> list[HeldOutView]:
    """The test images of an evaluation (``evaluate_model(..., keep_predictions=1)["per_sample"]``),
    in its order, read from ``store`` (an open :class:`gkdata.store.GraspStore`)."""
    views = []
    for row in per_sample:
        got = store.read(row["key"], ("rgb", "grasps"))
        best = row.get("best") or []
        views.append(
            HeldOutView(
                key=str(row["key"]),
                rgb=got["rgb"],
                annotations=np.zeros((0, 5), np.float32) if got["grasps"] is None else got["grasps"],
                prediction=np.asarray(best[0], np.float32) if best else None,
                hit=bool(row["top1"]),
                score=row.get("score"),
            )
        )
    return views


def _strips(g: np.ndarray) -> np.ndarray:
    c = grasps_to_corners(np.asarray(g, np.float32).reshape(-1, 5))
    return np.concatenate([c, c[:, :1]], axis=1)


def _label(v: HeldOutView) -> str:
    if v.prediction is None:
        return "miss: no grasp"
    return (
        f"{'hit' if v.hit else 'miss'} {v.score:.2f}" if v.score is not None else ("hit" if v.hit else "miss")
    )


def log_demo(rec: Any, views: list[HeldOutView], curves: dict[str, list[Any]] | None) -> None:
    """Log the test images with their predictions and the training curves to ``rec`` (a
    ``rerun.RecordingStream``; entities in the module docstring)."""
    import rerun as rr

    rec.reset_time()  # off the "sample" timeline of gkdata.viz.log_sample
    for i, v in enumerate(views):
        rec.set_time("test_image", sequence=i)
        rec.log("demo/test/rgb", rr.Image(v.rgb, color_model="RGB"))
        rec.log("demo/test/annotations", rr.LineStrips2D(_strips(v.annotations), colors=_GT, radii=0.4))
        if v.prediction is None:
            rec.log("demo/test/prediction", rr.Clear(recursive=False))
        else:
            rec.log(
                "demo/test/prediction",
                rr.LineStrips2D(
                    _strips(v.prediction), colors=_HIT if v.hit else _MISS, radii=1.2, labels=[_label(v)]
                ),
            )
        rec.log("demo/test/key", rr.TextLog(f"{v.key}: {_label(v)}"))
    if curves:
        rec.reset_time()
        for e, loss, top1 in zip(curves["epoch"], curves["train_loss"], curves["val_top1"]):
            rec.set_time("epoch", sequence=int(e))
            if loss is not None:
                rec.log("demo/train/loss", rr.Scalars(float(loss)))
            if top1 is not None:
                rec.log("demo/train/val_top1", rr.Scalars(100.0 * float(top1)))


def _text(
    img: np.ndarray, s: str, org: tuple[int, int], colour: tuple[int, int, int], scale: float = 0.45
) -> None:
    cv2.putText(img, s, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _wrap(text: str, width: int, scale: float) -> list[str]:
    """``text`` in lines of at most ``width`` pixels in :func:`_text`'s font (greedy, by words)."""
    lines: list[str] = []
    for word in text.split():
        trial = f"{lines[-1]} {word}" if lines else word
        if lines and cv2.getTextSize(trial, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] <= width:
            lines[-1] = trial
        else:
            lines.append(word)
    return lines or [""]


def _curves_panel(curves: dict[str, list[Any]] | None, width: int, height: int) -> np.ndarray:
    """Loss (orange, left axis from 0) and validation top-1 (blue, right axis 0-100 %) per epoch."""
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 60, 60, 30, 40
    x0, x1, y0, y1 = left, width - right, top, height - bottom
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    _text(
        img,
        "training: loss (orange, left) and validation top-1 % (blue, right) per epoch",
        (x0, 20),
        (0, 0, 0),
    )
    if not curves or not curves["epoch"]:
        _text(img, "no training (--train-epochs 0)", (x0 + 10, (y0 + y1) // 2), (0, 0, 0))
        return img
    ep = curves["epoch"]
    lo_e, hi_e = min(ep), max(ep)
    losses = [v for v in curves["train_loss"] if v is not None]
    lmax = max(losses) * 1.1 if losses else 1.0

    def px(e: float) -> int:
        return int(round(x0 + (x1 - x0) * ((e - lo_e) / (hi_e - lo_e) if hi_e > lo_e else 0.5)))

    def py(frac: float) -> int:
        return int(round(y1 - (y1 - y0) * frac))

    for e in ep:  # x ticks
        cv2.line(img, (px(e), y1), (px(e), y1 + 4), (0, 0, 0), 1)
        _text(img, str(e), (px(e) - 4, y1 + 18), (0, 0, 0))
    _text(img, "epoch", ((x0 + x1) // 2 - 20, height - 6), (0, 0, 0))
    for k in range(5):  # y ticks: loss left, percent right
        f = k / 4
        cv2.line(img, (x0 - 4, py(f)), (x0, py(f)), (0, 0, 0), 1)
        _text(img, f"{lmax * f:.2g}", (4, py(f) + 4), (230, 120, 0))
        cv2.line(img, (x1, py(f)), (x1 + 4, py(f)), (0, 0, 0), 1)
        _text(img, f"{100 * f:.0f}", (x1 + 8, py(f) + 4), (40, 90, 220))
        if 0 < k < 4:
            cv2.line(img, (x0 + 1, py(f)), (x1 - 1, py(f)), (235, 235, 235), 1)
    for key, colour, norm in (("train_loss", (230, 120, 0), lmax), ("val_top1", (40, 90, 220), 1.0)):
        pts = [(px(e), py(v / norm)) for e, v in zip(ep, curves[key]) if v is not None]
        for a, b in zip(pts, pts[1:]):
            cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 3, colour, -1, cv2.LINE_AA)
    return img


def _thumb(v: HeldOutView) -> np.ndarray:
    h, w = v.rgb.shape[:2]
    s = _THUMB / max(h, w)
    img = np.full((_THUMB + _CAPTION, _THUMB, 3), 255, np.uint8)
    small = cv2.resize(v.rgb, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    img[: small.shape[0], : small.shape[1]] = small

    def poly(on: np.ndarray, g: np.ndarray, colour: tuple[int, int, int], thick: int) -> None:
        for c in grasps_to_corners(np.asarray(g, np.float32).reshape(-1, 5)):
            # pixel centres: image pixel p is at thumbnail (p + 0.5) s - 0.5
            q = np.round(((c + 0.5) * s - 0.5) * 16).astype(np.int32)
            cv2.polylines(on, [q], True, colour, thick, cv2.LINE_AA, shift=4)

    # the annotations (often a hundred overlapping rectangles) at 30 % opacity: the object shows
    layer = img.copy()
    poly(layer, v.annotations, _GT, 1)
    img = cv2.addWeighted(layer, 0.3, img, 0.7, 0.0)
    if v.prediction is not None:
        poly(img, v.prediction, _HIT if v.hit else _MISS, 2)
    _text(img, _label(v), (3, _THUMB + 13), _HIT if v.hit else _MISS)
    return img


def draw_demo_png(views: list[HeldOutView], curves: dict[str, list[Any]] | None, title: str) -> np.ndarray:
    """The demo's picture, (H, PNG_WIDTH, 3) uint8 RGB: ``title``, the training curves, then up to
    12 test images (the misses first, then hits, each in the evaluation's order) with every
    annotation in thin, faint blue and the model's top-1 grasp in green (hit) or red (miss)."""
    shown = ([v for v in views if not v.hit] + [v for v in views if v.hit])[:_SHOWN]
    rows = max(1, math.ceil(len(shown) / _COLS))
    lines = _wrap(title, PNG_WIDTH - 16, 0.5)
    head, curves_h, grid_head = 8 + 20 * len(lines), 240, 26
    cell_w = PNG_WIDTH // _COLS
    height = head + curves_h + grid_head + rows * (_THUMB + _CAPTION + 8)
    img = np.full((height, PNG_WIDTH, 3), 255, np.uint8)
    for k, line in enumerate(lines):
        _text(img, line, (8, 21 + 20 * k), (0, 0, 0), 0.5)
    img[head : head + curves_h] = _curves_panel(curves, PNG_WIDTH, curves_h)
    hits = sum(v.hit for v in views)
    y = head + curves_h
    _text(
        img,
        f"test images: {hits} of {len(views)} top-1 hits; shown: {len(shown)}, misses first "
        "(blue: annotations; green / red: the model's best grasp, hit / miss)",
        (8, y + 18),
        (0, 0, 0),
    )
    if not shown:
        _text(img, "no held-out test images", (8, y + 50), (0, 0, 0))
    for i, v in enumerate(shown):
        r, c = divmod(i, _COLS)
        t = _thumb(v)
        oy, ox = y + grid_head + r * (_THUMB + _CAPTION + 8), c * cell_w + (cell_w - _THUMB) // 2
        img[oy : oy + t.shape[0], ox : ox + t.shape[1]] = t
    return img
