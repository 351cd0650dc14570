"""The HDF5 store: one file per dataset, readable with plain h5py + numpy.

The only module of gkdata that imports h5py. Layout (``schemas/store.schema.json`` is the
normative description, checked by :func:`validate_store`)::

    /                       attrs: format="gkdata-store", format_version, source, created, creator, codec
    /index/keys             (N,) utf-8 strings: sample keys in store order
    /samples/<key>/         attrs: key, source, object_id?, background?, files (JSON), problems (JSON)
        rgb                 (H, W, 3) uint8, RGB order             one chunk per image
        depth               (H, W) float32 metres, NaN invalid      (Jacquard: the perfect depth)
        stereo_depth        (H, W) float32 metres, NaN invalid      (Jacquard only)
        mask                (H, W) uint8, 1 = object                (Jacquard only)
        grasps              (N, 5) float32 (cx, cy, w, h, theta)    CONVENTIONS.md
        neg_grasps          (M, 5) float32                          (Cornell only)
    /backgrounds/<name>/rgb (H, W, 3) uint8                         (Cornell, when present)
    /ingest                 attrs: report (JSON); dataset problems (K,) JSON strings
    /derived/<name>/        derived data with the parameters that made it (attrs, JSON), e.g.
                            /derived/targets (gkdata render-gt)

Images are stored one chunk per image so a random sample costs one read per array. Codecs (see
BENCHMARKS.md for the measurements behind the default): ``gzip`` (deflate level 1, byte shuffle on
float arrays; no plugin needed, the default), ``gzip-4``, ``gzip-9``, ``png`` (RGB and mask kept as
PNG-encoded bytes, depth as ``gzip``; needs OpenCV to decode), ``lz4`` and ``zstd`` (need the
``hdf5plugin`` package to write and to read: ``pip install .[codecs]``).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import h5py
import numpy as np

from gkdata import deflate, shard
from gkdata.outputs import OutputConflictError, atomic_path
from gkdata.sample import Problem, Sample, SourceFile

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "CODECS",
    "Store",
    "StoreError",
    "open_store",
    "merge_shards",
    "ShardAssembler",
    "describe_store",
    "validate_store",
    "write_derived",
    "read_derived",
    "StoreBuilder",
]

FORMAT = "gkdata-store"
FORMAT_VERSION = "1.0"
CODECS = ("gzip", "gzip-4", "gzip-9", "png", "lz4", "zstd")
PLUGIN_CODECS = ("lz4", "zstd")  #: codecs whose HDF5 filter comes from hdf5plugin (to write and to read)
IMAGE_ARRAYS, GRASP_ARRAYS = shard.IMAGE_ARRAYS, shard.GRASP_ARRAYS
ARRAYS = IMAGE_ARRAYS + GRASP_ARRAYS  #: every array a sample may hold (Store.read)
_STR = h5py.string_dtype("utf-8")
_FILTER_NAMES = itertools.count()


class StoreError(Exception):
    """A store file that cannot be used: missing, not a store, too new, or malformed."""


def _text(v: Any) -> str:
    """An HDF5 attribute as str (h5py gives bytes or numpy scalars for some writers)."""
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    return "" if v is None else str(v)


def _hdf5plugin(why: str) -> Any:
    """The hdf5plugin module (importing it registers the Blosc filter with HDF5), or a StoreError:
    ``why`` and how to install it."""
    try:
        import hdf5plugin
    except ImportError:
        raise StoreError(f"{why}: pip install 'gkdata-gknet[codecs]'") from None
    return hdf5plugin


def _filter_kwargs(codec: str, dtype: np.dtype) -> dict[str, Any]:
    floaty = dtype.itemsize > 1
    if codec in ("gzip", "png"):
        return {"compression": "gzip", "compression_opts": 1, "shuffle": floaty}
    if codec.startswith("gzip-"):
        return {"compression": "gzip", "compression_opts": int(codec[5:]), "shuffle": floaty}
    if codec in PLUGIN_CODECS:
        hdf5plugin = _hdf5plugin(f"codec {codec!r} needs the hdf5plugin package")
        if codec == "lz4":
            return dict(
                hdf5plugin.Blosc(
                    cname="lz4",
                    clevel=5,
                    shuffle=hdf5plugin.Blosc.SHUFFLE if floaty else hdf5plugin.Blosc.NOSHUFFLE,
                )
            )
        return dict(
            hdf5plugin.Blosc(
                cname="zstd",
                clevel=3,
                shuffle=hdf5plugin.Blosc.SHUFFLE if floaty else hdf5plugin.Blosc.NOSHUFFLE,
            )
        )
    raise StoreError(f"unknown codec {codec!r}; expected one of {', '.join(CODECS)}")


def _decode_png(buf: np.ndarray) -> np.ndarray:
    import cv2

    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img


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
            **_filter_kwargs(codec, np.dtype(a.dtype)),
        )
        ds.id.write_direct_chunk((0,) * len(a.shape), a.data, a.mask)
    elif a.kind == "raw":
        arr = a.array()
        group.create_dataset(a.name, data=arr, chunks=arr.shape, **_filter_kwargs(codec, arr.dtype))
    elif a.kind == "plain":
        group.create_dataset(a.name, data=a.array())
    else:
        raise StoreError(f"unknown array kind {a.kind!r} of {a.name!r}")


_FILTER_FILE: list[Any] = []  # [in-memory h5py.File, datasets made in it]


def _filter_chunk(arr: np.ndarray, codec: str) -> tuple[bytes, int]:
    """``arr`` as one chunk through ``codec``'s HDF5 filters (the plugin codecs): the bytes and
    filter mask that HDF5 stores, made in an in-memory file (renewed every 256 arrays)."""
    if not _FILTER_FILE or _FILTER_FILE[1] >= 256:
        if _FILTER_FILE:
            _FILTER_FILE[0].close()
        name = f"gkdata-filter-{os.getpid()}-{next(_FILTER_NAMES)}"
        _FILTER_FILE[:] = [h5py.File(name, "w", driver="core", backing_store=False), 0]
    h, n = _FILTER_FILE
    _FILTER_FILE[1] = n + 1
    ds = h.create_dataset(f"a{n}", data=arr, chunks=arr.shape, **_filter_kwargs(codec, arr.dtype))
    mask, data = ds.id.read_direct_chunk((0,) * arr.ndim)
    del h[f"a{n}"]
    return bytes(data), int(mask)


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


#: filter pipelines decoded by hand (value: byte shuffle first), see _read_id
_DEFLATE_PIPELINES = {
    (h5py.h5z.FILTER_DEFLATE,): False,
    (h5py.h5z.FILTER_SHUFFLE, h5py.h5z.FILTER_DEFLATE): True,
}


def _read_id(did: h5py.h5d.DatasetID, *, writeable: bool = True) -> np.ndarray:
    """One stored array, decoded, from its low-level id (h5py's high-level properties cost more
    than decoding a small array). Single-chunk deflate datasets, byte-shuffled or not (what this
    module writes), are inflated here, not by HDF5's filter pipeline: ISA-L, an output buffer of
    the known size, and the byte unshuffle of :func:`gkdata.deflate.unshuffle`. Everything else
    (PNG-encoded arrays, other codecs, other layouts) goes through h5py. ``writeable=False`` lets an
    unshuffled array stay a read-only view of the inflated bytes (one copy less)."""
    if h5py.h5a.exists(did, b"encoding"):
        ds = h5py.Dataset(did)
        if ds.attrs["encoding"] == "png":
            return _decode_png(ds[()])
        return ds[()]
    shape = did.shape
    dtype = did.dtype
    if shape and all(shape) and dtype.kind in "iuf" and dtype.fields is None:
        plist = did.get_create_plist()
        layout = plist.get_layout()
        if layout == h5py.h5d.CHUNKED and plist.get_chunk() == shape:
            shuffled = _DEFLATE_PIPELINES.get(
                tuple(plist.get_filter(i)[0] for i in range(plist.get_nfilters()))
            )
            if shuffled is not None:
                mask, chunk = did.read_direct_chunk((0,) * len(shape))
                if mask == 0:
                    nbytes = math.prod(shape) * dtype.itemsize
                    raw = deflate.decompress(chunk, nbytes)
                    if len(raw) != nbytes:
                        name = h5py.h5i.get_name(did).decode(errors="replace")
                        raise StoreError(f"{name}: its chunk inflates to {len(raw)} bytes, expected {nbytes}")
                    if shuffled:
                        return deflate.unshuffle(raw, dtype, shape)
                    arr = np.frombuffer(raw, dtype).reshape(shape)
                    return arr.copy() if writeable else arr
        # anything else numeric (unfiltered, other codecs' filters, other chunkings): HDF5 decodes it
        # straight into a new array, without h5py's high-level selection (``ds[()]``): a 1024 px
        # Jacquard sample stored with lz4 reads in 15.3 against 17.3 ms (paired median of 8 runs)
        arr = np.empty(shape, dtype)
        did.read(h5py.h5s.ALL, h5py.h5s.ALL, arr)
        return arr
    return h5py.Dataset(did)[()]


def _read_array(ds: h5py.Dataset, *, writeable: bool = True) -> np.ndarray:
    """One stored array, decoded (see :func:`_read_id`)."""
    return _read_id(ds.id, writeable=writeable)


class _Loc(NamedTuple):
    """Where one array's bytes lie in the file and how they are coded (see :meth:`Store.read`)."""

    offset: int
    size: int
    shape: tuple[int, ...]
    dtype: np.dtype
    coding: int  # 0: raw (contiguous, unfiltered), 1: deflate, 2: byte shuffle + deflate


def _location(did: h5py.h5d.DatasetID) -> _Loc | None:
    """The :class:`_Loc` of a dataset whose bytes can be read without HDF5 (what this module
    writes: one unfiltered contiguous block, or one deflate chunk, byte-shuffled or not, with no
    filter skipped), None for anything else (PNG-encoded arrays, other codecs, empty arrays, an
    h5py without chunk queries)."""
    try:
        return _location_of(did)
    except (AttributeError, NotImplementedError, RuntimeError):  # pragma: no cover - old h5py / HDF5
        return None


def _location_of(did: h5py.h5d.DatasetID) -> _Loc | None:
    if h5py.h5a.exists(did, b"encoding"):
        return None
    shape = did.shape
    dtype = did.dtype
    if not (shape and all(shape) and dtype.kind in "iuf" and dtype.fields is None):
        return None
    plist = did.get_create_plist()
    layout = plist.get_layout()
    if layout == h5py.h5d.CHUNKED and plist.get_chunk() == shape:
        shuffled = _DEFLATE_PIPELINES.get(tuple(plist.get_filter(i)[0] for i in range(plist.get_nfilters())))
        if shuffled is None or did.get_num_chunks() != 1:
            return None
        info = did.get_chunk_info(0)
        if info.filter_mask != 0 or info.byte_offset is None:
            return None
        return _Loc(int(info.byte_offset), int(info.size), shape, dtype, 2 if shuffled else 1)
    if layout == h5py.h5d.CONTIGUOUS and plist.get_nfilters() == 0:
        offset = did.get_offset()
        nbytes = math.prod(shape) * dtype.itemsize
        if offset is None or did.get_storage_size() != nbytes:
            return None
        return _Loc(int(offset), nbytes, shape, dtype, 0)
    return None


def _read_loc(fd: int, loc: _Loc, writeable: bool) -> np.ndarray:
    """The array at ``loc``: one ``pread`` and the decoding :func:`_read_id` would do."""
    data = os.pread(fd, loc.size, loc.offset)
    if len(data) != loc.size:
        raise StoreError(f"short read: {len(data)} of {loc.size} bytes at offset {loc.offset}")
    nbytes = math.prod(loc.shape) * loc.dtype.itemsize
    if loc.coding:
        data = deflate.decompress(data, nbytes)
        if len(data) != nbytes:
            raise StoreError(
                f"a chunk at offset {loc.offset} inflates to {len(data)} bytes, expected {nbytes}"
            )
        if loc.coding == 2:
            return deflate.unshuffle(data, loc.dtype, loc.shape)
    arr = np.frombuffer(data, loc.dtype).reshape(loc.shape)
    return arr.copy() if writeable else arr


_SLOT = {name: j for j, name in enumerate(ARRAYS)}
_UNKNOWN, _ABSENT, _VIA_HDF5 = -1, -2, -3  # table states other than a byte offset


class _Locations:
    """Where each array of each sample lies in the file, learnt on its first read, so that later
    reads skip HDF5's object lookups (~0.1 ms per array, a third of a 512 px AJD sample's read).
    One int64 (offset, size) pair per sample and array (~100 bytes per sample) and a code into a
    short list of distinct (shape, dtype, coding); an offset of -1 = not seen yet, -2 = no such
    array, -3 = read through HDF5 every time (PNG-encoded, other codecs)."""

    def __init__(self, n: int):
        self.table = np.full((n, len(ARRAYS), 2), _UNKNOWN, np.int64)
        self.kind = np.zeros((n, len(ARRAYS)), np.int32)
        self.types: list[tuple[tuple[int, ...], np.dtype, int]] = []
        self._codes: dict[tuple[tuple[int, ...], str, int], int] = {}

    def get(self, i: int, j: int) -> _Loc | int:
        offset, size = self.table[i, j].tolist()
        if offset < 0:
            return offset
        shape, dtype, coding = self.types[self.kind[i, j]]
        return _Loc(offset, size, shape, dtype, coding)

    def set(self, i: int, j: int, loc: _Loc | int) -> None:
        if isinstance(loc, int):
            self.table[i, j] = (loc, 0)
            return
        t = (loc.shape, loc.dtype.str, loc.coding)
        code = self._codes.get(t)
        if code is None:
            code = self._codes[t] = len(self.types)
            self.types.append((loc.shape, loc.dtype, loc.coding))
        self.kind[i, j] = code
        self.table[i, j] = (loc.offset, loc.size)


_fsync_path = shard.fsync_path

#: ``<path>.tmp`` written, fsync'd and renamed over ``path``; a symlinked ``path`` updates its target and a
#: replaced file keeps its mode and owner (gkdata.outputs); ``path`` is never half-written.
_atomic_file = atomic_path


class ShardAssembler:
    """Assembles committed shards (:mod:`gkdata.shard`) into a new store file, shard by shard, in
    the order they are given (chunks stored as the shards hold them, no recompression). It writes ``tmp`` and never renames
    it: :meth:`finish` closes and fsyncs it, the caller moves it into place. ``gkdata ingest`` runs
    one in a second process while the shards are still being written (see gkdata.ingest)."""

    def __init__(self, tmp: str | os.PathLike[str], *, source: str, codec: str, creator: str = "gkdata"):
        self.tmp = Path(tmp)
        self.keys: list[str] = []
        self._h = h5py.File(self.tmp, "w")
        a = self._h.attrs
        a["format"], a["format_version"], a["source"], a["codec"], a["creator"] = (
            FORMAT,
            FORMAT_VERSION,
            source,
            codec,
            creator,
        )
        a["created"] = ""
        self._samples = self._h.create_group("samples")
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
    path = Path(path)
    try:
        _rewrite_with_derived(path, name, arrays, attrs)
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
    path: Path, name: str, arrays: dict[str, np.ndarray], attrs: dict[str, Any]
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
                    if other != name:
                        src.copy(src["derived"][other], der, name=other)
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
        _filter_kwargs(codec, np.dtype(np.uint8))
        self.codec = codec
        self._ctx = _atomic_file(self.out)
        self._tmp = self._ctx.__enter__()
        self._h = h5py.File(self._tmp, "w")
        a = self._h.attrs
        a["format"], a["format_version"], a["source"], a["codec"], a["creator"] = (
            FORMAT,
            FORMAT_VERSION,
            source,
            codec,
            creator,
        )
        a["created"] = ""
        self._samples = self._h.create_group("samples")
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


def read_derived(
    path_or_store: str | os.PathLike[str] | Store, name: str
) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
    """(arrays, attrs) of ``/derived/<name>``, or None when the store has none."""
    h = path_or_store.h5 if isinstance(path_or_store, Store) else h5py.File(path_or_store, "r")
    try:
        if "derived" not in h or name not in h["derived"]:
            return None
        g = h["derived"][name]
        arrays = {k: (g[k].asstr()[()] if h5py.check_string_dtype(g[k].dtype) else g[k][()]) for k in g}
        attrs = {k: json.loads(v) for k, v in g.attrs.items()}
        return arrays, attrs
    finally:
        if not isinstance(path_or_store, Store):
            h.close()


@dataclass
class _Handle:
    pid: int
    file: h5py.File
    #: the file descriptor of h5py's (sec2) driver, for reads that bypass HDF5; None otherwise
    fd: int | None = None
    #: where the arrays read so far lie in the file, filled by Store.read
    locations: _Locations | None = None


class Store:
    """Read access to a store file. Cheap and lazy: nothing is read until used, and each process
    (a DataLoader worker, say) opens its own HDF5 handle on first access.

    ``store[i]`` or ``store["pcd0100"]`` -> :class:`~gkdata.sample.Sample` (every array
    decoded); ``store.read(key, arrays=("rgb", "depth"))`` -> only those arrays, as a dict
    (what a training feed wants: a Jacquard sample's stereo depth and mask are half of its
    decoding time); ``len(store)``; ``store.keys`` (list of str, store order); ``store.source``.

    Reads remember where each array they decoded lies in the file (per process and open handle,
    ~120 bytes per sample of the store, allocated on the first read): from the second read of an
    array on (the second epoch of a training run), it is one ``pread`` of its chunk plus the
    inflate, without HDF5's object lookups (about 0.1 ms per array). Arrays that are not plain
    single-chunk deflate or unfiltered contiguous data (PNG-encoded, other codecs) are read
    through HDF5 every time.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        if not self.path.exists():
            raise StoreError(f"{self.path}: no such store file")
        self._handle: _Handle | None = None
        self._keys: list[str] | None = None
        self._index: dict[str, int] | None = None
        self._check_header()

    def __getstate__(self) -> dict:
        return {"path": self.path, "_handle": None, "_keys": self._keys, "_index": self._index}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    @property
    def h5(self) -> h5py.File:
        """The process's own open h5py.File (reopened after a fork)."""
        if self._handle is None or self._handle.pid != os.getpid():
            try:
                f = h5py.File(self.path, "r")
            except OSError as exc:
                raise StoreError(f"{self.path}: not a readable HDF5 file ({exc})") from None
            fd = None
            if f.driver == "sec2":
                try:
                    fd = int(f.id.get_vfd_handle())
                except (
                    AttributeError,
                    TypeError,
                    ValueError,
                    RuntimeError,
                ):  # pragma: no cover - h5py without it
                    fd = None
            # here, not only at open_store: a spawned DataLoader worker gets the Store unpickled
            codec = str(f.attrs.get("codec", "gzip"))
            if codec in PLUGIN_CODECS:
                try:
                    _hdf5plugin(
                        f"{self.path}: its arrays are compressed with the {codec!r} codec, which needs "
                        "the hdf5plugin package to read"
                    )
                except StoreError:
                    f.close()
                    raise
            self._handle = _Handle(os.getpid(), f, fd)
        return self._handle.file

    def _check_header(self) -> None:
        try:
            attrs = dict(self.h5.attrs)
            has = {name: name in self.h5 for name in ("samples", "index/keys")}
        except StoreError:
            raise
        except Exception as exc:  # damaged metadata: h5py raises many types (or hands out None objects)
            raise StoreError(
                f"{self.path}: the store's root cannot be read ({type(exc).__name__}: {exc}); "
                "the file is damaged"
            ) from None
        if _text(attrs.get("format")) != FORMAT:
            raise StoreError(
                f"{self.path}: not a gkdata store (root attribute format={_text(attrs.get('format'))!r})"
            )
        version = _text(attrs.get("format_version", "0"))
        if not re.fullmatch(r"\d+\.\d+", version):
            raise StoreError(
                f"{self.path}: root attribute format_version={version!r} is not MAJOR.MINOR; the file is damaged"
            )
        major = int(version.split(".")[0])
        if major > int(FORMAT_VERSION.split(".")[0]):
            raise StoreError(
                f"{self.path}: store format {version} is newer than this gkdata reads ({FORMAT_VERSION}); upgrade gkdata"
            )
        missing = [f"/{n}" for n, ok in has.items() if not ok] + (
            ["the root attribute source"] if "source" not in attrs else []
        )
        if missing:
            raise StoreError(
                f"{self.path}: not a complete gkdata store (no {', '.join(missing)}); the file is damaged "
                "or was not finished"
            )

    def group(self, item: int | str) -> h5py.Group:
        """The HDF5 group of one sample; StoreError (naming the key) when the index lists a sample
        whose group is missing or unreadable."""
        key = self._key_of(item)
        try:
            g = self.h5["samples"][key]
            if isinstance(g, h5py.Group):
                return g
        except Exception:  # KeyError, OSError, RuntimeError...: the group is gone or damaged
            pass
        raise StoreError(
            f"{self.path}: sample {key!r} is listed in /index/keys but its group /samples/{key} is "
            "missing or unreadable; the file is damaged"
        )

    @property
    def source(self) -> str:
        return str(self.h5.attrs["source"])

    @property
    def format_version(self) -> str:
        return str(self.h5.attrs["format_version"])

    @property
    def keys(self) -> list[str]:
        if self._keys is None:
            try:
                raw = self.h5["index/keys"][()]
                keys = [k.decode() if isinstance(k, bytes) else str(k) for k in np.atleast_1d(raw)]
            except (OSError, RuntimeError, KeyError, ValueError, TypeError, UnicodeDecodeError) as exc:
                raise StoreError(
                    f"{self.path}: /index/keys cannot be read ({type(exc).__name__}: {exc}); "
                    "the file is damaged"
                ) from None
            self._keys = keys
            self._index = {k: i for i, k in enumerate(self._keys)}
        return self._keys

    def __len__(self) -> int:
        return len(self.keys)

    def __contains__(self, key: object) -> bool:
        _ = self.keys  # reads the index on first use
        assert self._index is not None
        return key in self._index

    def __iter__(self) -> Iterator[Sample]:
        for k in self.keys:
            yield self[k]

    def _key_of(self, item: int | str) -> str:
        if isinstance(item, (int, np.integer)):
            n = len(self)
            i = int(item)
            if not -n <= i < n:
                raise IndexError(f"sample index {i} out of range for a store of {n} samples")
            return self.keys[i]
        if item not in self:
            raise KeyError(f"{item!r}: no such sample in {self.path}")
        return str(item)

    def __getitem__(self, item: int | str) -> Sample:
        key = self._key_of(item)
        g = self.group(key)
        arrays = self.read(key, ARRAYS)
        try:
            a = g.attrs
            return Sample(
                key=key,
                source=str(a["source"]),
                object_id=str(a["object_id"]) if "object_id" in a else None,
                background=str(a["background"]) if "background" in a else None,
                files=[SourceFile(**f) for f in json.loads(a["files"])],
                problems=[Problem.from_dict(p) for p in json.loads(a["problems"])],
                **arrays,
            )
        except Exception as exc:  # KeyError, JSON errors, h5py's OSError / RuntimeError on damaged metadata
            raise StoreError(
                f"{self.path}: sample {key!r}: its attributes cannot be read "
                f"({type(exc).__name__}: {exc}); the file is damaged"
            ) from None

    def read(
        self,
        item: int | str,
        arrays: str | Sequence[str] = ("rgb", "depth", "grasps"),
        *,
        writeable: bool = True,
    ) -> dict[str, np.ndarray | None]:
        """Some arrays of one sample, decoding only those: ``{name: array}`` in the order of
        ``arrays``, None for an array the sample does not have (as the :class:`Sample` field
        would be). Each array is exactly what ``store[item].<name>`` holds. Repeated reads of an
        array bypass HDF5 (see the class docstring).

        Args:
            item: sample key or index.
            arrays: names among ``rgb``, ``depth``, ``stereo_depth``, ``mask``, ``grasps``,
                ``neg_grasps`` (or one name).
            writeable: False allows read-only arrays where that saves a copy (``rgb`` and
                ``mask``, which are stored without byte shuffle, stay views of the inflated
                bytes); True (default) always gives writable arrays.

        Raises:
            KeyError / IndexError: no such sample; ValueError: an unknown array name.
        """
        names = (arrays,) if isinstance(arrays, str) else tuple(arrays)
        unknown = [n for n in names if n not in ARRAYS]
        if unknown:
            raise ValueError(f"unknown sample arrays {unknown}; expected some of {', '.join(ARRAYS)}")
        key = self._key_of(item)
        h5 = self.h5
        handle = self._handle
        assert handle is not None and self._index is not None
        fd = handle.fd
        if handle.locations is None:
            handle.locations = _Locations(len(self.keys))
        locs, i = handle.locations, self._index[key]
        out: dict[str, np.ndarray | None] = {}
        gid = None
        for name in names:
            j = _SLOT[name]
            loc = locs.get(i, j)
            if isinstance(loc, _Loc) and fd is not None:  # seen before: one pread, no HDF5 call
                out[name] = _read_loc(fd, loc, writeable)
                continue
            if loc == _ABSENT:
                out[name] = None
                continue
            if gid is None:
                try:
                    gid = h5py.h5g.open(h5.id, f"samples/{key}".encode())
                except (KeyError, ValueError, OSError, RuntimeError):
                    raise StoreError(
                        f"{self.path}: sample {key!r} is listed in /index/keys but its group /samples/{key} "
                        "is missing or unreadable; the file is damaged"
                    ) from None
            try:
                did = h5py.h5d.open(gid, name.encode())
            except KeyError:  # the sample has no such array
                locs.set(i, j, _ABSENT)
                out[name] = None
                continue
            try:
                found = _location(did) if fd is not None and loc == _UNKNOWN else None
                if found is None:
                    locs.set(i, j, _VIA_HDF5)
                    out[name] = _read_id(did, writeable=writeable)
                else:
                    locs.set(i, j, found)
                    out[name] = _read_loc(fd, found, writeable)  # type: ignore[arg-type]
            except Exception as exc:  # a damaged chunk: the codec's own error (IsalError, zlib, OSError...)
                raise StoreError(
                    f"{self.path}: sample {key!r}, array {name!r} cannot be decoded "
                    f"({type(exc).__name__}: {exc}); the file is damaged"
                ) from None
        return out

    def object_id(self, item: int | str) -> str | None:
        """The sample's object id (None when it has none); StoreError for damaged metadata."""
        try:
            a = self.group(item).attrs
            return _text(a["object_id"]) if "object_id" in a else None
        except StoreError:
            raise
        except Exception as exc:
            raise StoreError(
                f"{self.path}: sample {self._key_of(item)!r}: attribute object_id cannot be read "
                f"({type(exc).__name__}: {exc}); the file is damaged"
            ) from None

    def extra(self, item: int | str) -> dict[str, Any]:
        """The ``extra`` JSON attribute of a sample (derived stores: ratio, decision...), or {}."""
        a = self.group(item).attrs
        try:
            return json.loads(a["extra"]) if "extra" in a else {}
        except (TypeError, ValueError) as exc:
            raise StoreError(
                f"{self.path}: sample {self._key_of(item)!r}: attribute 'extra' is not JSON ({exc})"
            ) from None

    def background(self, name: str) -> np.ndarray:
        """The background frame ``name`` (Cornell), (H, W, 3) uint8."""
        return _read_array(self.h5["backgrounds"][name]["rgb"])

    @property
    def background_names(self) -> list[str]:
        return sorted(self.h5["backgrounds"].keys()) if "backgrounds" in self.h5 else []

    @property
    def ingest_report(self) -> dict[str, Any]:
        """The ingest report recorded in the store ({} for a store without one)."""
        try:
            report = json.loads(self.h5["ingest"].attrs["report"]) if "ingest" in self.h5 else {}
            if not isinstance(report, dict):
                raise TypeError(f"a JSON {type(report).__name__}, not an object")
            return report
        except Exception as exc:  # KeyError, ValueError, TypeError, h5py's errors: a damaged record
            raise StoreError(
                f"{self.path}: /ingest report cannot be read ({type(exc).__name__}: {exc}); "
                "the file is damaged"
            ) from None

    @property
    def problems(self) -> list[Problem]:
        """Every problem recorded at ingest."""
        try:
            if "ingest" not in self.h5:
                return []
            return [Problem.from_dict(json.loads(s)) for s in self.h5["ingest/problems"].asstr()[()]]
        except Exception as exc:
            raise StoreError(
                f"{self.path}: /ingest/problems cannot be read ({type(exc).__name__}: {exc}); "
                "the file is damaged"
            ) from None

    def summary(self) -> dict[str, Any]:
        """What ``gkdata info`` shows: samples, objects, grasps, image sizes, problems, size on disk.
        Raises StoreError, naming the sample, for a damaged store."""
        rep = self.ingest_report
        n_grasps, sizes, objects = [], set(), set()
        for k in self.keys:
            g = self.group(k)
            try:
                n_grasps.append(int(g["grasps"].shape[0]) if "grasps" in g else 0)
                if "rgb" in g:
                    rgb = g["rgb"]
                    sizes.add(tuple(int(x) for x in rgb.attrs.get("shape", rgb.shape))[:2])
                if (o := self.object_id(k)) is not None:
                    objects.add(o)
            except StoreError:
                raise
            except Exception as exc:
                raise StoreError(
                    f"{self.path}: sample {k!r} cannot be read ({type(exc).__name__}: {exc}); "
                    "the file is damaged"
                ) from None
        a = self.h5.attrs
        return {
            "path": str(self.path),
            "format_version": self.format_version,
            "source": self.source,
            "codec": _text(a.get("codec", "")),
            "created": _text(a.get("created", "")),
            "samples": len(self),
            "objects": len(objects),
            "grasps": int(sum(n_grasps)),
            "grasps_per_sample": {
                "min": int(min(n_grasps, default=0)),
                "mean": float(np.mean(n_grasps)) if n_grasps else 0.0,
                "max": int(max(n_grasps, default=0)),
            },
            "image_sizes": [{"height": int(h), "width": int(w)} for h, w in sorted(sizes)],
            "backgrounds": len(self.background_names),
            "problems": len(self.problems),
            "problems_by_kind": rep.get("problems_by_kind", {}),
            "bytes": self.path.stat().st_size,
            "ingest": {
                k: rep.get(k) for k in ("source_path", "found", "skipped", "dropped_grasps", "finished")
            },
        }

    def close(self) -> None:
        if self._handle is not None and self._handle.pid == os.getpid():
            self._handle.file.close()
        self._handle = None

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Store({str(self.path)!r}, source={self.source!r}, samples={len(self)})"


def open_store(path: str | os.PathLike[str]) -> Store:
    """Open a store for reading (cheap; arrays are read on access)."""
    return Store(path)


def describe_store(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A JSON-like description of the file's layout (groups, datasets with dtype and shape,
    attributes), the document that :func:`validate_store` checks against the schema."""

    def attrs_of(obj: h5py.HLObject) -> dict[str, Any]:
        def plain(v: Any) -> Any:
            if isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, np.generic):
                v = v.item()
            if isinstance(v, bytes):
                return v.decode(errors="replace")
            if isinstance(v, list):
                return [plain(x) for x in v]
            return v

        return {k: plain(v) for k, v in obj.attrs.items()}

    def ds_of(ds: h5py.Dataset) -> dict[str, Any]:
        dt = ds.dtype
        kind = "string" if h5py.check_string_dtype(dt) is not None else dt.str.lstrip("<>|=")
        return {"dtype": kind, "shape": list(ds.shape), "attrs": attrs_of(ds)}

    def group_of(g: h5py.Group) -> dict[str, Any]:
        d: dict[str, Any] = {"attrs": attrs_of(g), "groups": {}, "datasets": {}}
        for name, obj in g.items():
            if isinstance(obj, h5py.Group):
                d["groups"][name] = group_of(obj)
            else:
                d["datasets"][name] = ds_of(obj)
        return d

    try:
        with h5py.File(path, "r") as h:
            return group_of(h)
    except Exception as exc:  # any error of h5py's on a damaged file (it even hands out None objects)
        raise StoreError(f"{path}: not a readable HDF5 file ({type(exc).__name__}: {exc})") from None


def validate_store(path: str | os.PathLike[str], *, check_data: bool = True) -> list[str]:
    """Errors found in a store file (empty list: valid).

    Checks the layout against ``schemas/store.schema.json`` and, with ``check_data``, what a
    schema cannot say: the index matches the sample groups, every array of every sample decodes
    (each chunk is inflated: a damaged chunk is named by sample and array), image arrays of one
    sample agree in size, grasp arrays are finite with positive sizes and normalised angles, and
    the JSON attributes parse. Raises StoreError only when the file is no HDF5 file at all.
    """
    from gkdata.schemas import load_schema, validate

    doc = describe_store(path)
    errors = [f"{path}: {e}" for e in validate(doc, load_schema("store"))]
    if not check_data or any("/groups/index" in e or "/groups/samples:" in e for e in errors):
        return errors
    try:
        store = Store(path)
        keys = store.keys
    except StoreError as exc:
        return errors + [str(exc)]
    try:
        h = store.h5
        groups = set(h["samples"].keys())
        if len(set(keys)) != len(keys):
            errors.append(f"{path}: /index/keys holds duplicate keys")
        if set(keys) != groups:
            errors.append(
                f"{path}: /index/keys and /samples disagree ({len(set(keys) ^ groups)} keys differ)"
            )
        for key in keys:
            if key in groups:
                errors.extend(_sample_errors(store, key, f"{path}: /samples/{key}"))
    finally:
        store.close()
    return errors


def _sample_errors(store: Store, key: str, where: str) -> list[str]:
    """What :func:`validate_store` finds wrong with one sample (every array decoded)."""
    errors: list[str] = []
    try:
        g = store.group(key)
        arrays = store.read(key, ARRAYS)
    except StoreError as exc:
        return [str(exc)]
    shapes = {
        name: tuple(a.shape[:2]) for name, a in arrays.items() if name in IMAGE_ARRAYS and a is not None
    }
    if len(set(shapes.values())) > 1:
        errors.append(f"{where}: image arrays differ in size {shapes}")
    for name in GRASP_ARRAYS:
        arr = arrays[name]
        if arr is None:
            continue
        if arr.ndim != 2 or arr.shape[1] != 5:
            errors.append(f"{where}/{name}: shape {arr.shape}, expected (N, 5)")
        elif not np.isfinite(arr).all():
            errors.append(f"{where}/{name}: non-finite values")
        elif len(arr) and (
            (arr[:, 2:4] <= 0).any()
            or (arr[:, 4] < -np.pi / 2 - 1e-6).any()
            or (arr[:, 4] >= np.pi / 2 + 1e-6).any()
        ):
            errors.append(f"{where}/{name}: sizes must be positive and theta in [-pi/2, pi/2)")
    for attr in ("files", "problems"):
        try:
            json.loads(g.attrs[attr])
        except (KeyError, TypeError, ValueError, OSError) as exc:
            errors.append(f"{where}: attribute {attr!r} is not JSON ({exc})")
    return errors
