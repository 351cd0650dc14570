"""The Jacquard writer: the five files of one image, the grasp lines with jaw-size repeats."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from gkdata.geometry import normalize_angle

from . import files
from .cameras import stereo_depth
from .options import SynthImage


def _jacquard_lines(g: np.ndarray, rng: np.random.Generator) -> tuple[list[str], np.ndarray]:
    """Grasp lines with jaw-size repeats, and the grasps exactly as the text says."""
    lines, rows = [], []
    g64 = g.astype(np.float64)
    # the random draws one grasp after the other (the stream stays that of the per-grasp loop this
    # was); the rounding of all jaw sizes in one call; Python floats for the text from then on
    factors = [rng.choice([0.5, 1.0, 1.5], int(rng.integers(1, 4)), replace=False) for _ in range(len(g64))]
    jaws = (
        np.round(np.concatenate(factors) * np.repeat(g64[:, 3], [len(f) for f in factors]), 4).tolist()
        if factors
        else []
    )
    k = 0
    for (x, y, w, _, t), f in zip(g64.tolist(), factors):
        deg = f"{math.degrees(t):.4f}"
        xs, ys, ws = f"{x:.5f}", f"{y:.5f}", f"{w:.1f}"
        base = f"{xs};{ys};{deg};{ws}"
        head = (float(xs), float(ys), float(ws))
        rad = math.radians(float(deg))
        for j in sorted(set(jaws[k : k + len(f)])):
            js = f"{j:.4f}"
            lines.append(f"{base};{js}")
            rows.append((*head, float(js), rad))
        k += len(f)
    arr = np.asarray(rows, np.float64).reshape(-1, 5)
    out = arr.astype(np.float32)
    out[:, 4] = normalize_angle(out[:, 4])
    return lines, out


def write_jacquard(
    out: Path,
    obj: str,
    view: int,
    rgb: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    g: np.ndarray,
    rng: np.random.Generator,
    compression: str = "format",
    plant: Callable[[list[str], np.ndarray, str], tuple[list[str], np.ndarray, dict]] | None = None,
) -> tuple[SynthImage, Callable[[], None]]:
    """The image's stereo depth and grasp lines (drawn from ``rng`` now) and the function that
    writes its five files. ``plant(lines, grasps, key)``: per-grasp defects planted in the lines
    (:func:`gkdata.synth.defects.plant_grasp_defects`), its record added to the image's meta."""
    folder = out / obj
    folder.mkdir(exist_ok=True)  # several workers may race to create it: exist_ok
    key = f"{view}_{obj}"
    stereo = stereo_depth(depth, rng, mask)
    lines, truth = _jacquard_lines(g, rng)
    record: dict = {}
    if plant is not None:
        lines, truth, record = plant(lines, truth, key)
    p = folder / key
    mask255 = mask * 255

    def write() -> None:
        files.write_png(Path(f"{p}_RGB.png"), rgb, compression)
        files.write_png(Path(f"{p}_mask.png"), mask255, compression)
        files.write_tiff(Path(f"{p}_perfect_depth.tiff"), depth, compression)
        files.write_tiff(Path(f"{p}_stereo_depth.tiff"), stereo, compression)
        files.write_bytes(Path(f"{p}_grasps.txt"), ("\r\n".join(lines) + ("\r\n" if lines else "")).encode())

    # stereo_depth holds the file's values here; _one_image turns them into the readers' (holes NaN)
    # only for the images it keeps
    return SynthImage(
        key,
        obj,
        "",
        rgb,
        depth,
        mask,
        truth,
        np.zeros((0, 5), np.float32),
        stereo_depth=stereo,
        meta={"lines": len(lines), **record},
    ), write
