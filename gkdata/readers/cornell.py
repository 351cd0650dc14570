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
from collections.abc import Callable
from pathlib import Path

import numpy as np

from gkdata.geometry import corners_to_grasps
from gkdata.inputs import TEXT_CAPS, InputTooLargeError, read_capped
from gkdata.readers.base import DatasetReader, SampleFiles
from gkdata.readers.common import (
    SampleError,
    SampleRef,
    SourceTree,
    basename,
    beyond_float32,
    decode_image,
    decode_text,
    parse_decimal,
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
    corners, first_lines = _corner_groups(text, file=file, key=key, problems=problems)
    if not corners:
        return np.zeros((0, 5), np.float32), problems
    grasps = corners_to_grasps(np.stack(corners).astype(np.float32))
    huge = ~np.isfinite(grasps).all(axis=1)  # corners that fit float32 but whose sides do not
    grasps, first_lines = _drop_reported(
        grasps,
        first_lines,
        huge,
        kind="out_of_range",
        message="rectangle's size is too large for float32; dropped",
        shown=lambda i: str(corners[i].tolist())[:80],
        file=file,
        key=key,
        problems=problems,
    )
    small = (grasps[:, 2] < min_size) | (grasps[:, 3] < min_size)
    grasps, _ = _drop_reported(
        grasps,
        first_lines,
        small,
        kind="degenerate_rectangle",
        message="rectangle has a side of zero length; dropped",
        shown=lambda i, g=grasps: str(g[i].round(3).tolist()),
        file=file,
        key=key,
        problems=problems,
    )
    return grasps.astype(np.float32), problems


def _corner_groups(
    text: str, *, file: str, key: str | None, problems: list[Problem]
) -> tuple[list[np.ndarray], list[int]]:
    """The (4, 2) corners of every well-formed group of four non-blank lines, with the line number
    of each group's first line; the groups dropped are reported in ``problems``."""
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
        pts, bad = _group_corners(group, rect_no, file=file, key=key)
        if bad is not None:
            problems.append(bad)
            continue
        corners.append(pts)
        first_lines.append(group[0][0])
    return corners, first_lines


def _group_corners(
    group: list[tuple[int, str]], rect_no: int, *, file: str, key: str | None
) -> tuple[np.ndarray, Problem | None]:
    """The (4, 2) float64 corners of one group of four ``(line number, text)`` lines, and the
    problem that drops the rectangle (None when it is kept): a line that is not two numbers wins,
    else the first non-finite corner or corner too large for float32."""
    pts = np.empty((4, 2), np.float64)
    bad: Problem | None = None
    for j, (lineno, s) in enumerate(group):
        parts = s.split()
        try:
            if len(parts) != 2:
                raise ValueError
            pts[j] = (parse_decimal(parts[0]), parse_decimal(parts[1]))
        except ValueError:
            return pts, Problem(
                "malformed_line",
                file,
                f"corner of rectangle {rect_no} is not two plain decimal numbers 'x y'; rectangle dropped",
                line=lineno,
                value=s[:80],
                key=key,
            )
        if bad is not None:
            continue
        if not np.isfinite(pts[j]).all():
            bad = Problem(
                "nan_corner",
                file,
                f"rectangle {rect_no} has a non-finite corner; dropped",
                line=lineno,
                value=s[:80],
                key=key,
            )
        elif beyond_float32(pts[j]):
            bad = Problem(
                "out_of_range",
                file,
                f"rectangle {rect_no} has a corner too large for float32; dropped",
                line=lineno,
                value=s[:80],
                key=key,
            )
    return pts, bad


def _drop_reported(
    grasps: np.ndarray,
    first_lines: list[int],
    drop: np.ndarray,
    *,
    kind: str,
    message: str,
    shown: Callable[[int], str],
    file: str,
    key: str | None,
    problems: list[Problem],
) -> tuple[np.ndarray, list[int]]:
    """``grasps`` and their first lines without the rows ``drop`` marks; each dropped row is
    reported as ``kind`` at its first line, with the value ``shown(row)``."""
    if not drop.any():
        return grasps, first_lines
    for i in np.flatnonzero(drop):
        problems.append(Problem(kind, file, message, line=first_lines[i], value=shown(i), key=key))
    return grasps[~drop], [n for n, d in zip(first_lines, drop) if not d]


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


class CornellReader(DatasetReader):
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
        frames, mapping_files, z_files = self._list_files(problems)
        self._read_background_mappings(mapping_files, problems)
        self._find_object_ids(frames, z_files, problems)
        refs = []
        for key in sorted(frames):
            extra = {}
            if key in self.object_map:
                extra["object_id"] = self.object_map[key]
            if key in self.background_map:
                extra["background"] = self.background_map[key]
            refs.append(SampleRef(key, frames[key], extra))
        return refs, problems

    def _list_files(self, problems: list[Problem]) -> tuple[dict[str, dict[str, str]], list[str], list[str]]:
        """Each frame's files by role (the first of a repeated one kept, the repeat reported), the
        ``backgroundMapping.txt`` and ``z.txt`` paths; background frames go to :attr:`backgrounds`.
        The tree's own problems come first in ``problems``, then the repeats."""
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
        return frames, mapping_files, z_files

    def _read_background_mappings(self, paths: list[str], problems: list[Problem]) -> None:
        """Every ``backgroundMapping.txt`` into :attr:`background_map` (a later file's line wins)."""
        for path in paths:
            text = decode_text(self.tree.read_bytes(path), file=path, key=None, problems=problems)
            mapping, probs = parse_background_mapping(text, file=path)
            self.background_map.update(mapping)
            problems.extend(probs)

    def _find_object_ids(
        self, frames: dict[str, dict[str, str]], z_files: list[str], problems: list[Problem]
    ) -> None:
        """:attr:`object_map` from the user's object map, else from the tree's ``z.txt`` files;
        each frame they do not list is a ``missing_object_id`` warning; :attr:`object_ids` says
        where the ids came from and how many frames have one."""
        if self.object_map_path is not None:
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
        key = ref.key
        f = SampleFiles(self.tree, ref)
        f.require("rgb", f"{key}: no {key}r.png beside it; frame skipped")
        f.require("grasps", f"{key}: no {key}cpos.txt beside it; frame skipped", at=f.paths["rgb"])
        rgb = f.image("rgb", "rgb")
        if rgb.shape[:2] != CORNELL_SHAPE:
            raise SampleError(
                Problem(
                    "wrong_size",
                    f.paths["rgb"],
                    f"Cornell images are 640x480, this one is {rgb.shape[1]}x{rgb.shape[0]}",
                    "error",
                    value=f"{rgb.shape[1]}x{rgb.shape[0]}",
                    key=key,
                )
            )
        grasps = _read_rectangles(f, "grasps")
        if "neg_grasps" in f.paths:
            neg = _read_rectangles(f, "neg_grasps")
        else:
            neg = np.zeros((0, 5), np.float32)
            f.problems.append(
                Problem("missing_file", f.paths["rgb"], f"no {key}cneg.txt; no negative grasps", key=key)
            )
        depth = _read_depth(f)
        return f.sample(
            self.source,
            rgb=rgb,
            depth=depth,
            grasps=grasps,
            neg_grasps=neg,
            background=ref.extra.get("background"),
        )


def _read_rectangles(f: SampleFiles, role: str) -> np.ndarray:
    """The grasps of the frame's ``cpos`` / ``cneg`` file (``role``), its problems into ``f``."""
    grasps, probs = parse_rectangles(f.text(role), file=f.paths[role], key=f.key)
    f.problems.extend(probs)
    return grasps


def _read_depth(f: SampleFiles) -> np.ndarray | None:
    """(480, 640) float32 metres (NaN where unknown) from the frame's point cloud, else from its
    GG-CNN style TIFF (values <= 0 -> NaN), else None with a ``missing_file`` warning."""
    key = f.key
    if "pcd" in f.paths:
        depth, probs = parse_pcd_depth(f.read("pcd"), file=f.paths["pcd"], key=key)
        f.problems.extend(probs)
        return depth
    if "depth_tiff" in f.paths:
        depth = f.image("depth_tiff", "float")
        if depth.shape != CORNELL_SHAPE:
            raise SampleError(
                Problem(
                    "wrong_size",
                    f.paths["depth_tiff"],
                    f"depth is {depth.shape[1]}x{depth.shape[0]}, the image 640x480",
                    "error",
                    value=f"{depth.shape[1]}x{depth.shape[0]}",
                    key=key,
                )
            )
        return np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float32)
    f.problems.append(
        Problem("missing_file", f.paths["rgb"], f"no {key}.txt point cloud or {key}d.tiff; no depth", key=key)
    )
    return None
