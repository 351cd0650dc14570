"""Cornell point clouds: PCD v0.7 ASCII files -> a depth image in metres.

Format (Cornell's ``pcdNNNN.txt``): header lines (``# .PCD v.7``, ``VERSION``, ``FIELDS x y z rgb
index``, ``SIZE``, ``TYPE``, ``COUNT``, ``WIDTH``, ``HEIGHT``, ``VIEWPOINT``, ``POINTS``, ``DATA
ascii``), then one point per line in millimetres. The pixel of a point is ``(row, col) = (index //
640, index % 640)``; its depth is the Euclidean norm of ``(x, y, z)`` / 1000 (metres), as GG-CNN
computes it. Pixels without a point stay NaN.
"""

from __future__ import annotations

import numpy as np

from gkdata.readers.common import SampleError
from gkdata.sample import Problem

__all__ = ["parse_pcd_depth", "CORNELL_SHAPE"]

#: (height, width) of Cornell images
CORNELL_SHAPE = (480, 640)

_REQUIRED = ("x", "y", "z", "index")
#: a point farther than this from the sensor is not a depth measurement (overflowing or corrupt row)
MAX_RANGE_M = 1e4


def _header(lines: list[str], file: str, key: str | None) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    for i, raw in enumerate(lines):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        name = parts[0].upper()
        header[name] = parts[1:]
        if name == "DATA":
            return header, i + 1
        if len(header) > 32:
            break
    raise SampleError(Problem("bad_pcd_header", file, "no 'DATA' line in the PCD header", "error", key=key))


def parse_pcd_depth(
    data: bytes, *, file: str, key: str | None = None, shape: tuple[int, int] = CORNELL_SHAPE
) -> tuple[np.ndarray, list[Problem]]:
    """Depth image (H, W) float32 metres from the bytes of a PCD v0.7 ASCII file.

    Malformed rows (wrong field count, text that is not a number, an index outside the image) are
    skipped and reported with their line number; points with a non-finite coordinate are missing
    pixels, not problems. A bad header raises SampleError.
    """
    problems: list[Problem] = []
    lines = data.decode("latin-1").splitlines()
    header, start = _header(lines, file, key)
    fields = _checked_fields(header, file, key)
    body = lines[start:]
    first_line = start + 1
    arr = _fast_rows(body, len(fields))
    if arr is None:
        arr, bad = _slow_rows(body, len(fields), first_line, file, key)
        problems.extend(bad)
    cols = [fields.index(f) for f in _REQUIRED]
    xyz = arr[:, cols[:3]]
    index = arr[:, cols[3]]
    valid_idx = _valid_index(index, shape, body, first_line, file, key, problems)
    finite = np.isfinite(xyz).all(axis=1) & valid_idx
    with np.errstate(over="ignore", invalid="ignore"):
        rng = np.linalg.norm(xyz[finite], axis=1) / 1000.0
    absurd = ~(rng < MAX_RANGE_M)
    if absurd.any():
        problems.append(
            Problem(
                "bad_pcd_row",
                file,
                f"{int(absurd.sum())} points farther than {MAX_RANGE_M:g} m skipped",
                "warning",
                key=key,
            )
        )
    h, w = shape
    depth = np.full(h * w, np.nan, np.float32)
    idx = index[finite].astype(np.int64)
    depth[idx[~absurd]] = rng[~absurd].astype(np.float32)
    return depth.reshape(h, w), problems


def _checked_fields(header: dict[str, list[str]], file: str, key: str | None) -> list[str]:
    """The FIELDS names (lower case) of a header that has x, y, z and index, ``DATA ascii`` and
    every COUNT 1; SampleError (``bad_pcd_header``) otherwise."""

    def refuse(message: str, value: str) -> SampleError:
        return SampleError(Problem("bad_pcd_header", file, message, "error", value=value, key=key))

    fields = [f.lower() for f in header.get("FIELDS", [])]
    missing = [f for f in _REQUIRED if f not in fields]
    if missing:
        raise refuse(f"FIELDS lacks {', '.join(missing)}", " ".join(fields))
    kind = (header.get("DATA") or ["?"])[0].lower()
    if kind != "ascii":
        raise refuse("only 'DATA ascii' point clouds are supported", kind)
    counts = header.get("COUNT")
    if counts and any(c != "1" for c in counts):
        raise refuse("fields with COUNT > 1 are not supported", " ".join(counts))
    return fields


def _valid_index(
    index: np.ndarray,
    shape: tuple[int, int],
    body: list[str],
    first_line: int,
    file: str,
    key: str | None,
    problems: list[Problem],
) -> np.ndarray:
    """Which rows' point index is an integer pixel of the (H, W) image; the first 20 others are
    reported with their line, the rest counted in one more problem."""
    h, w = shape
    valid = np.isfinite(index) & (index >= 0) & (index < h * w) & (index == np.floor(index))
    if valid.all():
        return valid
    rows = np.flatnonzero(~valid)
    for r in rows[:20]:
        problems.append(
            Problem(
                "bad_pcd_row",
                file,
                f"point index outside the {w}x{h} image or not an integer",
                "warning",
                line=_line_of(body, int(r), first_line),
                value=str(index[r]),
                key=key,
            )
        )
    if len(rows) > 20:
        problems.append(
            Problem("bad_pcd_row", file, f"{len(rows) - 20} more rows with a bad index", "warning", key=key)
        )
    return valid


def _line_of(body: list[str], row: int, first_line: int) -> int:
    # rows map to non-blank body lines in order
    n = -1
    for i, line in enumerate(body):
        if line.strip():
            n += 1
            if n == row:
                return first_line + i
    return first_line


def _fast_rows(body: list[str], nf: int) -> np.ndarray | None:
    try:
        flat = np.array(" ".join(body).split(), dtype=np.float64)
    except ValueError:
        return None
    if flat.size % nf:
        return None
    arr = flat.reshape(-1, nf)
    # a row count that matches but hides a short and a long line is caught here
    nonblank = sum(1 for line in body if line.strip())
    if arr.shape[0] != nonblank:
        return None
    return arr


def _slow_rows(
    body: list[str], nf: int, first_line: int, file: str, key: str | None
) -> tuple[np.ndarray, list[Problem]]:
    rows: list[list[float]] = []
    problems: list[Problem] = []
    bad = 0
    for i, line in enumerate(body):
        s = line.strip()
        if not s:
            continue
        parts = s.split()
        try:
            if len(parts) != nf:
                raise ValueError(f"expected {nf} fields, found {len(parts)}")
            rows.append([float(p) for p in parts])
        except ValueError as exc:
            bad += 1
            if bad <= 20:
                problems.append(
                    Problem(
                        "bad_pcd_row",
                        file,
                        f"malformed point row skipped: {exc}",
                        "warning",
                        line=first_line + i,
                        value=s[:80],
                        key=key,
                    )
                )
    if bad > 20:
        problems.append(
            Problem("bad_pcd_row", file, f"{bad - 20} more malformed rows skipped", "warning", key=key)
        )
    arr = np.array(rows, dtype=np.float64).reshape(-1, nf)
    return arr, problems
