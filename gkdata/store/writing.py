"""Writing store files: a prepared record (:mod:`gkdata.store.shard`) as a sample group, the
assembly of committed shards into a new store (:class:`ShardAssembler`, :func:`merge_shards`),
derived stores built sample by sample (:class:`StoreBuilder`) and ``/derived/<name>`` groups
(:func:`write_derived`). Every file is written to a temporary sibling, fsync'd and renamed
(gkdata.outputs): a store is never half-written."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from gkdata.outputs import OutputConflictError, atomic_path
from gkdata.sample import Problem, Sample
from gkdata.store import shard
from gkdata.store.codecs import filter_kwargs
from gkdata.store.format import FORMAT, FORMAT_VERSION, StoreError

if TYPE_CHECKING:
    from gkdata.store.reading import Store

_STR = h5py.string_dtype("utf-8")


def _put_array(group: h5py.Group, a: shard.Array, codec: str) -> None:
    """Store one prepared array (:func:`gkdata.shard.prepare_array`) as dataset ``a.name``."""
    if a.kind == "png":
        ds = group.create_dataset(a.name, data=np.frombuffer(a.data, np.uint8))
        ds.attrs["encoding"] = "png"
        ds.attrs["shape"] = np.asarray(a.shape, np.int64)
    elif a.kind == "chunk":
        # the standard shuffle + deflate pipeline, one chunk, compressed beforehand (fast, with
        # ISA-L, and outside h5py's lock); any HDF5 reader decodes it with its built-in filters
        ds = group.create_dataset(
            a.name,
            shape=a.shape,
            dtype=np.dtype(a.dtype),
            chunks=a.shape,
            compression="gzip",
            compression_opts=a.level,
            shuffle=a.shuffle,
        )
        ds.id.write_direct_chunk((0,) * len(a.shape), a.data, 0)
    elif a.kind == "filtered":
        ds = group.create_dataset(
            a.name,
            shape=a.shape,
            dtype=np.dtype(a.dtype),
            chunks=a.shape,
            **filter_kwargs(codec, np.dtype(a.dtype)),
        )
        ds.id.write_direct_chunk((0,) * len(a.shape), a.data, a.mask)
    elif a.kind == "raw":
        arr = a.array()
        group.create_dataset(a.name, data=arr, chunks=arr.shape, **filter_kwargs(codec, arr.dtype))
    elif a.kind == "plain":
        group.create_dataset(a.name, data=a.array())
    else:
        raise StoreError(f"unknown array kind {a.kind!r} of {a.name!r}")


def _write_array(group: h5py.Group, name: str, arr: np.ndarray, codec: str) -> None:
    _put_array(group, shard.prepare_array(name, arr, codec), codec)


def _put_record(samples: h5py.Group, rec: shard.Record, codec: str) -> h5py.Group:
    """Create ``samples/<key>`` from a prepared record (:func:`gkdata.shard.prepare_sample`)."""
    group = samples.create_group(rec.key)
    for k, v in rec.attrs.items():
        group.attrs[k] = v
    for a in rec.arrays:
        _put_array(group, a, codec)
    return group


_fsync_path = shard.fsync_path

#: ``<path>.tmp`` written, fsync'd and renamed over ``path``; a symlinked ``path`` updates its target and a
#: replaced file keeps its mode and owner (gkdata.outputs); ``path`` is never half-written.
_atomic_file = atomic_path


def _new_store_file(path: Path, *, source: str, codec: str, creator: str) -> tuple[Any, Any]:
    """A new store file at ``path``: (the open h5py file with the root attributes set, its /samples
    group); ``created`` is stamped when the store is finished."""
    h = h5py.File(path, "w")
    a = h.attrs
    a["format"], a["format_version"], a["source"], a["codec"], a["creator"] = (
        FORMAT,
        FORMAT_VERSION,
        source,
        codec,
        creator,
    )
    a["created"] = ""
    return h, h.create_group("samples")


class ShardAssembler:
    """Assembles committed shards (:mod:`gkdata.shard`) into a new store file, shard by shard, in
    the order they are given (chunks stored as the shards hold them, no recompression). It writes ``tmp`` and never renames
    it: :meth:`finish` closes and fsyncs it, the caller moves it into place. ``gkdata ingest`` runs
    one in a second process while the shards are still being written (see gkdata.ingest)."""

    def __init__(self, tmp: str | os.PathLike[str], *, source: str, codec: str, creator: str = "gkdata"):
        self.tmp = Path(tmp)
        self.keys: list[str] = []
        self._h, self._samples = _new_store_file(self.tmp, source=source, codec=codec, creator=creator)
        self._codec = codec
        try:
            self._fd: int | None = int(self._h.id.get_vfd_handle()) if hasattr(os, "fdatasync") else None
        except (TypeError, ValueError, RuntimeError):
            self._fd = None

    def add_shard(self, path: str | os.PathLike[str], on_sample: Any = None) -> int:
        """Store the ok samples of one committed shard (:mod:`gkdata.shard`); returns how many."""
        ok = [r["key"] for r in shard.read_shard_results(path) if r["status"] == "ok"]
        n = 0
        for rec in shard.read_shard(path):
            if n >= len(ok) or rec.key != ok[n]:
                raise StoreError(
                    f"{path}: shard holds sample {rec.key!r} where its results list "
                    f"{ok[n] if n < len(ok) else 'no more samples'!r}"
                )
            self.add_record(rec)
            n += 1
            if on_sample is not None:
                on_sample()
        if n != len(ok):
            raise StoreError(f"{path}: shard holds {n} samples, its results list {len(ok)}")
        return n

    def start_writeback(self) -> None:
        """Ask the OS to write what is stored so far to disk (``fdatasync``; may run in another
        thread while samples are added): the final fsync in :meth:`finish` then has less left."""
        if self._fd is not None:
            os.fdatasync(self._fd)

    def add_record(self, rec: shard.Record) -> None:
        """Store one prepared sample (:func:`gkdata.shard.prepare_sample`) after those added so far."""
        _put_record(self._samples, rec, self._codec)
        self.keys.append(rec.key)

    def finish(
        self,
        *,
        report: dict[str, Any],
        problems: Sequence[Problem],
        backgrounds: Sequence[tuple[str, np.ndarray]] = (),
    ) -> None:
        """Write the index, backgrounds and ingest report; close and fsync ``tmp``."""
        h = self._h
        h.attrs["created"] = report.get("finished", "")
        h.create_group("index").create_dataset("keys", data=np.asarray(self.keys, dtype=object), dtype=_STR)
        if backgrounds:
            bg = h.create_group("backgrounds")
            for name, img in backgrounds:
                _write_array(bg.create_group(name), "rgb", img, self._codec)
        ing = h.create_group("ingest")
        ing.attrs["report"] = json.dumps(report)
        ing.create_dataset(
            "problems", data=np.asarray([json.dumps(p.to_dict()) for p in problems], dtype=object), dtype=_STR
        )
        h.close()
        _fsync_path(self.tmp)

    def abort(self) -> None:
        """Close and remove ``tmp``."""
        try:
            if self._h.id.valid:
                self._h.close()
        finally:
            self.tmp.unlink(missing_ok=True)


def merge_shards(
    shards: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    source: str,
    codec: str,
    report: dict[str, Any],
    problems: Sequence[Problem],
    backgrounds: Sequence[tuple[str, np.ndarray]] = (),
    creator: str = "gkdata",
    on_sample: Any = None,
) -> None:
    """Assemble committed shards into the store at ``out``, atomically (:class:`ShardAssembler`
    writing ``<out>.tmp``, then fsync and rename), so ``out`` never holds a half-written store.
    Chunks are stored as the shards hold them (no recompression), in shard order."""
    with _atomic_file(Path(out)) as tmp:
        asm = ShardAssembler(tmp, source=source, codec=codec, creator=creator)
        try:
            for one in shards:
                asm.add_shard(one, on_sample)
            asm.finish(report=report, problems=problems, backgrounds=backgrounds)
        except BaseException:
            asm.abort()
            raise


def write_derived(
    path: str | os.PathLike[str],
    name: str,
    arrays: dict[str, np.ndarray],
    attrs: dict[str, Any],
) -> None:
    """Store derived data (rendered targets, curation ratios...) as ``/derived/<name>``, replacing
    an older one, without ever leaving a half-written store: the store is rewritten to
    ``<path>.tmp`` (sample chunks copied as they are, no recompression), the derived group added,
    fsync'd and renamed over ``path``. ``attrs`` values are stored as JSON strings; ``arrays`` as
    datasets (gzip level 1 when larger than 4 KiB). Costs one sequential copy of the file."""
    write_derived_groups(path, {name: (arrays, attrs)})


def write_derived_groups(
    path: str | os.PathLike[str], groups: dict[str, tuple[dict[str, np.ndarray], dict[str, Any]]]
) -> None:
    """:func:`write_derived` for several groups at once, ``{name: (arrays, attrs)}``, in one
    rewrite of the store (``gkdata check-grasps`` stores one group per rule)."""
    path = Path(path)
    name = ", ".join(groups)
    try:
        _rewrite_with_derived(path, groups)
    except StoreError:
        raise
    except OutputConflictError as exc:  # a store with several hard links: a rewrite would detach them
        raise StoreError(str(exc)) from None
    except Exception as exc:
        if isinstance(exc, OSError) and exc.errno is not None:
            raise  # the disk (ENOSPC, EACCES...): the caller reports it; the store is as it was
        raise StoreError(
            f"{path}: cannot be rewritten with /derived/{name} ({type(exc).__name__}: {exc}); "
            "the file is damaged and was left as it was"
        ) from None


def _rewrite_with_derived(
    path: Path, groups: dict[str, tuple[dict[str, np.ndarray], dict[str, Any]]]
) -> None:
    with _atomic_file(path) as tmp:
        with h5py.File(path, "r") as src, h5py.File(tmp, "w") as dst:
            for k, v in src.attrs.items():
                dst.attrs[k] = v
            for top in src:
                if top == "derived":
                    continue
                src.copy(src[top], dst, name=top)
            der = dst.create_group("derived")
            if "derived" in src:
                for other in src["derived"]:
                    if other not in groups:
                        src.copy(src["derived"][other], der, name=other)
            for name, (arrays, attrs) in groups.items():
                _derived_group(dst, name, arrays, attrs)


class StoreBuilder:
    """Build a new store file sample by sample, atomically (``<out>.tmp``, fsync, rename at
    :meth:`close`; nothing at ``out`` on failure). For derived stores (the AJD, say)::

        with StoreBuilder(out, source="ajd", codec="gzip") as b:
            b.copy_sample(old_store, key)                 # chunks copied as they are, no recompression
            b.add_sample(sample, extra={"ratio": 0.91})   # extra: JSON attribute ``extra`` of the sample
            b.set_derived("curation", arrays, attrs)
            b.set_report(report)

    Samples are written in the order they are added; keys must be unique.
    """

    def __init__(
        self, out: str | os.PathLike[str], *, source: str, codec: str = "gzip", creator: str = "gkdata"
    ):
        self.out = Path(out)
        filter_kwargs(codec, np.dtype(np.uint8))
        self.codec = codec
        self._ctx = _atomic_file(self.out)
        self._tmp = self._ctx.__enter__()
        self._h, self._samples = _new_store_file(self._tmp, source=source, codec=codec, creator=creator)
        self._keys: list[str] = []
        self._report: dict[str, Any] = {}
        self._problems: list[Problem] = []

    def _check_key(self, key: str) -> None:
        if key in self._samples:
            raise StoreError(f"{self.out}: sample {key!r} added twice")

    def add_sample(self, sample: Sample, *, extra: dict[str, Any] | None = None) -> None:
        self._check_key(sample.key)
        g = _put_record(self._samples, shard.prepare_sample(sample, self.codec), self.codec)
        if extra is not None:
            g.attrs["extra"] = json.dumps(extra)
        self._keys.append(sample.key)

    def copy_sample(self, store: Store, key: str, *, extra: dict[str, Any] | None = None) -> None:
        """Copy a sample of another store as it is stored (its codec is kept)."""
        self._check_key(key)
        self._h.copy(store.h5["samples"][key], self._samples, name=key)
        if extra is not None:
            self._samples[key].attrs["extra"] = json.dumps(extra)
        self._keys.append(key)

    def set_derived(self, name: str, arrays: dict[str, np.ndarray], attrs: dict[str, Any]) -> None:
        _derived_group(self._h, name, arrays, attrs)

    def set_report(self, report: dict[str, Any], problems: Sequence[Problem] = ()) -> None:
        self._report = report
        self._problems = list(problems)

    def close(self) -> None:
        h = self._h
        h.attrs["created"] = self._report.get("finished", "")
        h.create_group("index").create_dataset("keys", data=np.asarray(self._keys, dtype=object), dtype=_STR)
        ing = h.create_group("ingest")
        ing.attrs["report"] = json.dumps(self._report)
        ing.create_dataset(
            "problems",
            data=np.asarray([json.dumps(p.to_dict()) for p in self._problems], dtype=object),
            dtype=_STR,
        )
        h.close()
        self._ctx.__exit__(None, None, None)

    def abort(self, exc: BaseException) -> None:
        try:
            self._h.close()
        finally:
            try:
                self._ctx.__exit__(type(exc), exc, exc.__traceback__)
            except BaseException:
                pass

    def __enter__(self) -> StoreBuilder:
        return self

    def __exit__(self, typ: Any, exc: BaseException | None, tb: Any) -> None:
        if exc is None:
            self.close()
        else:
            self.abort(exc)


def _derived_group(h: h5py.File, name: str, arrays: dict[str, np.ndarray], attrs: dict[str, Any]) -> None:
    der = h.require_group("derived")
    if name in der:
        del der[name]
    g = der.create_group(name)
    for k, v in attrs.items():
        g.attrs[k] = json.dumps(v)
    for k, arr in arrays.items():
        arr = np.asarray(arr)
        if arr.dtype.kind in "OU":
            g.create_dataset(k, data=np.asarray(arr, dtype=object), dtype=_STR)
        elif arr.nbytes > 4096:
            g.create_dataset(
                k, data=arr, compression="gzip", compression_opts=1, shuffle=arr.dtype.itemsize > 1
            )
        else:
            g.create_dataset(k, data=arr)
