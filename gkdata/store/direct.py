"""Reads that bypass HDF5's filter pipeline: a single-chunk deflate array (what the store writes)
is inflated with ISA-L into a buffer of the known size (:func:`read_id`), and once an array's
place in the file is known (:class:`ArrayLocations`) it is one ``pread`` plus the inflate, without
HDF5's object lookups (:func:`read_at_loc`). :class:`gkdata.store.Store` uses both."""

from __future__ import annotations

import math
import os
from typing import NamedTuple

import h5py
import numpy as np

from gkdata.store import deflate
from gkdata.store.codecs import decode_png
from gkdata.store.format import ARRAYS, StoreError

#: filter pipelines decoded by hand (value: byte shuffle first), see read_id
_DEFLATE_PIPELINES = {
    (h5py.h5z.FILTER_DEFLATE,): False,
    (h5py.h5z.FILTER_SHUFFLE, h5py.h5z.FILTER_DEFLATE): True,
}


def read_id(did: h5py.h5d.DatasetID, *, writeable: bool = True) -> np.ndarray:
    """One stored array, decoded, from its low-level id (h5py's high-level properties cost more
    than decoding a small array). Single-chunk deflate datasets, byte-shuffled or not (what this
    module writes), are inflated here, not by HDF5's filter pipeline: ISA-L, an output buffer of
    the known size, and the byte unshuffle of :func:`gkdata.deflate.unshuffle`. Everything else
    (PNG-encoded arrays, other codecs, other layouts) goes through h5py. ``writeable=False`` lets an
    unshuffled array stay a read-only view of the inflated bytes (one copy less)."""
    if h5py.h5a.exists(did, b"encoding"):
        ds = h5py.Dataset(did)
        if ds.attrs["encoding"] == "png":
            return decode_png(ds[()])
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


def read_array(ds: h5py.Dataset, *, writeable: bool = True) -> np.ndarray:
    """One stored array, decoded (see :func:`read_id`)."""
    return read_id(ds.id, writeable=writeable)


class ArrayLoc(NamedTuple):
    """Where one array's bytes lie in the file and how they are coded (see :meth:`Store.read`)."""

    offset: int
    size: int
    shape: tuple[int, ...]
    dtype: np.dtype
    coding: int  # 0: raw (contiguous, unfiltered), 1: deflate, 2: byte shuffle + deflate


def array_loc(did: h5py.h5d.DatasetID) -> ArrayLoc | None:
    """The :class:`ArrayLoc` of a dataset whose bytes can be read without HDF5 (what this module
    writes: one unfiltered contiguous block, or one deflate chunk, byte-shuffled or not, with no
    filter skipped), None for anything else (PNG-encoded arrays, other codecs, empty arrays, an
    h5py without chunk queries)."""
    try:
        return _location_of(did)
    except (AttributeError, NotImplementedError, RuntimeError):  # pragma: no cover - old h5py / HDF5
        return None


def _location_of(did: h5py.h5d.DatasetID) -> ArrayLoc | None:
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
        return ArrayLoc(int(info.byte_offset), int(info.size), shape, dtype, 2 if shuffled else 1)
    if layout == h5py.h5d.CONTIGUOUS and plist.get_nfilters() == 0:
        offset = did.get_offset()
        nbytes = math.prod(shape) * dtype.itemsize
        if offset is None or did.get_storage_size() != nbytes:
            return None
        return ArrayLoc(int(offset), nbytes, shape, dtype, 0)
    return None


def read_at_loc(fd: int, loc: ArrayLoc, writeable: bool) -> np.ndarray:
    """The array at ``loc``: one ``pread`` and the decoding :func:`read_id` would do."""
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


ARRAY_SLOT = {name: j for j, name in enumerate(ARRAYS)}
LOC_UNKNOWN, LOC_ABSENT, LOC_VIA_HDF5 = -1, -2, -3  # table states other than a byte offset


class ArrayLocations:
    """Where each array of each sample lies in the file, learnt on its first read, so that later
    reads skip HDF5's object lookups (~0.1 ms per array, a third of a 512 px AJD sample's read).
    One int64 (offset, size) pair per sample and array (~100 bytes per sample) and a code into a
    short list of distinct (shape, dtype, coding); an offset of -1 = not seen yet, -2 = no such
    array, -3 = read through HDF5 every time (PNG-encoded, other codecs)."""

    def __init__(self, n: int):
        self.table = np.full((n, len(ARRAYS), 2), LOC_UNKNOWN, np.int64)
        self.kind = np.zeros((n, len(ARRAYS)), np.int32)
        self.types: list[tuple[tuple[int, ...], np.dtype, int]] = []
        self._codes: dict[tuple[tuple[int, ...], str, int], int] = {}

    def get(self, i: int, j: int) -> ArrayLoc | int:
        offset, size = self.table[i, j].tolist()
        if offset < 0:
            return offset
        shape, dtype, coding = self.types[self.kind[i, j]]
        return ArrayLoc(offset, size, shape, dtype, coding)

    def set(self, i: int, j: int, loc: ArrayLoc | int) -> None:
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
