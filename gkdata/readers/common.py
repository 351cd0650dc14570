"""What the dataset readers share: a file tree that may be a folder, zip archives or tar archives
(:mod:`gkdata.readers.archive`), safe image decoding, and the error type that aborts one sample.

Nothing here knows a dataset format; the Cornell and Jacquard readers build on it.
"""

from __future__ import annotations

import hashlib
import os
import posixpath
import re
import struct
import sys
import tarfile
import tempfile
import threading
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import cv2
import numpy as np

from gkdata.inputs import TEXT_CAPS, InputTooLargeError, read_capped
from gkdata.readers.archive import is_tar_file, is_tar_name, is_unsafe_member, open_member, tar_index
from gkdata.sample import Problem, SourceFile

__all__ = [
    "MAX_PIXELS",
    "IMAGE_CAP",
    "beyond_float32",
    "parse_decimal",
    "size_cap",
    "SampleError",
    "SourceTree",
    "SampleRef",
    "image_header_size",
    "decode_image",
    "decode_text",
    "file_record",
    "read_source",
]

#: images whose header announces more pixels than this are refused before decoding
MAX_PIXELS = 50_000_000
#: image files larger than this are refused unread (a real Jacquard perfect-depth TIFF is ~4 MB)
IMAGE_CAP = 256 * 2**20

_DECIMAL = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NON_FINITE = {"nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"}
FLOAT32_MAX = float(np.finfo(np.float32).max)


def parse_decimal(token: str) -> float:
    """A number as the datasets write them: a plain decimal (``12``, ``-3.5``, ``1e-3``) or a
    NaN / infinity token (Cornell's NaN rectangles; callers report non-finite values). Python's
    other float syntaxes (``1_000``, ``0x1p3``, full-width digits) raise ValueError."""
    t = token.strip()
    if _DECIMAL.fullmatch(t) or t.lower() in _NON_FINITE:
        return float(t)
    raise ValueError(f"{token!r} is not a plain decimal number")


def beyond_float32(values: np.ndarray | list[float]) -> bool:
    """True when a finite value is too large in magnitude to be stored as float32 (it would be inf)."""
    a = np.abs(np.asarray(values, np.float64))
    return bool((np.isfinite(a) & (a > FLOAT32_MAX)).any())


ZIP_SEP = "!"


class SampleError(Exception):
    """Raised inside a reader when one sample cannot be ingested; carries the Problem."""

    def __init__(self, problem: Problem):
        super().__init__(str(problem))
        self.problem = problem


@dataclass(frozen=True)
class SampleRef:
    """Where one sample's files are: ``files`` maps a role (``rgb``, ``grasps``...) to a tree path."""

    key: str
    files: dict[str, str]
    extra: dict[str, str] = field(default_factory=dict)


class SourceTree:
    """A read-only view of a dataset root: a folder, a zip or tar archive, or a folder holding
    zip and tar archives (``.zip``, ``.tar``, ``.tar.gz``, ``.tgz``).

    Paths are POSIX strings relative to the root; an archive member is named
    ``<archive>!<member>`` where ``<archive>`` is the archive's path relative to the root (or its
    file name when the root is the archive itself). Members that are absolute or climb out with
    ``..`` are refused and reported in :attr:`problems`, and so are a tar's links, devices and
    FIFOs (:mod:`gkdata.readers.archive`, which also says what random access into a ``.tar.gz``
    costs). Opening is cheap; zip handles are opened lazily per process and tar indexes are kept
    per process, so a tree can be pickled to worker processes.
    """

    def __init__(self, root: str | os.PathLike[str]):
        self.root = Path(root)
        if not self.root.exists():
            raise FileNotFoundError(f"{self.root}: no such file or folder")
        self._paths: list[str] | None = None
        self._zips: dict[str, zipfile.ZipFile] = {}
        self.problems: list[Problem] = []

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_zips"] = {}
        return state

    def _zip_path(self, archive: str) -> Path:
        return self.root if self.root.is_file() else self.root / archive

    def _zip(self, archive: str) -> zipfile.ZipFile:
        z = self._zips.get(archive)
        if z is None:
            z = zipfile.ZipFile(self._zip_path(archive))
            self._zips[archive] = z
        return z

    def _scan_zip(self, archive: str, out: list[str]) -> None:
        try:
            z = self._zip(archive)
            infos = z.infolist()
        except (zipfile.BadZipFile, OSError, ValueError) as exc:
            self.problems.append(
                Problem("unreadable_archive", archive, f"cannot open zip archive: {exc}", "error")
            )
            return
        for info in infos:
            if info.is_dir():
                continue
            if is_unsafe_member(info.filename):
                self.problems.append(
                    Problem(
                        "unsafe_member",
                        archive,
                        "zip member name is absolute or climbs out of the archive; refused",
                        "error",
                        value=info.filename,
                    )
                )
                continue
            out.append(f"{archive}{ZIP_SEP}{info.filename}")

    def _scan_tar(self, archive: str, out: list[str]) -> None:
        try:
            idx = tar_index(self._zip_path(archive))
        except (tarfile.TarError, OSError, EOFError, zlib.error, ValueError) as exc:
            self.problems.append(
                Problem("unreadable_archive", archive, f"cannot open tar archive: {exc}", "error")
            )
            return
        for kind, message, value in idx.problems:
            self.problems.append(
                Problem(
                    kind, archive, message, "error" if kind != "duplicate_member" else "warning", value=value
                )
            )
        out.extend(f"{archive}{ZIP_SEP}{name}" for name in idx.members)

    def _is_tar(self, archive: str) -> bool:
        """Whether the archive ``archive`` (a tree path) is read as a tar: by its name inside a
        folder (as zips are), by its content when the root is the archive itself."""
        if self.root.is_file():
            return not zipfile.is_zipfile(self.root) and (
                is_tar_name(self.root.name) or is_tar_file(self.root)
            )
        return is_tar_name(archive)

    def paths(self) -> list[str]:
        """All file paths in the tree, sorted (deterministic)."""
        if self._paths is not None:
            return self._paths
        out: list[str] = []
        if self.root.is_file():
            if zipfile.is_zipfile(self.root):
                self._scan_zip(self.root.name, out)
            elif self._is_tar(self.root.name):
                self._scan_tar(self.root.name, out)
            else:
                raise ValueError(f"{self.root}: not a folder, a zip archive or a tar archive")
        else:
            for dirpath, dirnames, filenames in os.walk(self.root):
                dirnames.sort()
                for fn in sorted(filenames):
                    rel = Path(dirpath, fn).relative_to(self.root).as_posix()
                    if fn.lower().endswith(".zip"):
                        self._scan_zip(rel, out)
                    elif is_tar_name(fn):
                        self._scan_tar(rel, out)
                    else:
                        out.append(rel)
        out.sort()
        self._paths = out
        return out

    def read_bytes(self, path: str, *, cap: int | None = None) -> bytes:
        """The bytes of one file, at most ``cap`` (default :func:`size_cap` of its name); raises
        OSError (or zipfile errors) when it cannot be read, :class:`~gkdata.inputs.InputTooLargeError`
        over the cap (after reading at most ``cap + 1`` bytes: memory stays bounded whatever a
        zip member's header claims; a tar member is read through its own index, see
        :mod:`gkdata.readers.archive`)."""
        cap = size_cap(path) if cap is None else cap
        if ZIP_SEP in path and not (self.root / path).exists():
            archive, member = path.split(ZIP_SEP, 1)
            if self._is_tar(archive):
                return read_capped(
                    open_member(self._zip_path(archive), member), cap, what=_what(path), name=path
                )
            with self._zip(archive).open(member) as f:
                return read_capped(f, cap, what=_what(path), name=path)
        return read_capped(self.root / path, cap, what=_what(path), name=path)

    def describe(self) -> str:
        return str(self.root)

    def close(self) -> None:
        for z in self._zips.values():
            z.close()
        self._zips.clear()


def size_cap(path: str) -> int:
    """The size cap of a source file by its name: text files (grasp lists, mappings) and PCD
    point clouds get :data:`gkdata.inputs.TEXT_CAPS`, images :data:`IMAGE_CAP`."""
    name = path.lower()
    if name.endswith(".txt"):
        return TEXT_CAPS["grasps"]
    if name.endswith(".pcd"):
        return TEXT_CAPS["pcd"]
    return IMAGE_CAP


def _what(path: str) -> str:
    return (
        "text file"
        if path.lower().endswith(".txt")
        else "point cloud"
        if path.lower().endswith(".pcd")
        else "file"
    )


def read_source(tree: SourceTree, path: str, key: str) -> bytes:
    """The bytes of one of a sample's files; any failure becomes a SampleError for that sample
    (kind ``too_large`` over its size cap, ``unreadable_file`` otherwise)."""
    try:
        return tree.read_bytes(path)
    except InputTooLargeError as exc:
        raise SampleError(Problem("too_large", path, f"{exc}; sample skipped", "error", key=key)) from None
    except Exception as exc:  # OSError, zip errors, CRC mismatch
        raise SampleError(Problem("unreadable_file", path, f"cannot read: {exc}", "error", key=key)) from None


def basename(path: str) -> str:
    """File name of a tree path (zip members included)."""
    return posixpath.basename(path.split(ZIP_SEP)[-1])


def dirname(path: str) -> str:
    """Folder of a tree path, inside its archive for zip members."""
    return posixpath.dirname(path.split(ZIP_SEP)[-1])


def file_record(role: str, path: str, data: bytes) -> SourceFile:
    return SourceFile(role=role, path=path, sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))


def image_header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) announced by a PNG or TIFF header, without decoding; None if unknown.

    Raises ValueError for a header that is clearly truncated.
    """
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ValueError("truncated PNG header")
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if data[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return _tiff_size(data)
    return None


def _tiff_size(data: bytes) -> tuple[int, int]:
    end = "<" if data[:2] == b"II" else ">"
    big = data[2:4] in (b"+\x00", b"\x00+")
    try:
        if big:
            (ifd,) = struct.unpack(end + "Q", data[8:16])
            (n,) = struct.unpack(end + "Q", data[ifd : ifd + 8])
            entry, base, size = 20, ifd + 8, "Q"
        else:
            (ifd,) = struct.unpack(end + "I", data[4:8])
            (n,) = struct.unpack(end + "H", data[ifd : ifd + 2])
            entry, base, size = 12, ifd + 2, "I"
        width = height = None
        for i in range(min(n, 4096)):
            off = base + i * entry
            tag, typ = struct.unpack(end + "HH", data[off : off + 4])
            if tag not in (256, 257):
                continue
            voff = off + (12 if big else 8)
            if typ == 3:
                (val,) = struct.unpack(end + "H", data[voff : voff + 2])
            elif typ == 4:
                (val,) = struct.unpack(end + "I", data[voff : voff + 4])
            elif typ == 16 and big:
                (val,) = struct.unpack(end + "Q", data[voff : voff + 8])
            else:
                raise ValueError(f"TIFF size tag {tag} has unexpected type {typ}")
            if tag == 256:
                width = val
            else:
                height = val
    except struct.error as exc:
        raise ValueError(f"truncated TIFF header ({exc})") from None
    if width is None or height is None:
        raise ValueError("TIFF header has no ImageWidth / ImageLength")
    del size
    return int(width), int(height)


#: at most this much of what the decoders print for one image is kept (in the problem's message)
DECODER_TEXT_CAP = 600
_DECODE_LOCK = threading.Lock()
_sink: tuple[int, IO[bytes]] | None = None  # (pid, capture file) of this process
_CV_LOG_PREFIX = re.compile(r"^\[\s*[A-Z]+:\d+@[\d.]+\]\s+(?:global\s+)?\S+:\d+\s+\S+\s+")


def _sink_fd() -> int:
    """This process's capture file (an unlinked temporary file, made once per process: a forked
    worker gets its own instead of sharing the parent's offset)."""
    global _sink
    if _sink is None or _sink[0] != os.getpid():
        _sink = (os.getpid(), tempfile.TemporaryFile(prefix="gkdata-decoder-"))
    return _sink[1].fileno()


def _decoder_text(raw: bytes) -> str:
    """What the decoders printed, one clause per line: OpenCV's log prefix (``[ WARN:0@0.1] global
    grfmt_png.cpp:792 readFromStreamOrBuffer``) removed, libpng's / libtiff's own lines as printed."""
    lines = [_CV_LOG_PREFIX.sub("", ln).strip() for ln in raw.decode("utf-8", "replace").splitlines()]
    text = "; ".join(ln for ln in lines if ln)
    return text if len(text) <= DECODER_TEXT_CAP else text[: DECODER_TEXT_CAP - 3] + "..."


def _imdecode_quietly(buf: np.ndarray) -> tuple[np.ndarray | None, str, str]:
    """``cv2.imdecode`` with file descriptor 2 pointed at a capture file while it runs.

    OpenCV logs decoder failures (``PNG input buffer is incomplete``, libtiff's ``TIFFReadDirectory:
    ...``) and libpng prints its own ``libpng error`` / ``warning`` lines on the C-level stderr,
    where Python's ``sys.stderr`` redirection cannot reach. Here fd 2 is duplicated, replaced by a
    per-process temporary file for the call, and restored; whatever landed in the file is returned
    (and the file emptied). A lock serialises the decodes of one process so that no two redirects
    overlap (ingest decodes on one thread per process, so it costs no parallelism); other threads'
    C-level writes to fd 2 during a decode land in the capture too, which is why ``gkdata``'s
    progress bars write to a duplicate of fd 2 (cli). Without a usable fd 2 the decode runs plain.
    Cost: five system calls per image (~10 us; BENCHMARKS.md), against milliseconds of decoding.

    Returns (image or None, OpenCV's exception text or "", what the decoders printed or "").
    """
    with _DECODE_LOCK:
        try:
            sink = _sink_fd()
            saved = os.dup(2)
        except OSError:
            sink = saved = -1
        if saved >= 0:
            try:
                sys.stderr.flush()  # Python's own buffered text goes out before fd 2 is replaced
            except (AttributeError, OSError, ValueError):
                pass
            os.dup2(sink, 2)
        error = ""
        try:
            img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        except cv2.error as exc:
            img = None
            error = str(exc).strip().splitlines()[-1] if str(exc).strip() else "decoder error"
        finally:
            if saved >= 0:
                os.dup2(saved, 2)
                os.close(saved)
        said = ""
        if saved >= 0:
            n = os.fstat(sink).st_size
            if n:
                said = _decoder_text(os.pread(sink, min(n, 16 * DECODER_TEXT_CAP), 0))
                os.ftruncate(sink, 0)
                os.lseek(sink, 0, os.SEEK_SET)
    return img, error, said


def decode_image(
    data: bytes, *, file: str, key: str | None, mode: str, problems: list[Problem] | None = None
) -> np.ndarray:
    """Decode PNG or TIFF bytes; raise SampleError with a Problem on any failure.

    ``mode``: ``"rgb"`` -> (H, W, 3) uint8 in RGB order; ``"gray"`` -> (H, W) uint8 (the maximum
    over channels if the file has several); ``"float"`` -> (H, W) float32 as stored.
    Images whose header announces more than MAX_PIXELS pixels are refused before decoding.

    Nothing the decoders print (OpenCV, libpng, libtiff) reaches the terminal
    (:func:`_imdecode_quietly`): on a failure their words end the problem's message ("...; the
    decoder said: PNG input buffer is incomplete"); on a success they become a
    ``decoder_warning`` problem appended to ``problems`` (dropped when it is None).
    """
    size = _announced_size(data, file=file, key=key)
    img, said = _decode_as_announced(data, size, file=file, key=key)
    if said and problems is not None:
        problems.append(
            Problem("decoder_warning", file, f"decoded, with a warning: {said}", "warning", key=key)
        )
    if mode == "rgb":
        return _as_rgb(img, file=file, key=key)
    if mode == "gray":
        return _as_gray(img)
    if mode == "float":
        return _as_float(img, file=file, key=key)
    raise ValueError(f"unknown mode {mode!r}")


def _announced_size(data: bytes, *, file: str, key: str | None) -> tuple[int, int] | None:
    """The (width, height) the header announces (None if unknown); SampleError for an empty file,
    a truncated header, or more than MAX_PIXELS pixels."""
    if len(data) == 0:
        raise SampleError(Problem("empty_file", file, "image file is empty", "error", key=key))
    try:
        size = image_header_size(data)
    except ValueError as exc:
        raise SampleError(Problem("unreadable_image", file, str(exc), "error", key=key)) from None
    if size is not None and size[0] * size[1] > MAX_PIXELS:
        raise SampleError(
            Problem(
                "image_too_large",
                file,
                f"header announces {size[0]}x{size[1]} pixels, more than the {MAX_PIXELS:,} allowed; refused before decoding",
                "error",
                value=f"{size[0]}x{size[1]}",
                key=key,
            )
        )
    return size


def _decode_as_announced(
    data: bytes, size: tuple[int, int] | None, *, file: str, key: str | None
) -> tuple[np.ndarray, str]:
    """The decoded image and what the decoders printed; SampleError when nothing decodes or the
    decoded size is not the header's ``size``."""
    img, error, said = _imdecode_quietly(np.frombuffer(data, np.uint8))
    detail = error or "decoder returned nothing (truncated or not an image)"
    if said:
        detail += f"; the decoder said: {said}"
    if img is None:
        raise SampleError(
            Problem("unreadable_image", file, f"cannot decode image: {detail}", "error", key=key)
        )
    if size is not None and (img.shape[1], img.shape[0]) != size:
        raise SampleError(
            Problem(
                "unreadable_image",
                file,
                f"decoded size {img.shape[1]}x{img.shape[0]} differs from the header's {size[0]}x{size[1]} (truncated?)"
                + (f"; the decoder said: {said}" if said else ""),
                "error",
                key=key,
            )
        )
    return img, said


def _as_rgb(img: np.ndarray, *, file: str, key: str | None) -> np.ndarray:
    """(H, W, 3) uint8 RGB from OpenCV's BGR / BGRA / gray 8-bit image."""
    if img.dtype != np.uint8:
        raise SampleError(
            Problem(
                "bad_image_type",
                file,
                f"expected 8-bit colour, got {img.dtype}",
                "error",
                value=str(img.dtype),
                key=key,
            )
        )
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(img)


def _as_gray(img: np.ndarray) -> np.ndarray:
    """(H, W) uint8: the maximum over channels; a non-8-bit image becomes 0 / 255 (nonzero -> 255)."""
    if img.ndim == 3:
        img = img.max(axis=2)
    if img.dtype != np.uint8:
        img = (img > 0).astype(np.uint8) * 255
    return np.ascontiguousarray(img)


def _as_float(img: np.ndarray, *, file: str, key: str | None) -> np.ndarray:
    """(H, W) float32 as stored; SampleError for an image with channels."""
    if img.ndim == 3:
        raise SampleError(
            Problem(
                "bad_image_type",
                file,
                f"expected a single-channel depth image, got {img.shape[2]} channels",
                "error",
                key=key,
            )
        )
    return img.astype(np.float32, copy=False)


def decode_text(data: bytes, *, file: str, key: str | None, problems: list[Problem]) -> str:
    """UTF-8 text; non-UTF-8 bytes are reported and decoded as Latin-1 so that the numbers survive."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        problems.append(
            Problem(
                "non_utf8",
                file,
                "file is not valid UTF-8; read as Latin-1",
                "warning",
                line=line,
                value=repr(data[exc.start : exc.start + 8]),
                key=key,
            )
        )
        return data.decode("latin-1")
