"""Tar archives (``.tar``, ``.tar.gz``, ``.tgz``) read in place, like zip archives.

:class:`~gkdata.readers.common.SourceTree` names a tar member ``<archive>!<member>`` as it names a
zip member. This module lists an archive's members once and reads any member later, without
extracting anything:

* **Listing** walks the archive's headers once (:func:`tar_index`). Only regular files are
  listed. A member whose name is absolute or climbs out with ``..``, a symbolic link, a hard link,
  a device or FIFO, and a sparse file are refused and reported (``unsafe_member`` /
  ``unsupported_member``); a name that repeats an earlier member's is reported and the first copy
  is used. A damaged archive keeps the members listed before the damage and reports the rest
  (``unreadable_archive``). Member names are normalised (``./01/x`` -> ``01/x``).
* **Plain tar**: a member is read with one positional read at the data offset its header gave
  (``os.pread``): random access costs nothing.
* **Gzip-compressed tar** (by its magic bytes, whatever the name): gzip is not seekable, and
  ``tarfile``'s own random access re-decompresses from the start of the archive at every backward
  step (measured on the 10 real Jacquard samples: see BENCHMARKS.md). Here the listing pass, which
  has to decompress the whole archive anyway, also keeps *checkpoints* of the inflater
  (``zlib.Decompress.copy()``, ~40 KB each) every ``max(2 MiB, compressed size / 512)`` bytes of
  tar data. A member read then starts from the nearest checkpoint at or before it, so it
  decompresses at most one spacing plus the member, in any order; reads that go forward continue
  from where the previous read stopped. Memory is bounded whatever the inflated size: at most
  :data:`MAX_CHECKPOINTS` (512) checkpoints are kept; when a stream outgrows them (a highly
  compressible member, such as gigabytes of zeros in a few megabytes), every other checkpoint is
  dropped and the spacing doubles. A checkpoint is taken where a 16 KiB piece of compressed input
  is used up, so that it holds zlib's state only (a copy of the inflater keeps its unconsumed
  input): about 20 MB at most per archive. A member read costs at most one spacing of
  decompression (for an archive that outgrew the checkpoints, its inflated size / 256). The gzip
  CRC is verified once, during the listing pass.
* Indexes live per process (the two most recently used archives), keyed by path, size,
  modification time and process id, so every reader in a process (one per ingest shard) shares
  one listing pass, and each worker process makes its own (one sequential decompression per worker).

A member's size cap is applied like a zip member's: :func:`open_member` returns a file object of
the member's exact length, and the caller reads at most ``cap + 1`` bytes of it.
"""

from __future__ import annotations

import os
import posixpath
import re
import tarfile
import threading
import zlib
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "TAR_SUFFIXES",
    "is_tar_name",
    "is_tar_file",
    "is_unsafe_member",
    "TarIndex",
    "tar_index",
    "open_member",
    "MAX_CHECKPOINTS",
]

TAR_SUFFIXES = (".tar", ".tar.gz", ".tgz")
_GZIP_MAGIC = b"\x1f\x8b"
_CHUNK = 1 << 18  # compressed bytes read at a time
_BLOCK = 1 << 20  # most decompressed bytes produced by one inflate call (bounds memory on zip bombs)
_CACHE_SIZE = 2
_FEED = 1 << 14  # compressed bytes given to the inflater per call (bounds what a checkpoint holds)
#: the most inflater checkpoints one gzip stream keeps (beyond: every other dropped, spacing doubled)
MAX_CHECKPOINTS = 512


def is_tar_name(name: str) -> bool:
    """True for the file names read as tar archives: ``.tar``, ``.tar.gz``, ``.tgz`` (any case)."""
    return name.lower().endswith(TAR_SUFFIXES)


def is_tar_file(path: str | os.PathLike[str]) -> bool:
    """True when ``path`` is a tar archive, plain or gzip-compressed (by content, not by name)."""
    try:
        with open(path, "rb") as f:
            head = f.read(2)
        if head == _GZIP_MAGIC:
            return True
        return tarfile.is_tarfile(path)
    except OSError:
        return False


def is_unsafe_member(name: str) -> bool:
    """True for an archive member name that is absolute (``/x``, ``\\x``, ``C:x``) or climbs out with ``..``."""
    if name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name):
        return True
    return any(p == ".." for p in re.split(r"[\\/]+", name))


class _Inflater:
    """A read-only, seekable view of the decompressed bytes of a gzip file (one or more gzip
    members, zero padding between them tolerated), with inflater checkpoints recorded every
    ``spacing`` bytes the first time the data is decompressed. ``seek`` backwards (or far forward)
    restarts from the nearest checkpoint at or before the target. At most ``max_checkpoints`` are
    kept: beyond, every other one is dropped and the spacing doubles (memory stays bounded
    whatever the inflated size; a read then decompresses at most the doubled spacing)."""

    def __init__(self, path: str, spacing: int, max_checkpoints: int = MAX_CHECKPOINTS):
        if max_checkpoints < 2:
            raise ValueError(f"max_checkpoints must be at least 2, got {max_checkpoints}")
        self._f = open(path, "rb")  # noqa: SIM115 - closed by close()
        self._spacing = spacing
        self._max_checkpoints = max_checkpoints
        self._block = max(4096, min(_BLOCK, spacing // 2))  # output blocks fine enough for the spacing
        # (decompressed offset, compressed offset, inflater state or None for a fresh gzip member)
        self._checkpoints: list[tuple[int, int, zlib._Decompress | None]] = [(0, 0, None)]
        self._frontier = 0  # furthest decompressed offset reached so far
        self._restore(self._checkpoints[0])

    def _restore(self, cp: tuple[int, int, zlib._Decompress | None]) -> None:
        dec, comp, state = cp
        self._f.seek(comp)
        self._d = state.copy() if state is not None else zlib.decompressobj(16 + zlib.MAX_WBITS)
        self._fresh = state is None  # at the start of a gzip member (zero padding allowed)
        self._pending = b""  # compressed bytes read from the file
        self._used = 0  # how many of them the inflater has consumed
        self._piece_end = 0  # end of the piece of _pending being fed (see _more)
        self._dec = dec  # decompressed offset of the inflater's next output byte
        self._buf = b""  # decompressed bytes not yet consumed
        self._off = 0  # how much of _buf is consumed
        self._eof = False

    def _comp_pos(self) -> int:
        return self._f.tell() - (len(self._pending) - self._used)

    def _more(self) -> bytes:
        """The next block of decompressed bytes (b"" at the end of the file)."""
        while not self._eof:
            if self._used >= len(self._pending):
                self._pending, self._used, self._piece_end = self._f.read(_CHUNK), 0, 0
            data = self._pending
            if self._fresh:
                self._used = len(data) - len(data[self._used :].lstrip(b"\x00"))
                if self._used >= len(data):
                    if not data:
                        self._eof = True
                        return b""
                    continue  # zero padding after a gzip member
                self._fresh = False
            if not data:
                raise EOFError("the gzip stream ends before its end-of-stream marker (truncated archive)")
            # the input in pieces of _FEED bytes, each fed until consumed: a copy of the inflater
            # keeps its unconsumed input, so checkpoints are taken where a piece ends (none left)
            if self._used >= self._piece_end:
                self._piece_end = min(len(data), self._used + _FEED)
            piece = memoryview(data)[self._used : self._piece_end]
            out = self._d.decompress(piece, self._block)
            if self._d.eof:  # this gzip member is complete; what follows may be another member
                self._used += len(piece) - len(self._d.unused_data)
                self._d = zlib.decompressobj(16 + zlib.MAX_WBITS)
                self._fresh = True
            else:
                self._used += len(piece) - len(self._d.unconsumed_tail)
            self._dec += len(out)
            if self._dec > self._frontier:
                self._frontier = self._dec
                if self._dec >= self._checkpoints[-1][0] + self._spacing and (
                    self._fresh or not self._d.unconsumed_tail
                ):
                    state = None if self._fresh else self._d.copy()
                    self._checkpoints.append((self._dec, self._comp_pos(), state))
                    if len(self._checkpoints) > self._max_checkpoints:
                        self._checkpoints = self._checkpoints[::2]  # keeps the start (index 0)
                        self._spacing *= 2
            if out:
                return out
        return b""

    def tell(self) -> int:
        return self._dec - (len(self._buf) - self._off)

    def read(self, n: int = -1) -> bytes:
        parts: list[bytes] = []
        want = n
        while want != 0:
            if self._off >= len(self._buf):
                self._buf, self._off = self._more(), 0
                if not self._buf:
                    break
            end = len(self._buf) if want < 0 else min(len(self._buf), self._off + want)
            parts.append(self._buf[self._off : end])
            if want > 0:
                want -= end - self._off
            self._off = end
        return b"".join(parts)

    def seek(self, pos: int, whence: int = 0) -> int:
        if whence == 1:
            pos += self.tell()
        elif whence != 0:
            raise OSError("only absolute and relative seeks are supported")
        here = self.tell()
        buffered_start = self._dec - len(self._buf)
        if buffered_start <= pos <= self._dec:
            self._off = pos - buffered_start  # inside the block at hand
            return pos
        i = max(j for j, cp in enumerate(self._checkpoints) if cp[0] <= pos)
        if pos < here or self._checkpoints[i][0] > self._dec:
            self._restore(self._checkpoints[i])  # behind us, or a checkpoint ahead is nearer
        skip = pos - self._dec  # the block at hand (if any) lies wholly before pos
        self._buf, self._off = b"", 0
        while skip > 0:  # forward: decompress and drop
            block = self._more()
            if not block:
                break
            if len(block) > skip:
                self._buf, self._off = block, skip
                break
            skip -= len(block)
            self._buf, self._off = b"", 0
        return self.tell()

    def close(self) -> None:
        self._f.close()


@dataclass
class TarIndex:
    """The members of one tar archive: ``members`` maps a normalised member name to its
    ``(data offset, size)`` in the tar stream; ``problems`` holds ``(kind, message, value)`` of
    every member refused while listing (:mod:`gkdata.readers.archive`)."""

    path: str
    compressed: bool
    members: dict[str, tuple[int, int]] = field(default_factory=dict)
    problems: list[tuple[str, str, str | None]] = field(default_factory=list)
    _fd: int = -1
    _inflater: _Inflater | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @classmethod
    def build(cls, path: str) -> TarIndex:
        """List ``path`` (raises OSError / tarfile.TarError when it is not a readable tar at all)."""
        with open(path, "rb") as f:
            compressed = f.read(2) == _GZIP_MAGIC
        idx = cls(path, compressed)
        if compressed:
            spacing = max(2 << 20, os.path.getsize(path) // 512)
            idx._inflater = _Inflater(path, spacing)
            stream = idx._inflater
        else:
            idx._fd = os.open(path, os.O_RDONLY)
            stream = open(path, "rb")  # noqa: SIM115 - closed below
        try:
            tf = tarfile.open(fileobj=stream, mode="r:")  # type: ignore[arg-type]
        except BaseException:
            idx.close()
            if not compressed:
                stream.close()
            raise
        try:
            idx._list(tf)
        finally:
            if not compressed:
                stream.close()
        return idx

    def _list(self, tf: tarfile.TarFile) -> None:
        listed = 0
        try:
            while True:
                info = tf.next()
                if info is None:
                    break
                listed += 1
                self._add(info)
                tf.members.clear()  # keep memory flat: the index has what it needs
        except (tarfile.TarError, OSError, EOFError, zlib.error) as exc:
            self.problems.append(
                (
                    "unreadable_archive",
                    f"tar archive is damaged after {listed} members ({exc}); "
                    "the members listed before the damage are used",
                    None,
                )
            )

    def _add(self, info: tarfile.TarInfo) -> None:
        name = info.name
        if info.isdir():
            return
        if is_unsafe_member(name):
            self.problems.append(
                ("unsafe_member", "tar member name is absolute or climbs out of the archive; refused", name)
            )
            return
        kind = (
            "symbolic link"
            if info.issym()
            else "hard link"
            if info.islnk()
            else "device or FIFO"
            if (info.ischr() or info.isblk() or info.isfifo())
            else None
        )
        if kind is not None:
            self.problems.append(
                ("unsafe_member", f"tar member is a {kind}, not a regular file; refused", name)
            )
            return
        if not info.isreg():
            self.problems.append(
                (
                    "unsupported_member",
                    f"tar member of type {info.type!r} is not a regular file; refused",
                    name,
                )
            )
            return
        if info.issparse():
            self.problems.append(("unsupported_member", "tar member is a sparse file; refused", name))
            return
        norm = posixpath.normpath(name.replace("\\", "/"))
        if norm in self.members:
            self.problems.append(
                ("duplicate_member", "tar member appears again; the first copy is used", norm)
            )
            return
        self.members[norm] = (info.offset_data, info.size)

    def read_at(self, offset: int, n: int) -> bytes:
        if self._inflater is None:
            return os.pread(self._fd, n, offset)
        with self._lock:
            self._inflater.seek(offset)
            return self._inflater.read(n)

    def close(self) -> None:
        if self._inflater is not None:
            self._inflater.close()
            self._inflater = None
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass


class _MemberFile:
    """A file object over one member's bytes (``read`` never goes past the member's end)."""

    def __init__(self, index: TarIndex, name: str):
        self._index = index
        self._offset, self._size = index.members[name]
        self._pos = 0
        self.name = name

    def read(self, n: int = -1) -> bytes:
        left = self._size - self._pos
        n = left if n < 0 else min(n, left)
        if n <= 0:
            return b""
        data = self._index.read_at(self._offset + self._pos, n)
        if len(data) < n:
            raise OSError(
                f"tar member {self.name} is truncated: {self._pos + len(data)} of {self._size} bytes"
            )
        self._pos += n
        return data

    def __enter__(self) -> _MemberFile:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


_CACHE: OrderedDict[tuple, TarIndex] = OrderedDict()
_CACHE_LOCK = threading.Lock()


def tar_index(path: str | os.PathLike[str]) -> TarIndex:
    """The (cached, per-process) index of the tar archive at ``path``."""
    real = os.path.realpath(path)
    st = os.stat(real)
    key = (real, st.st_size, st.st_mtime_ns, os.getpid())
    with _CACHE_LOCK:
        idx = _CACHE.get(key)
        if idx is not None:
            _CACHE.move_to_end(key)
            return idx
        idx = TarIndex.build(real)
        _CACHE[key] = idx
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)  # closed when its last open member file lets go of it (__del__)
        return idx


def open_member(path: str | os.PathLike[str], member: str) -> _MemberFile:
    """A file object over ``member`` (a normalised name) of the tar archive at ``path``; KeyError
    when the archive lists no such regular file."""
    idx = tar_index(path)
    if member not in idx.members:
        raise KeyError(f"no regular file {member!r} in the tar archive {Path(path).name}")
    return _MemberFile(idx, member)
