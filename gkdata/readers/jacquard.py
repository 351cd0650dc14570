"""Jacquard dataset reader: ``<root>/<object-id>/<n>_<object-id>_{RGB.png, mask.png,
perfect_depth.tiff, stereo_depth.tiff, grasps.txt}``, from folders or straight from the
dataset's zip archives (nothing is extracted to disk).

``_grasps.txt`` lines are ``x;y;theta_deg;opening;jaw`` (pixels, degrees, image y down, opening
axis ``(cos theta, sin theta)``) and become ``(x, y, opening, jaw, radians(theta))`` normalised
to ``[-pi/2, pi/2)``. Lines that repeat x;y;theta;opening with another jaw size are kept as
stored. Depths are float32 metres; the stereo depth's ``-1`` (and any other value <= 0) -> NaN.
"""

from __future__ import annotations

import re

import numpy as np

from gkdata.geometry import normalize_angle
from gkdata.readers.base import DatasetReader, SampleFiles
from gkdata.readers.common import (
    SampleError,
    SampleRef,
    SourceTree,
    basename,
    beyond_float32,
    dirname,
    parse_decimal,
)
from gkdata.sample import Problem, Sample

__all__ = ["JacquardReader", "parse_jacquard_grasps"]

_FILE = re.compile(
    r"^(\d+)_([0-9A-Za-z]+)_(RGB\.png|mask\.png|perfect_depth\.tiff|stereo_depth\.tiff|grasps\.txt)$"
)
#: a file named like a Jacquard file whose object id is not the dataset's letters and digits
_NEAR_FILE = re.compile(
    r"^(\d+)_(.+)_(RGB\.png|mask\.png|perfect_depth\.tiff|stereo_depth\.tiff|grasps\.txt)$"
)
_ROLE = {
    "RGB.png": "rgb",
    "mask.png": "mask",
    "perfect_depth.tiff": "depth",
    "stereo_depth.tiff": "stereo_depth",
    "grasps.txt": "grasps",
}


def parse_jacquard_grasps(
    text: str, *, file: str, key: str | None = None
) -> tuple[np.ndarray, list[Problem]]:
    """Grasps (N, 5) float32 from a Jacquard ``_grasps.txt`` text, and the problems found.

    A line that is not five numbers separated by ``;``, has a non-finite value, or a
    non-positive opening or jaw size is dropped and reported with its line number.
    """
    problems: list[Problem] = []
    rows: list[tuple[float, float, float, float, float]] = []
    for i, raw in enumerate(text.splitlines()):
        s = raw.strip()
        if not s:
            continue
        values = _fields(s.split(";"))
        if isinstance(values, str):
            kind, message = "malformed_line", f"{values}; line dropped"
        else:
            rejected = _rejection(*values)
            if rejected is None:
                x, y, t, o, j = values
                rows.append((x, y, o, j, t))
                continue
            kind, message = rejected
        problems.append(Problem(kind, file, message, line=i + 1, value=s[:80], key=key))
    if not rows:
        return np.zeros((0, 5), np.float32), problems
    g = np.asarray(rows, np.float64)
    g[:, 4] = np.radians(g[:, 4])
    g = g.astype(np.float32)
    g[:, 4] = normalize_angle(g[:, 4])  # folded in float32, so the float32 value lies in range
    return g, problems


def _fields(parts: list[str]) -> tuple[float, float, float, float, float] | str:
    """The five numbers ``x;y;theta;opening;jaw`` of a grasp line split at ``;``, or why the line
    is not five plain decimals (the problem message, without "line dropped")."""
    if len(parts) != 5:
        return f"expected 5 fields 'x;y;theta;opening;jaw', found {len(parts)}"
    try:
        x, y, t, o, j = (parse_decimal(p) for p in parts)
    except ValueError:
        return "a field is not a plain decimal number"
    return x, y, t, o, j


def _rejection(x: float, y: float, t: float, o: float, j: float) -> tuple[str, str] | None:
    """(problem kind, message) that drops a parsed grasp line ``x;y;theta;opening;jaw``, or None
    when it is kept; the first check that fails wins."""
    if not np.isfinite([x, y, t, o, j]).all():
        return "non_finite", "non-finite value; line dropped"
    if beyond_float32([x, y, t, o, j]):
        return "out_of_range", "a value is too large for float32 (it would be stored as inf); line dropped"
    if o <= 0 or j <= 0:
        return "degenerate_rectangle", "opening or jaw size is not positive; line dropped"
    if np.float32(o) == 0 or np.float32(j) == 0:
        return "out_of_range", "opening or jaw size is 0 in float32 (too small to store); line dropped"
    return None


class JacquardReader(DatasetReader):
    """Discovers and reads Jacquard images under ``root`` (a folder, a zip, or a folder of zips)."""

    source = "jacquard"

    def __init__(self, root: str):
        self.tree = SourceTree(root)

    def discover(self) -> tuple[list[SampleRef], list[Problem]]:
        """Sample references sorted by key, and the problems found while listing files."""
        problems: list[Problem] = []
        found: dict[str, dict[str, str]] = {}
        ids: dict[str, str] = {}
        for path in self.tree.paths():
            m = _FILE.match(basename(path))
            if not m:
                near = _NEAR_FILE.match(basename(path))
                if near:
                    problems.append(
                        Problem(
                            "bad_object_id",
                            path,
                            f"object id {near.group(2)!r} is not letters and digits "
                            "(Jacquard's ids are); file skipped",
                            "error",
                            value=near.group(2),
                        )
                    )
                continue
            n, obj, suffix = m.groups()
            key = f"{n}_{obj}"
            role = _ROLE[suffix]
            entry = found.setdefault(key, {})
            if role in entry:
                problems.append(
                    Problem(
                        "duplicate_key",
                        path,
                        f"{key} {role} appears twice ({entry[role]} is used); copy skipped",
                        "error",
                        key=key,
                    )
                )
                continue
            entry[role] = path
            ids[key] = obj
            folder = basename(dirname(path)) if dirname(path) else ""
            if folder and folder != obj:
                problems.append(
                    Problem(
                        "folder_mismatch",
                        path,
                        f"file names object {obj} but lies in folder {folder}",
                        key=key,
                    )
                )
        problems[:0] = self.tree.problems
        refs = [SampleRef(k, found[k], {"object_id": ids[k]}) for k in sorted(found)]
        return refs, problems

    def read(self, ref: SampleRef) -> Sample:
        """Read one image. Raises SampleError when it cannot be ingested."""
        key = ref.key
        f = SampleFiles(self.tree, ref)
        f.require("rgb", f"{key}: no {key}_RGB.png; image skipped")
        f.require("grasps", f"{key}: no {key}_grasps.txt; image skipped")
        rgb = f.image("rgb", "rgb")
        mask = _companion(f, "mask", "gray", rgb.shape[:2])
        if mask is not None:
            mask = (mask > 0).astype(np.uint8)
        depth = _companion(f, "depth", "float", rgb.shape[:2])
        stereo = _companion(f, "stereo_depth", "float", rgb.shape[:2])
        for d in (depth, stereo):
            if d is not None:
                d[~(np.isfinite(d) & (d > 0))] = np.nan
        grasps, probs = parse_jacquard_grasps(f.text("grasps"), file=f.paths["grasps"], key=key)
        f.problems.extend(probs)
        if len(grasps) == 0:
            f.problems.append(Problem("no_grasps", f.paths["grasps"], "no valid grasp in the file", key=key))
        return f.sample(
            self.source,
            rgb=rgb,
            depth=depth,
            stereo_depth=stereo,
            mask=mask,
            grasps=grasps,
            neg_grasps=None,
        )


def _companion(f: SampleFiles, role: str, mode: str, shape: tuple[int, ...]) -> np.ndarray | None:
    """The image's ``role`` file (mask, depth, stereo depth) decoded in ``mode``; None with a
    ``missing_file`` warning when absent; SampleError when its size is not the RGB image's ``shape``."""
    if role not in f.paths:
        f.problems.append(
            Problem(
                "missing_file",
                f.paths["rgb"],
                f"{f.key}: no {role.replace('_', ' ')} file; left empty",
                key=f.key,
            )
        )
        return None
    img = f.image(role, mode)
    if img.shape[:2] != shape:
        raise SampleError(
            Problem(
                "wrong_size",
                f.paths[role],
                f"{img.shape[1]}x{img.shape[0]}, but the RGB image is {shape[1]}x{shape[0]}",
                "error",
                value=f"{img.shape[1]}x{img.shape[0]}",
                key=f.key,
            )
        )
    return img
