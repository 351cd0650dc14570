"""The Cornell writer: one frame's image, rectangles and point cloud; the backgrounds and maps."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gkdata.geometry import grasps_to_corners

from . import files
from .cameras import camera_noise, cornell_rays
from .options import SynthImage
from .scenes import board_image
from .text import format_rows


def _cornell_text(g: np.ndarray, rng: np.random.Generator, *, nan_rect: bool) -> tuple[str, np.ndarray]:
    """4 corner lines per rectangle, random winding (p0->p1 stays the opening edge), CRLF with
    some LF, trailing spaces; optionally one rectangle with NaN corners (not in the truth)."""
    lines = []
    corners = grasps_to_corners(g).astype(np.float64)
    truth_rows = []
    for c in corners:
        if rng.random() < 0.5:
            c = c[[1, 0, 3, 2]]
        c = np.round(c, 3)
        for j, (x, y) in enumerate(c):
            lines.append(f"{x:g} {y:g}" + (" " if j < 3 else ""))
        truth_rows.append(c)
    if nan_rect:
        at = int(rng.integers(0, len(lines) // 4 + 1)) * 4
        lines[at:at] = ["NaN NaN ", "300 305 ", "321 305 ", "NaN NaN"]
    text = ""
    for ln in lines:
        text += ln + ("\n" if (rng.random() < 0.1) else "\r\n")
    from gkdata.geometry import corners_to_grasps

    truth = (
        corners_to_grasps(np.asarray(truth_rows, np.float32).reshape(-1, 4, 2))
        if truth_rows
        else np.zeros((0, 5), np.float32)
    )
    return text, truth


def _pcd_points(
    z: np.ndarray, depth_m: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The PCD rows of a frame: (points (N, 3) mm in a robot-base-like frame, rgb floats (N,),
    pixel indices (N,)), one per pixel where ``depth_m`` is finite. ``z``: the camera z of each
    pixel (:func:`cornell_points`). The points are moved to CORNELL_CAMERA's base origin and
    rotated by _ROT, so their Euclidean range, which readers take as depth, is the range from
    the base."""
    idx = np.flatnonzero(np.isfinite(depth_m.reshape(-1)))
    k = cornell_rays()
    pts = k["ray_pcd"][idx] * z.reshape(-1)[idx, None]
    pts -= k["base_pcd"]
    pts *= 1000.0
    return pts, rng.uniform(4.0e6, 1.6e7, len(idx)), idx


def _pcd_format(pts: np.ndarray, rgbf: np.ndarray, idx: np.ndarray) -> bytes:
    """PCD v0.7 ASCII of :func:`_pcd_points`' points, packed colours and pixel indices (no random
    draws: the writer threads run it). Rows are ``"%.6f %.6f %.6f %.4e %d"``, formatted by array
    arithmetic (format_rows), ~4.5x faster than Python's %-formatting of 300k rows
    (benchmarks/bench_synth.py)."""
    body = format_rows(
        [("f", pts[:, 0], 6), ("f", pts[:, 1], 6), ("f", pts[:, 2], 6), ("e", rgbf, 4), ("d", idx, 0)]
    )
    head = (
        "# .PCD v.7 - Point Cloud Data file format\nVERSION .7\nFIELDS x y z rgb index\nSIZE 4 4 4 4 4\nTYPE F F F F U\n"
        f"COUNT 1 1 1 1 1\nWIDTH {len(idx)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(idx)}\nDATA ascii\n"
    )
    return head.encode() + body


def write_cornell(
    out: Path,
    num: int,
    obj: str,
    rgb: np.ndarray,
    z: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    good: np.ndarray,
    bad: np.ndarray,
    rng: np.random.Generator,
    compression: str = "format",
) -> SynthImage:
    folder = out / f"{num // 100:02d}"
    folder.mkdir(exist_ok=True)
    key = f"pcd{num:04d}"
    d = depth.astype(np.float32).copy()
    d[rng.random(d.shape) < 0.02] = np.nan  # pixels without a point
    d[cv2.morphologyEx(mask, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0] = np.nan  # object edges
    nan_rect = rng.random() < 0.15
    pos_text, pos = _cornell_text(good, rng, nan_rect=nan_rect)
    empty_neg = rng.random() < 0.15
    neg_text, neg = (
        ("", np.zeros((0, 5), np.float32)) if empty_neg else _cornell_text(bad, rng, nan_rect=False)
    )
    points = _pcd_points(z, d, rng)  # the draws now; the text (~3/4 of a frame's time) in the writer

    def write() -> None:
        files.write_png(folder / f"{key}r.png", rgb, compression, cornell=True)
        files.write_bytes(folder / f"{key}cpos.txt", pos_text.encode())
        files.write_bytes(folder / f"{key}cneg.txt", neg_text.encode())
        files.write_bytes(folder / f"{key}.txt", _pcd_format(*points))

    return SynthImage(
        key, obj, "", rgb, d, mask, pos, neg, meta={"nan_rectangle": nan_rect, "empty_cneg": empty_neg}
    ), write


CORNELL_BACKGROUNDS = 2


def background_of(i: int) -> int:
    """The background frame of Cornell image ``i``: its board is the frame's table."""
    return i % CORNELL_BACKGROUNDS


def _z_text(images: list[dict[str, Any]]) -> str:
    """The download's ``z.txt``: one line per positive rectangle, ``<image id> <object id>
    <description> <background id>`` (image ``0100`` for ``pcd0100``; the description is the object
    kind; the background the number of the frame's ``pcdbNNNN``); a frame without a positive
    rectangle gets one line, so that every frame has its object id."""
    lines = []
    for i, im in enumerate(images):
        line = f"{im['key'][3:]} {im['object_id']} {im['kind']} {background_of(i) + 1}\n"
        lines.append(line * max(1, int(im["grasps"])))
    return "".join(lines)


def write_cornell_extras(out: Path, images: list[dict[str, Any]], rng: np.random.Generator) -> None:
    """The backgrounds, ``backgroundMapping.txt``, ``z.txt`` (object ids, as the download has them)
    and ``object_map.txt`` (the same ids for ``--object-map``)."""
    bg_dir = out / "backgrounds"
    bg_dir.mkdir(exist_ok=True)
    names = []
    for b in range(CORNELL_BACKGROUNDS):
        img = camera_noise(board_image(b), np.random.default_rng([b, 8]))
        name = f"pcdb{b + 1:04d}r.png"
        files.write_png(bg_dir / name, img, cornell=True)
        names.append(name)
    mapping = "".join(f"{im['key']}r.png {names[background_of(i)]}\r\n" for i, im in enumerate(images))
    files.write_bytes(out / "backgroundMapping.txt", mapping.encode())
    files.write_bytes(
        out / "object_map.txt", "".join(f"{im['key']} {im['object_id']}\n" for im in images).encode()
    )
    files.write_bytes(out / "z.txt", _z_text(images).encode())
    for i, im in enumerate(images):
        im["background"] = names[background_of(i)][:8]
