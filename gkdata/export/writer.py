"""What every export format shares: the options, the choice of samples (``--keys``, ``--split``),
the folder written into a hidden sibling and renamed when complete, the read-ahead loop with its
progress callback, and the report (``schemas/export-report.schema.json``). The formats import
this module; :mod:`gkdata.export.exporter` joins them."""

from __future__ import annotations

import os
import re
import secrets
import shutil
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
    "check_options",
    "float_text",
    "make_report",
    "publish",
    "safe_name",
    "select_keys",
    "write_all",
]

FORMATS = ("jacquard", "cornell", "gknet-coco")
REPORT_VERSION = "1.0"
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
        fmt: ``jacquard``, ``cornell`` or ``gknet-coco``.
        keys_file: a text file of sample keys to export (one per line; blank lines and ``#``
            comments ignored), or None for every sample.
        split: only the samples of this object-wise split (``train``, ``val``, ``test``; by
            :func:`gkdata.splits.split_of`, as gknet trains), or None for all.
        size: letterbox every sample to ``size x size`` on the way out (images, depths, mask and
            grasps through one affine, as ``build-ajd --size`` does), or None to keep the store's.
        overwrite: replace ``out`` when it holds an earlier export (its ``gkdata-export.json``).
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
        try:
            text = Path(opts.keys_file).read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ExportError(f"--keys {opts.keys_file}: cannot be read ({exc})", io=True) from None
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
        if not out.is_dir() or out.is_symlink():
            raise ExportError(f"-o {out}: exists and is not a folder", io=True)
        if not opts.overwrite:
            raise ExportError(
                f"-o {out}: already exists (use --overwrite to replace an earlier export)", io=True
            )
        if not (out / REPORT_FILE).is_file():
            raise ExportError(
                f"-o {out}: --overwrite replaces only an earlier export (a folder with {REPORT_FILE}); "
                "this folder has none and is left as it is",
                io=True,
            )
    store_path = os.path.realpath(opts.store)
    if store_path.startswith(os.path.realpath(out).rstrip(os.sep) + os.sep):
        raise ExportError(f"-o {out}: holds the store {opts.store}; it would be replaced")
    return out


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


def publish(stage: Path, out: Path) -> None:
    """``stage`` becomes ``out`` in one rename, after an fsync of its folders (an earlier export
    there is moved aside first and removed after)."""
    from gkdata.store.shard import fsync_path

    for folder in [stage, *(p for p in stage.rglob("*") if p.is_dir())]:
        fsync_path(folder)
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}-{secrets.token_hex(4)}"
        os.rename(out, old)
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
        "bytes": sum(p.stat().st_size for p in files),
        "seconds": round(seconds, 3),
        "images_per_second": round(len(chosen) / seconds, 2) if seconds > 0 else 0.0,
        "notes": list(stats.get("notes", [])),
        "finished": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


_SAFE_NAME = re.compile(r"^[0-9A-Za-z][0-9A-Za-z_.-]*$")


def safe_name(value: str, what: str, key: str) -> str:
    """``value`` when it is a plain file name part (letters, digits, ``_ . -``), else ExportError."""
    if not _SAFE_NAME.match(value) or ".." in value:
        raise ExportError(
            f"sample {key!r}: {what} {value!r} cannot name a file (letters, digits, _ . - only)"
        )
    return value
