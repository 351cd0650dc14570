"""Cornell grasping dataset reader (as downloaded: ``<root>/<NN>/pcdNNNN*``).

Per frame: ``pcdNNNNr.png`` (640x480 RGB), ``pcdNNNNcpos.txt`` / ``pcdNNNNcneg.txt`` (4 lines
``x y`` per rectangle, corners p0..p3, edge p0->p1 the opening direction), depth from the point
cloud ``pcdNNNN.txt`` (PCD v0.7 ASCII) or, when absent, a GG-CNN style ``pcdNNNNd.tiff``.
Background frames ``pcdbNNNNr.png`` and ``backgroundMapping.txt`` are read when present. Object ids
come from the download's ``z.txt`` when SRC holds one (in a folder, a part or an archive; one line
per rectangle, four space-separated fields: the image id ``0000``-``1034``, the object id
``0``-``281``, a short description, the background id; only the first two are used), or from an
object map the user supplies, which overrides it (both parsed by :func:`parse_object_map`).
With a map, a frame that it does not list is a counted ``missing_object_id`` warning.

Quirks handled here and nowhere else: CRLF / mixed line endings and trailing spaces, NaN corners
(the rectangle is dropped and reported with its line), empty cneg files, any corner winding.
"""

from __future__ import annotations

import re
from collections.abc import Iterator

import numpy as np

from gkdata.geometry import corners_to_grasps
from gkdata.outputs import TEXT_CAPS, InputTooLargeError, read_capped
from gkdata.readers.common import (
    SampleError,
    SampleRef,
    SourceTree,
    basename,
    beyond_float32,
    decode_image,
    decode_text,
    file_record,
    parse_decimal,
    read_source,
)
from gkdata.readers.pcd import CORNELL_SHAPE, parse_pcd_depth
from gkdata.sample import Problem, Sample

__all__ = ["CornellReader", "parse_rectangles", "parse_object_map", "parse_background_mapping"]

_FRAME = re.compile(r"^pcd(\d{4})(r\.png|cpos\.txt|cneg\.txt|\.txt|d\.tiff)$")
_BACKGROUND = re.compile(r"^pcdb(\d{4})r\.png$")
_ROLE = {
    "r.png": "rgb",
    "cpos.txt": "grasps",
    "cneg.txt": "neg_grasps",
    ".txt": "pcd",
    "d.tiff": "depth_tiff",
}


def parse_rectangles(
    text: str, *, file: str, key: str | None = None, min_size: float = 1e-3
) -> tuple[np.ndarray, list[Problem]]:
    """Grasps (N, 5) float32 from a Cornell ``cpos`` / ``cneg`` text, and the problems found.

    Four non-blank lines ``x y`` make one rectangle. A rectangle is dropped (and reported with the
    line of its first bad corner) when a corner is not two numbers, is NaN or infinite, or when
    the rectangle is degenerate (a side shorter than ``min_size`` px); a trailing group of fewer
    than four lines is dropped too.
    """
    problems: list[Problem] = []
    lines = [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines())]
    lines = [(n, s) for n, s in lines if s]
    corners: list[np.ndarray] = []
    first_lines: list[int] = []
    for start in range(0, len(lines), 4):
        group = lines[start : start + 4]
        rect_no = start // 4 + 1
        if len(group) < 4:
            problems.append(
                Problem(
                    "incomplete_rectangle",
                    file,
                    f"rectangle {rect_no} has {len(group)} of 4 corner lines; dropped",
                    line=group[0][0],
                    value=group[0][1][:80],
                    key=key,
                )
            )
            continue
        pts = np.empty((4, 2), np.float64)
        bad: Problem | None = None
        for j, (lineno, s) in enumerate(group):
            parts = s.split()
            try:
                if len(parts) != 2:
                    raise ValueError
                pts[j] = (parse_decimal(parts[0]), parse_decimal(parts[1]))
            except ValueError:
                bad = Problem(
                    "malformed_line",
                    file,
                    f"corner of rectangle {rect_no} is not two plain decimal numbers 'x y'; "
                    "rectangle dropped",
                    line=lineno,
                    value=s[:80],
                    key=key,
                )
                break
            if not np.isfinite(pts[j]).all() and bad is None:
                bad = Problem(
                    "nan_corner",
                    file,
                    f"rectangle {rect_no} has a non-finite corner; dropped",
                    line=lineno,
                    value=s[:80],
                    key=key,
                )
            elif beyond_float32(pts[j]) and bad is None:
                bad = Problem(
                    "out_of_range",
                    file,
                    f"rectangle {rect_no} has a corner too large for float32; dropped",
                    line=lineno,
                    value=s[:80],
                    key=key,
                )
        if bad is not None:
            problems.append(bad)
            continue
        corners.append(pts)
        first_lines.append(group[0][0])
    if not corners:
        return np.zeros((0, 5), np.float32), problems
    grasps = corners_to_grasps(np.stack(corners).astype(np.float32))
    huge = ~np.isfinite(grasps).all(axis=1)  # corners that fit float32 but whose sides do not
    if huge.any():
        for i in np.flatnonzero(huge):
            problems.append(
                Problem(
                    "out_of_range",
                    file,
                    "rectangle's size is too large for float32; dropped",
                    line=first_lines[i],
                    value=str(corners[i].tolist())[:80],
                    key=key,
                )
            )
        grasps, first_lines = grasps[~huge], [n for n, h in zip(first_lines, huge) if not h]
    small = (grasps[:, 2] < min_size) | (grasps[:, 3] < min_size)
    if small.any():
        for i in np.flatnonzero(small):
            problems.append(
                Problem(
                    "degenerate_rectangle",
                    file,
                    "rectangle has a side of zero length; dropped",
                    line=first_lines[i],
                    value=str(grasps[i].round(3).tolist()),
                    key=key,
                )
            )
        grasps = grasps[~small]
    return grasps.astype(np.float32), problems


def _image_id(token: str) -> int | None:
    m = re.search(r"(\d+)", token)
    if not m or token.lower().startswith("pcdb"):
        return None
    return int(m.group(1))


def parse_object_map(text: str, *, file: str) -> tuple[dict[str, str], list[Problem]]:
    """Image key -> object id from a user's object map or Cornell's ``z.txt``.

    One entry per line: ``<image> <object>`` separated by whitespace, a comma, a semicolon or a tab;
    further columns (z.txt's description and background id) are ignored; ``<image>`` is ``100``,
    ``0100`` or ``pcd0100``; a first line whose image column is not a number is taken as a header.
    z.txt repeats an image on every one of its rectangles' lines: repeats that agree are one entry.
    Malformed lines and contradictory duplicates (the first is kept) are reported.
    """
    out: dict[str, str] = {}
    problems: list[Problem] = []
    for i, raw in enumerate(text.splitlines()):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        parts = [p for p in re.split(r"[\s,;]+", s) if p]
        img = _image_id(parts[0]) if parts else None
        if img is None or len(parts) < 2:
            if not out and i == 0:
                continue  # header
            problems.append(
                Problem(
                    "malformed_line",
                    file,
                    "object map line is not '<image> <object>'",
                    line=i + 1,
                    value=s[:80],
                )
            )
            continue
        k = f"pcd{img:04d}"
        if k in out and out[k] != parts[1]:
            problems.append(
                Problem(
                    "duplicate_key",
                    file,
                    f"{k} mapped to {out[k]!r} and again to {parts[1]!r}; first kept",
                    line=i + 1,
                    value=s[:80],
                )
            )
            continue
        out.setdefault(k, parts[1])
    return out, problems


def parse_background_mapping(text: str, *, file: str) -> tuple[dict[str, str], list[Problem]]:
    """Image key -> background name (``pcdbNNNN``) from Cornell's ``backgroundMapping.txt``."""
    out: dict[str, str] = {}
    problems: list[Problem] = []
    for i, raw in enumerate(text.splitlines()):
        s = raw.strip()
        if not s:
            continue
        parts = [p for p in re.split(r"[\s,;]+", s) if p]
        bg = [p for p in parts if re.match(r"(?i)^pcdb\d{4}", p)]
        img = [p for p in parts if re.match(r"(?i)^pcd\d{4}", p)]
        if len(bg) != 1 or len(img) != 1:
            problems.append(
                Problem(
                    "malformed_line",
                    file,
                    "background mapping line is not '<image> <background>'",
                    line=i + 1,
                    value=s[:80],
                )
            )
            continue
        out[f"pcd{int(img[0][3:7]):04d}"] = f"pcdb{int(bg[0][4:8]):04d}"
    return out, problems


class CornellReader:
    """Discovers and reads Cornell frames under ``root`` (a folder, a zip, or a folder of zips).

    Args:
        root: the dataset root.
        object_map: path of an object map file (image -> object id), or None.
    """

    source = "cornell"

    def __init__(self, root: str, *, object_map: str | None = None):
        self.tree = SourceTree(root)
        self.object_map_path = object_map
        self.object_map: dict[str, str] = {}
        self.background_map: dict[str, str] = {}
        self.backgrounds: dict[str, str] = {}
        #: where the object ids came from (the ingest report's ``object_ids``), set by discover()
        self.object_ids: dict[str, object] | None = None

    def discover(self) -> tuple[list[SampleRef], list[Problem]]:
        """Sample references sorted by key, and the problems found while listing files."""
        problems: list[Problem] = []
        frames: dict[str, dict[str, str]] = {}
        dups: list[Problem] = []
        mapping_files: list[str] = []
        z_files: list[str] = []
        for path in self.tree.paths():
            name = basename(path)
            m = _FRAME.match(name)
            if m:
                key = f"pcd{m.group(1)}"
                role = _ROLE[m.group(2)]
                entry = frames.setdefault(key, {})
                if role in entry:
                    dups.append(
                        Problem(
                            "duplicate_key",
                            path,
                            f"{key} appears twice ({entry[role]} is used)",
                            "error",
                            key=key,
                        )
                    )
                    continue
                entry[role] = path
                continue
            b = _BACKGROUND.match(name)
            if b:
                self.backgrounds.setdefault(f"pcdb{b.group(1)}", path)
            elif name == "backgroundMapping.txt":
                mapping_files.append(path)
            elif name.lower() == "z.txt":
                z_files.append(path)
        problems.extend(self.tree.problems)
        problems.extend(dups)
        for path in mapping_files:
            text = decode_text(self.tree.read_bytes(path), file=path, key=None, problems=problems)
            mapping, probs = parse_background_mapping(text, file=path)
            self.background_map.update(mapping)
            problems.extend(probs)
        if self.object_map_path is not None:
            from pathlib import Path

            p = Path(self.object_map_path)
            text = decode_text(
                read_capped(p, TEXT_CAPS["object_map"], what="object map"),
                file=str(p),
                key=None,
                problems=problems,
            )
            self.object_map, probs = parse_object_map(text, file=str(p))
            problems.extend(probs)
            source, map_files = "object map", [str(p)]
        elif z_files:
            self.object_map = self._read_z_files(z_files, problems)
            source, map_files = "z.txt", z_files
        else:
            source, map_files = None, []
        missing = [k for k in sorted(frames) if k not in self.object_map] if source else sorted(frames)
        if source:
            for k in missing:
                problems.append(
                    Problem(
                        "missing_object_id",
                        map_files[0],
                        f"{k} is not in the {source}; it has no object id "
                        "(object-wise splits place it by its key)",
                        key=k,
                    )
                )
        self.object_ids = {
            "source": source,
            "files": map_files,
            "objects": len({self.object_map[k] for k in frames if k in self.object_map}),
            "frames": len(frames) - len(missing),
            "missing": len(missing),
        }
        refs = []
        for key in sorted(frames):
            extra = {}
            if key in self.object_map:
                extra["object_id"] = self.object_map[key]
            if key in self.background_map:
                extra["background"] = self.background_map[key]
            refs.append(SampleRef(key, frames[key], extra))
        return refs, problems

    def _read_z_files(self, paths: list[str], problems: list[Problem]) -> dict[str, str]:
        """Image key -> object id from every ``z.txt`` of the tree (sorted paths; an image that a
        later file maps to another object keeps the first one, reported)."""
        out: dict[str, str] = {}
        for path in paths:
            try:
                data = self.tree.read_bytes(path, cap=TEXT_CAPS["object_map"])
            except InputTooLargeError as exc:
                problems.append(Problem("too_large", path, f"{exc}; its object ids are not used", "error"))
                continue
            except Exception as exc:  # OSError, archive errors
                problems.append(
                    Problem(
                        "unreadable_file",
                        path,
                        f"cannot read z.txt: {exc}; its object ids are not used",
                        "error",
                    )
                )
                continue
            mapping, probs = parse_object_map(
                decode_text(data, file=path, key=None, problems=problems), file=path
            )
            problems.extend(probs)
            for k, obj in mapping.items():
                if k in out and out[k] != obj:
                    problems.append(
                        Problem(
                            "duplicate_key",
                            path,
                            f"{k} mapped to {obj!r} here and to {out[k]!r} by an "
                            "earlier z.txt; the first kept",
                            value=obj,
                            key=k,
                        )
                    )
                    continue
                out.setdefault(k, obj)
        return out

    def background_refs(self) -> list[tuple[str, str]]:
        """(name, path) of every background frame, sorted by name."""
        return sorted(self.backgrounds.items())

    def read_background(self, path: str) -> np.ndarray:
        return decode_image(self.tree.read_bytes(path), file=path, key=None, mode="rgb")

    def read(self, ref: SampleRef) -> Sample:
        """Read one frame. Raises SampleError when it cannot be ingested; problems that only drop a
        part (a rectangle, a depth row) are in ``sample.problems``."""
        key, files = ref.key, ref.files
        problems: list[Problem] = []
        records = []
        if "rgb" not in files:
            anyfile = next(iter(files.values()))
            raise SampleError(
                Problem(
                    "missing_file",
                    anyfile,
                    f"{key}: no {key}r.png beside it; frame skipped",
                    "error",
                    key=key,
                )
            )
        if "grasps" not in files:
            raise SampleError(
                Problem(
                    "missing_file",
                    files["rgb"],
                    f"{key}: no {key}cpos.txt beside it; frame skipped",
                    "error",
                    key=key,
                )
            )
        data = self._read(files["rgb"], key)
        records.append(file_record("rgb", files["rgb"], data))
        rgb = decode_image(data, file=files["rgb"], key=key, mode="rgb", problems=problems)
        if rgb.shape[:2] != CORNELL_SHAPE:
            raise SampleError(
                Problem(
                    "wrong_size",
                    files["rgb"],
                    f"Cornell images are 640x480, this one is {rgb.shape[1]}x{rgb.shape[0]}",
                    "error",
                    value=f"{rgb.shape[1]}x{rgb.shape[0]}",
                    key=key,
                )
            )
        data = self._read(files["grasps"], key)
        records.append(file_record("grasps", files["grasps"], data))
        text = decode_text(data, file=files["grasps"], key=key, problems=problems)
        grasps, probs = parse_rectangles(text, file=files["grasps"], key=key)
        problems.extend(probs)
        if "neg_grasps" in files:
            data = self._read(files["neg_grasps"], key)
            records.append(file_record("neg_grasps", files["neg_grasps"], data))
            text = decode_text(data, file=files["neg_grasps"], key=key, problems=problems)
            neg, probs = parse_rectangles(text, file=files["neg_grasps"], key=key)
            problems.extend(probs)
        else:
            neg = np.zeros((0, 5), np.float32)
            problems.append(
                Problem("missing_file", files["rgb"], f"no {key}cneg.txt; no negative grasps", key=key)
            )
        depth = None
        if "pcd" in files:
            data = self._read(files["pcd"], key)
            records.append(file_record("pcd", files["pcd"], data))
            depth, probs = parse_pcd_depth(data, file=files["pcd"], key=key)
            problems.extend(probs)
        elif "depth_tiff" in files:
            data = self._read(files["depth_tiff"], key)
            records.append(file_record("depth_tiff", files["depth_tiff"], data))
            depth = decode_image(data, file=files["depth_tiff"], key=key, mode="float", problems=problems)
            if depth.shape != CORNELL_SHAPE:
                raise SampleError(
                    Problem(
                        "wrong_size",
                        files["depth_tiff"],
                        f"depth is {depth.shape[1]}x{depth.shape[0]}, the image 640x480",
                        "error",
                        value=f"{depth.shape[1]}x{depth.shape[0]}",
                        key=key,
                    )
                )
            depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float32)
        else:
            problems.append(
                Problem(
                    "missing_file",
                    files["rgb"],
                    f"no {key}.txt point cloud or {key}d.tiff; no depth",
                    key=key,
                )
            )
        return Sample(
            key=key,
            source=self.source,
            rgb=rgb,
            depth=depth,
            grasps=grasps,
            neg_grasps=neg,
            object_id=ref.extra.get("object_id"),
            background=ref.extra.get("background"),
            files=records,
            problems=problems,
        )

    def _read(self, path: str, key: str) -> bytes:
        return read_source(self.tree, path, key)

    def __iter__(self) -> Iterator[Sample]:
        refs, _ = self.discover()
        for ref in refs:
            yield self.read(ref)
