"""How every file we write is written: never over an input, atomically, and as strict JSON.

Three rules, one place (the CLI of both packages and the library's writers use them):

* **An output is never an input.** :func:`check_outputs` compares each output path with each
  input and the input's companions (a store's review journal and lock, its ``.tmp`` and
  ``.partial`` siblings: :func:`store_companions`), by resolved path and, for files that exist,
  by device and inode (a hard link or a bind mount is caught too). A conflict raises
  :class:`OutputConflictError` before any work starts; the CLI exits 2.
* **Nothing is half-written.** :func:`atomic_path` yields a temporary sibling of the target to
  write; on success it is fsync'd and renamed over the target (the folder fsync'd too), on any
  failure removed. A symlinked target is written at its real path (the link keeps pointing at
  the new data); a replaced file keeps its mode and, where the process may set it, its owner.
  The temporary sibling gets a fresh random name, created exclusively: a file or symlink
  planted beside the target is never written through.
  Only regular files are ever replaced: a device, a folder or a FIFO at the target is refused
  (:class:`OutputConflictError`), ``--overwrite`` included. A file with several hard links is
  refused too: a rename would detach it from its other names.
* **JSON is strict.** :func:`dumps` writes no ``NaN`` / ``Infinity`` token: a non-finite float
  becomes ``null`` (every schema that holds a float that can be undefined allows ``null``).

Inputs are read by :mod:`gkdata.inputs` (a size cap, regular files only, companions never
through a link).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
import stat
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "OutputConflictError",
    "atomic_path",
    "atomic_write",
    "check_outputs",
    "check_replaceable",
    "dumps",
    "finite_or_none",
    "store_companions",
]


class OutputConflictError(ValueError):
    """An output path that would overwrite one of the command's inputs (or their companions), or a
    target that is not a regular file. Raised before any work starts."""


PathLike = str | os.PathLike[str]


def store_companions(store: PathLike) -> list[Path]:
    """The files that belong to a store besides itself: its review journal and lock
    (:mod:`gkdata.curation.journal`), the reviewers' claims folder (:mod:`gkdata.curation.claims`),
    the ``.tmp`` of an atomic rewrite, the ``.partial`` folder of an interrupted ingest."""
    p = Path(store)
    suffixes = (".review.jsonl", ".review.lock", ".review.claims", ".tmp", ".partial")
    return [p.with_name(p.name + suffix) for suffix in suffixes]


def _identity(path: Path) -> tuple[str, tuple[int, int] | None]:
    real = os.path.realpath(path)
    try:
        st = os.stat(real)
    except OSError:
        return real, None
    return real, (st.st_dev, st.st_ino)


def check_outputs(
    outputs: Iterable[tuple[str, PathLike | None]],
    inputs: Iterable[tuple[str, PathLike | None]],
    *,
    stores: Iterable[PathLike | None] = (),
) -> None:
    """Refuse an output that is one of the inputs, a store's companion, or another output.

    Args:
        outputs: ``(option name, path)`` of each file the command will write (None: not written).
        inputs: ``(what, path)`` of each file the command reads (None: not given).
        stores: stores among the inputs: their companions (:func:`store_companions`) are protected
            too. A store the command updates in place is not an output here.

    Raises:
        OutputConflictError: naming the option, the path and the input it would overwrite.
    """
    protected: list[tuple[str, str, tuple[int, int] | None]] = []
    for what, p in inputs:
        if p is not None:
            protected.append((what, *_identity(Path(p))))
    for s in stores:
        if s is not None:
            for c in store_companions(s):
                protected.append((f"the companion {c.name} of the store {s}", *_identity(c)))
    seen: list[tuple[str, str, tuple[int, int] | None]] = []
    for option, p in outputs:
        if p is None:
            continue
        real, ident = _identity(Path(p))
        for what, other_real, other_ident in protected + seen:
            same = real == other_real or (ident is not None and ident == other_ident)
            if same:
                raise OutputConflictError(
                    f"{option} {p} is {what}; it would be overwritten; choose another path"
                )
        seen.append((f"the path of {option} too", real, ident))


def check_replaceable(path: PathLike) -> None:
    """Raise :class:`OutputConflictError` when ``path`` exists and is not a regular file with one
    link (a device such as /dev/null, a folder, a FIFO, a hard-linked file): we only ever
    replace regular files."""
    try:
        st = os.stat(os.path.realpath(path))
    except FileNotFoundError:
        return
    if not stat.S_ISREG(st.st_mode):
        raise OutputConflictError(f"{path} exists and is not a regular file; refusing to replace it")
    if st.st_nlink > 1:
        raise OutputConflictError(
            f"{path} has {st.st_nlink} hard links; replacing it would detach the others "
            "(copy it to a file of its own first)"
        )


def _fsync_path(path: PathLike) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - file systems without fsync on folders
        pass
    finally:
        os.close(fd)


#: how many fresh names :func:`atomic_path` tries before giving up (each is 8 random bytes: a clash
#: means someone is planting files at a rate we cannot win against)
_TMP_TRIES = 16


def _create_tmp(target: Path, suffix: str) -> Path:
    """A new, empty regular file beside ``target`` named ``.NAME.PID-RANDOM<suffix>``, created
    exclusively (``O_CREAT | O_EXCL | O_NOFOLLOW``): a file or symlink planted at any name is never
    opened, let alone written through. Its mode is 0o666 less the umask, like any new file."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    for _ in range(_TMP_TRIES):
        tmp = target.with_name(f".{target.name}.{os.getpid()}-{secrets.token_hex(8)}{suffix}")
        try:
            fd = os.open(tmp, flags, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise OutputConflictError(  # pragma: no cover - 16 clashes of 64 random bits
        f"{target}: no fresh temporary name beside it after {_TMP_TRIES} tries; "
        "something keeps creating files in its folder"
    )


@contextlib.contextmanager
def atomic_path(path: PathLike, *, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary sibling of ``path`` to write; then fsync it, give it the mode (and owner)
    of the file it replaces, rename it over ``path`` and fsync the folder. On any failure the
    temporary file is removed and ``path`` is untouched. A symlink at ``path`` is followed: the
    real file is replaced and the link stays. Raises :class:`OutputConflictError` when ``path``
    is not a regular file (see :func:`check_replaceable`).

    The temporary sibling is ``.NAME.PID-RANDOM<suffix>`` (``suffix`` ends the name, for writers
    that insist on an extension), created empty and exclusively before it is yielded, so a file or
    a symlink planted at a guessable name (``NAME.tmp``, say) is never written through. Writers
    open the yielded path for writing and truncate it (``open(tmp, "wb")``, ``h5py.File(tmp, "w")``,
    ``torch.save``, rerun's ``save``); one that removes it and writes nothing leaves ``path``
    untouched."""
    check_replaceable(path)
    target = Path(os.path.realpath(path))
    try:
        old = os.stat(target)
    except FileNotFoundError:
        old = None
    tmp = _create_tmp(target, suffix)
    try:
        yield tmp
        if tmp.exists():
            if old is not None:
                os.chmod(tmp, stat.S_IMODE(old.st_mode))
                if hasattr(os, "chown"):
                    with contextlib.suppress(OSError):  # only root (or the owner, for the group) may
                        os.chown(tmp, old.st_uid, old.st_gid)
            _fsync_path(tmp)
            os.replace(tmp, target)
            _fsync_path(target.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(path: PathLike, data: str | bytes) -> None:
    """Write ``data`` (text as UTF-8) to ``path`` through :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)


def finite_or_none(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, +-inf; numpy scalars too) replaced by None,
    recursively through dicts, lists and tuples."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    if hasattr(obj, "dtype") and getattr(obj, "shape", None) == () and getattr(obj.dtype, "kind", "") == "f":
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` that writes strict JSON: non-finite floats become null
    (:func:`finite_or_none`) and ``allow_nan=False`` guarantees no NaN token slips through."""
    return json.dumps(finite_or_none(obj), allow_nan=False, **kwargs)
