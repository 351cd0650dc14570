"""How every file we read is read: with a size cap, from a regular file, and a companion never
through a link.

One reader for every input, user-given or our own companion (keys files, journals, claims, locks,
camera, extrinsics and gripper files, recipes, configs, cv.json, eval summaries):

* **A cap on every read.** :func:`read_capped` reads at most ``cap + 1`` bytes and raises
  :class:`InputTooLargeError` past ``cap``: memory stays bounded whatever the file is (a 300 MB
  grasp file of newlines, ``/dev/zero`` behind a link). The caps are :data:`TEXT_CAPS`, stated in
  the ``--help`` of the options that read such files.
* **Regular files (and pipes) only.** A device, a folder or a socket is refused with
  :class:`NotAFileError` before a byte is read; a FIFO or a pipe (``<(...)``) is read under the cap.
  The file is opened non-blocking, so a FIFO nobody writes never hangs the check.
* **Companions are never followed through a link.** :func:`open_companion` opens a file we create
  or write next to a store (a reviewer's lock, a claim) with ``O_NOFOLLOW`` and refuses anything
  but a regular file: a planted symlink is never truncated nor written through.
* **Errors show a bounded excerpt.** :func:`excerpt` shows a value in at most ``limit`` characters
  without building its whole ``repr`` (a YAML alias bomb expands to gigabytes when printed).

Every error here is an :class:`InputError` with a ``kind`` (``"too_large"``, ``"not_a_file"``,
``"not_text"``, ``"link"``, ``"hard_link"``, ``"unreadable"``) and a message that names the file.
"""

from __future__ import annotations

import json
import os
import stat
from typing import IO, Any

__all__ = [
    "InputError",
    "InputTooLargeError",
    "NotAFileError",
    "TEXT_CAPS",
    "excerpt",
    "open_companion",
    "read_capped",
    "read_json",
    "read_text",
]

#: Size caps on inputs, in bytes: generous for real files (a Jacquard grasp file is < 0.2 MB,
#: a Cornell PCD ~6 MB, Cornell's z.txt ~0.2 MB), small enough that memory stays bounded.
TEXT_CAPS = {
    "grasps": 16 * 2**20,
    "pcd": 64 * 2**20,
    "object_map": 16 * 2**20,
    "csv": 64 * 2**20,
    "json": 64 * 2**20,
    "yaml": 1 * 2**20,
    "keys": 64 * 2**20,
    "journal": 256 * 2**20,
    "claim": 64 * 2**10,
}

PathLike = str | os.PathLike[str]


class InputError(ValueError):
    """An input file that cannot be read as asked; ``kind`` says why (see the module docstring)."""

    kind = "unreadable"

    def __init__(self, message: str, *, kind: str | None = None) -> None:
        super().__init__(message)
        if kind is not None:
            self.kind = kind


class InputTooLargeError(InputError):
    """An input over its size cap (:data:`TEXT_CAPS`)."""

    kind = "too_large"


class NotAFileError(InputError):
    """An input that is a device, a folder or a socket (or, for a companion, a link)."""

    kind = "not_a_file"


def _cap_text(cap: int) -> str:
    if cap >= 2**20:
        return f"{cap / 2**20:.0f} MB"
    return f"{cap / 2**10:.0f} KB"


def _open_checked(path: PathLike, *, follow_links: bool) -> int:
    """An fd of ``path`` opened for reading, after checking it is a regular file or a FIFO."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    if not follow_links:
        flags |= getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        if not follow_links and os.path.islink(path):
            raise NotAFileError(f"{path}: is a symbolic link; refusing to follow it", kind="link") from None
        raise
    try:
        st = os.fstat(fd)
        if not (stat.S_ISREG(st.st_mode) or stat.S_ISFIFO(st.st_mode)):
            what = "a folder" if stat.S_ISDIR(st.st_mode) else "a device or socket"
            raise NotAFileError(f"{path}: is {what}, not a regular file; not read")
        if stat.S_ISFIFO(st.st_mode) and hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)  # a pipe is read to its end, under the cap
    except BaseException:
        os.close(fd)
        raise
    return fd


def _read_upto(f: IO[bytes], n: int) -> bytes:
    """At most ``n`` bytes of ``f``, reserving memory for what is there: ``f.read(n)`` itself reserves
    ``n`` bytes first (a 256 MB cap cost 256 MB per 1 KB file). A regular file is read at its size
    (plus one byte, to see it grew); a pipe in 1 MB pieces."""
    st = os.fstat(f.fileno())
    if stat.S_ISREG(st.st_mode):
        data = f.read(min(n, st.st_size + 1))
        if len(data) < min(n, st.st_size + 1) or len(data) >= n:
            return data
        return data + f.read(n - len(data))  # it grew since fstat
    parts, got = [], 0
    while got < n:
        chunk = f.read(min(n - got, 1 << 20))
        if not chunk:
            break
        parts.append(chunk)
        got += len(chunk)
    return b"".join(parts)


def read_capped(
    source: PathLike | IO[bytes],
    cap: int,
    *,
    what: str = "file",
    name: str | None = None,
    follow_links: bool = True,
) -> bytes:
    """The bytes of ``source`` (a path or a binary file object), at most ``cap``.

    A path must be a regular file or a pipe (:class:`NotAFileError` otherwise); with
    ``follow_links=False`` a symbolic link is refused too. A larger input raises
    :class:`InputTooLargeError` after reading ``cap + 1`` bytes (memory stays bounded).
    OSError (missing file, no permission) passes through.
    """
    if isinstance(source, (str, os.PathLike)):
        fd = _open_checked(source, follow_links=follow_links)
        with os.fdopen(fd, "rb") as f:
            data = _read_upto(f, cap + 1)
        name = name or str(source)
    else:
        data = source.read(cap + 1)
        name = name or str(getattr(source, "name", what))
    if len(data) > cap:
        raise InputTooLargeError(f"{name}: {what} larger than the {_cap_text(cap)} cap; not read")
    return data


def read_text(
    path: PathLike,
    cap: int,
    *,
    what: str = "file",
    follow_links: bool = True,
) -> str:
    """The UTF-8 text of ``path`` (a leading byte-order mark removed), read by :func:`read_capped`.

    Raises:
        InputError: over the cap, not a regular file, unreadable (the OS's reason), or not UTF-8
            (kind ``"not_text"``, with the byte offset); every message names the file.
    """
    try:
        data = read_capped(path, cap, what=what, follow_links=follow_links)
    except InputError:
        raise
    except OSError as exc:
        raise InputError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8").removeprefix("\ufeff")
    except UnicodeDecodeError as exc:
        raise InputError(
            f"{path}: the {what} is not UTF-8 text (byte {exc.start})", kind="not_text"
        ) from None


def read_json(path: PathLike, cap: int = TEXT_CAPS["json"], *, what: str = "JSON file") -> Any:
    """The JSON document in ``path``, read by :func:`read_text`.

    Raises:
        InputError: as :func:`read_text`, or kind ``"not_json"`` for text that does not parse
            (with line and column) or nests too deeply to parse (100,000 ``[``).
    """
    text = read_text(path, cap, what=what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(
            f"{path}:{exc.lineno}:{exc.colno}: the {what} is not valid JSON ({exc.msg})", kind="not_json"
        ) from None
    except RecursionError:
        raise InputError(f"{path}: the {what} nests too deeply to read", kind="not_json") from None


def open_companion(path: PathLike, flags: int, mode: int = 0o644) -> int:
    """``os.open(path, flags | O_NOFOLLOW, mode)`` for a file we create or write beside a store (a
    lock, a claim), refusing a symbolic link (never truncated nor written through), anything
    but a regular file, and, when opened for writing, a file with several hard links. Returns the
    fd; the caller closes it.

    Raises:
        NotAFileError: ``path`` is a link (kind ``"link"``), a device, a folder or a FIFO, or
            a hard-linked file opened for writing (kind ``"hard_link"``).
        OSError: as :func:`os.open`.
    """
    nofollow = getattr(os, "O_NOFOLLOW", 0)
    cloexec = getattr(os, "O_CLOEXEC", 0)
    # O_TRUNC is applied only after the checks: a FIFO or device must not be touched at all
    trunc = flags & os.O_TRUNC
    try:
        fd = os.open(path, (flags & ~os.O_TRUNC) | nofollow | cloexec | getattr(os, "O_NONBLOCK", 0), mode)
    except OSError:
        if os.path.islink(path):
            raise NotAFileError(
                f"{path}: is a symbolic link; a companion file is never followed through a link "
                "(remove the link)",
                kind="link",
            ) from None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise NotAFileError(f"{path}: is not a regular file; refusing to open it")
        writes = flags & (os.O_WRONLY | os.O_RDWR)
        if writes and st.st_nlink > 1:  # writing would change the file under its other names too
            raise NotAFileError(
                f"{path}: has {st.st_nlink} hard links; a companion file is never written through "
                "another name (remove the extra links)",
                kind="hard_link",
            )
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        if trunc:
            os.ftruncate(fd, 0)
    except BaseException:
        os.close(fd)
        raise
    return fd


def excerpt(value: Any, limit: int = 60) -> str:
    """``repr``-like text of ``value`` in at most ``limit`` characters, built without the whole
    ``repr`` (containers are walked only as far as the budget reaches, so a structure that expands
    to gigabytes costs ``limit`` characters' work)."""
    out: list[str] = []
    budget = [limit + 1]

    def emit(s: str) -> bool:
        if budget[0] <= 0:
            return False
        out.append(s[: budget[0]])
        budget[0] -= len(s)
        return budget[0] > 0

    def walk(v: Any, depth: int) -> bool:
        if depth > 20:
            return emit("...")
        if isinstance(v, dict):
            if not emit("{"):
                return False
            for i, (k, x) in enumerate(v.items()):
                if (
                    (i and not emit(", "))
                    or not walk(k, depth + 1)
                    or not emit(": ")
                    or not walk(x, depth + 1)
                ):
                    return False
            return emit("}")
        if isinstance(v, (list, tuple)):
            open_, close = ("[", "]") if isinstance(v, list) else ("(", ")")
            if not emit(open_):
                return False
            for i, x in enumerate(v):
                if (i and not emit(", ")) or not walk(x, depth + 1):
                    return False
            return emit(close)
        if isinstance(v, str):
            return emit(repr(v[: budget[0] + 2]) if len(v) > budget[0] else repr(v))
        if isinstance(v, (bytes, bytearray)):
            return emit(repr(bytes(v[: budget[0] + 2])))
        return emit(repr(v)[: budget[0] + 2])

    walk(value, 0)
    s = "".join(out)
    return s if len(s) <= limit else s[: limit - 3] + "..."
