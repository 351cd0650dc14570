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
from collections.abc import Iterator

import numpy as np

from gkdata.geometry import normalize_angle
from gkdata.readers.common import (
    SampleError,
    SampleRef,
    SourceTree,
    basename,
    beyond_float32,
    decode_image,
    decode_text,
    dirname,
    file_record,
    parse_decimal,
    read_source,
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
        parts = s.split(";")
        try:
            if len(parts) != 5:
                raise ValueError(f"expected 5 fields 'x;y;theta;opening;jaw', found {len(parts)}")
            x, y, t, o, j = (parse_decimal(p) for p in parts)
        except ValueError as exc:
            msg = str(exc) if "expected" in str(exc) else "a field is not a plain decimal number"
            problems.append(
                Problem("malformed_line", file, f"{msg}; line dropped", line=i + 1, value=s[:80], key=key)
            )
            continue
        if not np.isfinite([x, y, t, o, j]).all():
            problems.append(
                Problem(
                    "non_finite", file, "non-finite value; line dropped", line=i + 1, value=s[:80], key=key
                )
            )
            continue
        if beyond_float32([x, y, t, o, j]):
            problems.append(
                Problem(
                    "out_of_range",
                    file,
                    "a value is too large for float32 (it would be stored as inf); line dropped",
                    line=i + 1,
                    value=s[:80],
                    key=key,
                )
            )
            continue
        if o <= 0 or j <= 0:
            problems.append(
                Problem(
                    "degenerate_rectangle",
                    file,
                    "opening or jaw size is not positive; line dropped",
                    line=i + 1,
                    value=s[:80],
                    key=key,
                )
            )
            continue
        if np.float32(o) == 0 or np.float32(j) == 0:
            problems.append(
                Problem(
                    "out_of_range",
                    file,
                    "opening or jaw size is 0 in float32 (too small to store); line dropped",
                    line=i + 1,
                    value=s[:80],
                    key=key,
                )
            )
            continue
        rows.append((x, y, o, j, t))
    if not rows:
        return np.zeros((0, 5), np.float32), problems
    g = np.asarray(rows, np.float64)
    g[:, 4] = np.radians(g[:, 4])
    g = g.astype(np.float32)
    g[:, 4] = normalize_angle(g[:, 4])  # folded in float32, so the float32 value lies in range
    return g, problems


class JacquardReader:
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
        key, files = ref.key, ref.files
        problems: list[Problem] = []
        records = []
        for role in ("rgb", "grasps"):
            if role not in files:
                anyfile = next(iter(files.values()))
                suffix = {"rgb": "RGB.png", "grasps": "grasps.txt"}[role]
                raise SampleError(
                    Problem(
                        "missing_file", anyfile, f"{key}: no {key}_{suffix}; image skipped", "error", key=key
                    )
                )
        data = self._read(files["rgb"], key)
        records.append(file_record("rgb", files["rgb"], data))
        rgb = decode_image(data, file=files["rgb"], key=key, mode="rgb", problems=problems)
        shape = rgb.shape[:2]

        def companion(role: str, mode: str) -> np.ndarray | None:
            if role not in files:
                problems.append(
                    Problem(
                        "missing_file",
                        files["rgb"],
                        f"{key}: no {role.replace('_', ' ')} file; left empty",
                        key=key,
                    )
                )
                return None
            raw = self._read(files[role], key)
            records.append(file_record(role, files[role], raw))
            img = decode_image(raw, file=files[role], key=key, mode=mode, problems=problems)
            if img.shape[:2] != shape:
                raise SampleError(
                    Problem(
                        "wrong_size",
                        files[role],
                        f"{img.shape[1]}x{img.shape[0]}, but the RGB image is {shape[1]}x{shape[0]}",
                        "error",
                        value=f"{img.shape[1]}x{img.shape[0]}",
                        key=key,
                    )
                )
            return img

        mask = companion("mask", "gray")
        if mask is not None:
            mask = (mask > 0).astype(np.uint8)
        depth = companion("depth", "float")
        stereo = companion("stereo_depth", "float")
        for d in (depth, stereo):
            if d is not None:
                d[~(np.isfinite(d) & (d > 0))] = np.nan
        data = self._read(files["grasps"], key)
        records.append(file_record("grasps", files["grasps"], data))
        text = decode_text(data, file=files["grasps"], key=key, problems=problems)
        grasps, probs = parse_jacquard_grasps(text, file=files["grasps"], key=key)
        problems.extend(probs)
        if len(grasps) == 0:
            problems.append(Problem("no_grasps", files["grasps"], "no valid grasp in the file", key=key))
        return Sample(
            key=key,
            source=self.source,
            rgb=rgb,
            depth=depth,
            stereo_depth=stereo,
            mask=mask,
            grasps=grasps,
            neg_grasps=None,
            object_id=ref.extra.get("object_id"),
            files=records,
            problems=problems,
        )

    def _read(self, path: str, key: str) -> bytes:
        return read_source(self.tree, path, key)

    def __iter__(self) -> Iterator[Sample]:
        refs, _ = self.discover()
        for ref in refs:
            yield self.read(ref)
