"""What every export format shares: the options, the choice of samples (``--keys``, ``--split``),
the folder written into a hidden sibling and renamed when complete, the read-ahead loop with its
progress callback, and the report (``schemas/export-report.schema.json``). The formats import
this module; :mod:`gkdata.export.exporter` joins them."""

from __future__ import annotations

import os
import re
import secrets
import shutil
import socket
import stat
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from gkdata.sample import Sample
from gkdata.splits import SPLITS, split_of

__all__ = [
    "FORMATS",
    "REPORT_FILE",
    "REPORT_VERSION",
    "ExportError",
    "ExportOptions",
    "FormatWriter",
    "check_earlier_export",
    "check_options",
    "clear_stale_stages",
    "new_stage",
    "STAGE_MARK",
    "float_text",
    "printed_report",
    "make_report",
    "publish",
    "safe_name",
    "select_keys",
    "write_all",
]

FORMATS = ("jacquard", "cornell", "gknet-coco", "gknet-cornell")
REPORT_VERSION = "1.1"
#: the report, also written into the exported folder (it marks a folder --overwrite may replace)
REPORT_FILE = "gkdata-export.json"


class ExportError(Exception):
    """An export that cannot run: a bad option, a key file line, a sample the format cannot hold
    (``io`` False: a usage error), or an input or output path that cannot be used (``io`` True:
    an output folder that is taken, a key file that cannot be read). The message names the file,
    line, key or value."""

    def __init__(self, message: str, *, io: bool = False):
        super().__init__(message)
        self.io = io


@dataclass(frozen=True)
class ExportOptions:
    """What :func:`export` writes.

    Args:
        store: the store file to export.
        out: the folder to write (must not exist unless ``overwrite``).
        fmt: ``jacquard``, ``cornell``, ``gknet-coco`` or ``gknet-cornell``.
        keys_file: a text file of sample keys to export (one per line; blank lines and ``#``
            comments ignored), or None for every sample.
        split: only the samples of this object-wise split (``train``, ``val``, ``test``; by
            :func:`gkdata.splits.split_of`, as gknet trains), or None for all.
        size: letterbox every sample to ``size x size`` on the way out (images, depths, mask and
            grasps through one affine, as ``build-ajd --size`` does), or None to keep the store's.
        overwrite: replace ``out`` when it is provably an earlier export: its ``gkdata-export.json``
            validates and lists every file in it (:func:`check_earlier_export`); anything else
            is refused and nothing deleted.
        workers: threads that encode and write files while the next sample is read (1-16).
    """

    store: str
    out: str
    fmt: str
    keys_file: str | None = None
    split: str | None = None
    size: int | None = None
    overwrite: bool = False
    workers: int = 2


class FormatWriter(Protocol):
    """One export format: :meth:`check` refuses what it cannot hold before anything is written,
    :meth:`write` writes one sample's files (called from worker threads; returns the paths
    written), :meth:`finish` the files that cover the whole export (after every sample)."""

    name: str

    def check(self, key: str, object_id: str | None, split: str) -> None: ...

    def write(self, sample: Sample, split: str, out: Path) -> list[Path]: ...

    def finish(self, out: Path, store: Any) -> list[Path]: ...


def float_text(v: float) -> str:
    """The shortest decimal that reads back as the same float32 (``515.977``, ``18``)."""
    return np.format_float_positional(np.float32(v), unique=True, trim="-")


def select_keys(store: Any, opts: ExportOptions) -> list[tuple[str, str | None, str]]:
    """``(key, object_id, split)`` of the samples to export, in store order (``--keys`` order
    does not matter); ExportError naming the key file's line for a key the store lacks."""
    wanted: set[str] | None = None
    if opts.keys_file is not None:
        wanted = set()
        from gkdata.inputs import TEXT_CAPS, InputError, read_text

        try:
            text = read_text(opts.keys_file, TEXT_CAPS["keys"], what="key file")
        except InputError as exc:
            # over the cap, a device, not text: a usage error (exit 2); the OS refusing: io
            raise ExportError(f"--keys {exc}", io=exc.kind == "unreadable") from None
        for i, raw in enumerate(text.splitlines()):
            key = raw.split("#", 1)[0].strip()
            if not key:
                continue
            if key not in store:
                raise ExportError(f"{opts.keys_file}, line {i + 1}: no sample {key!r} in {store.path}")
            wanted.add(key)
    chosen = []
    for key in store.keys:
        if wanted is not None and key not in wanted:
            continue
        obj = store.object_id(key)
        split = split_of(key, obj)
        if opts.split is None or split == opts.split:
            chosen.append((key, obj, split))
    if not chosen:
        raise ExportError(
            f"{store.path}: no sample to export"
            + (f" in split {opts.split!r}" if opts.split else "")
            + (f" among the keys of {opts.keys_file}" if opts.keys_file else "")
        )
    return chosen


def check_options(opts: ExportOptions) -> Path:
    if opts.fmt not in FORMATS:
        raise ExportError(f"unknown export format {opts.fmt!r}; expected one of {', '.join(FORMATS)}")
    if opts.split is not None and opts.split not in SPLITS:
        raise ExportError(f"unknown split {opts.split!r}; expected one of {', '.join(SPLITS)}")
    if opts.size is not None and not 16 <= opts.size <= 8192:
        raise ExportError(f"--size must be within 16..8192 pixels, got {opts.size}")
    if not 1 <= opts.workers <= 16:
        raise ExportError(f"--workers must be within 1..16, got {opts.workers}")
    out = Path(opts.out)
    if not out.parent.is_dir():
        raise ExportError(f"-o {out}: folder {out.parent} does not exist", io=True)
    if os.path.lexists(out):
        if out.is_symlink():
            raise ExportError(
                f"-o {out}: is a symbolic link (to {os.readlink(out)}); give the folder itself", io=True
            )
        if not out.is_dir():
            raise ExportError(f"-o {out}: exists and is not a folder", io=True)
        if not opts.overwrite:
            raise ExportError(
                f"-o {out}: already exists (use --overwrite to replace an earlier export)", io=True
            )
        check_earlier_export(out)
    store_path = os.path.realpath(opts.store)
    if store_path.startswith(os.path.realpath(out).rstrip(os.sep) + os.sep):
        raise ExportError(f"-o {out}: holds the store {opts.store}; it would be replaced")
    return out


def _foreign(out: Path, listed: set[str]) -> str | None:
    """The first path under ``out`` (walked in sorted order, links never followed) that is not a
    regular file the report lists nor a folder holding one; None when there is none."""
    folders = {""}
    for rel in listed:
        parts = rel.split("/")
        folders.update("/".join(parts[:i]) for i in range(1, len(parts)))

    def unlistable(exc: OSError) -> None:
        raise exc  # a folder that cannot be listed cannot be proven to hold only the export

    for root, dirs, names in os.walk(out, onerror=unlistable, followlinks=False):
        dirs.sort()
        base = Path(root).relative_to(out).as_posix()
        base = "" if base == "." else base
        for name in sorted(names + dirs):
            rel = f"{base}/{name}" if base else name
            st = os.lstat(Path(root) / name)
            if stat.S_ISDIR(st.st_mode):
                if rel not in folders:
                    return rel + "/"
            elif not stat.S_ISREG(st.st_mode) or (rel not in listed and rel != REPORT_FILE):
                return rel
    return None


def check_earlier_export(out: Path) -> None:
    """Refuse (ExportError, ``io``) to replace ``out`` unless it is provably an earlier export:
    its ``gkdata-export.json`` is a regular file that parses and validates against
    ``schemas/export-report.schema.json``, and every file under ``out`` is one the report lists
    (``written``) and every folder holds one. The message names the first foreign path; nothing
    the export did not write is ever deleted."""
    from gkdata.inputs import TEXT_CAPS, InputError, read_json
    from gkdata.schemas import load_schema, validate

    report_path = out / REPORT_FILE
    lead = f"-o {out}: --overwrite replaces only an earlier export, and"
    if not os.path.lexists(report_path) or os.path.islink(report_path):
        raise ExportError(
            f"{lead} this folder has no report {REPORT_FILE} of its own; it is left as it is", io=True
        )
    try:
        doc = read_json(report_path, TEXT_CAPS["json"], what="export report")
    except InputError as exc:
        raise ExportError(f"{lead} {exc}; the folder is left as it is", io=True) from None
    errors = validate(doc, load_schema("export-report"))
    if errors:
        raise ExportError(
            f"{lead} {report_path} is not a gkdata export report ({errors[0]}"
            + (f"; {len(errors) - 1} more" if len(errors) > 1 else "")
            + "); the folder is left as it is",
            io=True,
        )
    if not isinstance(doc["written"], list):
        raise ExportError(
            f"{lead} {report_path} counts its files instead of listing them (what `gkdata export --json` "
            "prints, not the report an export writes); the folder is left as it is",
            io=True,
        )
    try:
        foreign = _foreign(out, set(doc["written"]))
    except OSError as exc:
        raise ExportError(
            f"{lead} it cannot be listed ({exc.strerror or exc}); it is left as it is", io=True
        ) from None
    if foreign is not None:
        raise ExportError(
            f"{lead} {os.path.join(out, foreign)} was not written by it (its report lists every file it "
            "wrote); nothing was removed: move it out, or choose another -o",
            io=True,
        )


def _host() -> str:
    return re.sub(r"[^0-9A-Za-z_.]", "_", socket.gethostname()) or "host"


#: the empty file an export puts in its stage first (and removes just before publishing it): a
#: folder named like a stage is removed by a later export only when this proves it is one
STAGE_MARK = ".gkdata-export-stage"


def new_stage(out: Path) -> Path:
    """The hidden sibling an export of ``out`` is written into: ``.OUT.partial-HOST-PID-XXXXXXXX``
    (host and process id, so that a later run can tell a killed export's stage from a live one),
    made here (exclusively, with :data:`STAGE_MARK` in it)."""
    from gkdata.inputs import open_companion

    stage = out.parent / f".{out.name}.partial-{_host()}-{os.getpid()}-{secrets.token_hex(4)}"
    stage.mkdir()
    os.close(open_companion(stage / STAGE_MARK, os.O_WRONLY | os.O_CREAT | os.O_EXCL))
    return stage


def _marked_stage(path: Path) -> bool:
    """Whether ``path`` is a real folder holding our empty :data:`STAGE_MARK` (a regular file)."""
    try:
        if not stat.S_ISDIR(os.lstat(path).st_mode):
            return False
        st = os.lstat(path / STAGE_MARK)
    except OSError:
        return False
    return stat.S_ISREG(st.st_mode) and st.st_size == 0


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: another user's process is alive
        return True
    return True


def clear_stale_stages(out: Path) -> list[str]:
    """Remove what a killed export of ``out`` left beside it, and say so (one line each).

    A stage ``.OUT.partial-HOST-PID-XXXXXXXX`` whose process no longer runs on this host is
    removed when it proves to be a stage (a real folder holding :data:`STAGE_MARK`; a folder of a
    user's, or an older gkdata's stage without a host, is left with a line saying so); so is an
    earlier export moved aside for replacement (``.OUT.old-PID-XXXXXXXX``) by a process that died,
    when it still proves to be an export (:func:`check_earlier_export`). A live process's stage,
    another host's, or anything else is left alone. Returns the lines to show."""
    pattern = re.compile(
        rf"^\.{re.escape(out.name)}\.(?P<what>partial|old)-(?:(?P<host>.+)-)?(?P<pid>\d+)-[0-9a-f]{{8}}$"
    )
    lines = []
    try:
        names = sorted(os.listdir(out.parent))
    except OSError:
        return lines
    for name in names:
        m = pattern.match(name)
        path = out.parent / name
        if m is None or not path.is_dir() or path.is_symlink():
            continue
        pid, host = int(m.group("pid")), m.group("host")
        if (host is not None and host != _host()) or _alive(pid):
            continue
        if m.group("what") == "old":
            try:
                check_earlier_export(path)
            except ExportError:
                lines.append(
                    f"left {path} as it is: an earlier export set aside by process {pid}, which died; "
                    "it holds files the export did not write"
                )
                continue
            what = "the earlier export a killed export (process {pid}) had set aside"
        else:
            if host is None or not _marked_stage(path):
                lines.append(
                    f"left {path} as it is: named like a killed export's stage but not provably one "
                    f"(no {STAGE_MARK} in it)"
                )
                continue
            what = "the unfinished folder of a killed export (process {pid})"
        shutil.rmtree(path, ignore_errors=True)
        if os.path.lexists(path):
            lines.append(f"could not remove {path}: {what.format(pid=pid)} (remove it yourself)")
        else:
            lines.append(f"removed {path}: {what.format(pid=pid)}")
    return lines


def _samples(store: Any, chosen: list[tuple[str, str | None, str]], size: int | None) -> Iterator[Sample]:
    for key, _, _ in chosen:
        sample = store[key]
        if size is not None:
            from gkdata.curation.resize import resize_sample

            sample, _ = resize_sample(sample, size)
        yield sample


def write_all(
    writer: FormatWriter,
    store: Any,
    chosen: list[tuple[str, str | None, str]],
    stage: Path,
    opts: ExportOptions,
    progress: Callable[[str, int, int], None] | None,
) -> list[Path]:
    """Every chosen sample through ``writer``: this thread reads and decodes the next samples
    (h5py) while ``opts.workers`` threads encode and write (OpenCV and zlib release the GIL)."""
    files: list[Path] = []
    pending: list[Future[list[Path]]] = []
    total = len(chosen)
    with ThreadPoolExecutor(max_workers=opts.workers, thread_name_prefix="gkdata-export") as pool:
        try:
            for i, sample in enumerate(_samples(store, chosen, opts.size)):
                while len(pending) >= 2 * opts.workers:
                    files += pending.pop(0).result()
                pending.append(pool.submit(_write_synced, writer, sample, chosen[i][2], stage))
                if progress:
                    progress("export", i + 1 - len(pending), total)
            for f in pending:
                files += f.result()
        except BaseException:
            for f in pending:
                f.cancel()
            raise
    if progress:
        progress("export", total, total)
    return files


def _write_synced(writer: FormatWriter, sample: Sample, split: str, stage: Path) -> list[Path]:
    """``writer.write`` then an fsync of every file it wrote (a crash after the rename never
    leaves an exported file short)."""
    from gkdata.store.shard import fsync_path

    paths = writer.write(sample, split, stage)
    for p in paths:
        fsync_path(p)
    return paths


def publish(stage: Path, out: Path, *, overwrite: bool = False) -> None:
    """``stage`` becomes ``out`` in one rename, after an fsync of its folders. An earlier export
    there (``overwrite``; else ExportError) is moved aside first, checked again once moved
    (:func:`check_earlier_export`: a file added to it meanwhile puts it back and raises) and
    removed after."""
    from gkdata.store.shard import fsync_path

    for folder in [stage, *(p for p in stage.rglob("*") if p.is_dir())]:
        fsync_path(folder)
    old = None
    if os.path.lexists(out) and not overwrite:  # appeared while this export ran (another export?)
        raise ExportError(f"-o {out}: appeared while the export ran; it is left as it is", io=True)
    if os.path.lexists(out):
        old = out.parent / f".{out.name}.old-{_host()}-{os.getpid()}-{secrets.token_hex(4)}"
        os.rename(out, old)
        try:
            check_earlier_export(old)
        except ExportError:
            os.rename(old, out)
            check_earlier_export(out)  # names the path under out
            raise
    os.rename(stage, out)
    fsync_path(out.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def make_report(
    opts: ExportOptions,
    store: Any,
    chosen: list[tuple[str, str | None, str]],
    stage: Path,
    files: list[Path],
    writer: FormatWriter,
    seconds: float,
) -> dict[str, Any]:
    splits = {s: 0 for s in SPLITS}
    for _, _, split in chosen:
        splits[split] += 1
    stats = getattr(writer, "stats", {})
    return {
        "format": "gkdata-export-report",
        "format_version": REPORT_VERSION,
        "export_format": opts.fmt,
        "store": str(Path(opts.store).resolve()),
        "source": store.source,
        "output": str(Path(opts.out).resolve()),
        "samples": len(chosen),
        "objects": len({obj for _, obj, _ in chosen if obj is not None}),
        "splits": splits,
        "split": opts.split,
        "keys_file": opts.keys_file,
        "size": opts.size,
        "grasps": int(stats.get("grasps", 0)),
        "neg_grasps": int(stats.get("neg_grasps", 0)),
        "files": len(files) + 1,
        "written": sorted(p.relative_to(stage).as_posix() for p in files),
        "bytes": sum(p.stat().st_size for p in files),
        "seconds": round(seconds, 3),
        "images_per_second": round(len(chosen) / seconds, 2) if seconds > 0 else 0.0,
        "notes": list(stats.get("notes", [])),
        "finished": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def printed_report(report: dict[str, Any]) -> dict[str, Any]:
    """The report as ``gkdata export --json`` prints it: ``written`` (every file, ~16 MB of names
    for the full Jacquard) replaced by its length; everything else as is. Both validate against
    ``schemas/export-report.schema.json``; the full list stays in ``DIR/gkdata-export.json``."""
    return {**report, "written": len(report["written"])}


_SAFE_NAME = re.compile(r"^[0-9A-Za-z][0-9A-Za-z_.-]*$")


def safe_name(value: str, what: str, key: str) -> str:
    """``value`` when it is a plain file name part (letters, digits, ``_ . -``), else ExportError."""
    if not _SAFE_NAME.match(value) or ".." in value:
        raise ExportError(
            f"sample {key!r}: {what} {value!r} cannot name a file (letters, digits, _ . - only)"
        )
    return value
