"""Deflate (zlib-format) chunks and HDF5's byte shuffle, done by hand for speed.

The store's default codec is HDF5's standard ``shuffle`` + ``deflate`` filter pipeline, which any
HDF5 reader decodes. Writing and reading the chunks ourselves lets us use ISA-L (the ``isal``
package: the same zlib stream format, about 4x faster to compress than zlib level 1 and 2x faster
to inflate; numbers in BENCHMARKS.md) and do it outside h5py's lock, in a thread that overlaps
decoding. Without ``isal`` the standard library's zlib is used: same files, slower.
"""

from __future__ import annotations

import zlib

import numpy as np

try:  # optional accelerator; output is a standard zlib stream either way
    from isal import isal_zlib as _isal
except ImportError:  # pragma: no cover - exercised where isal is not installed
    _isal = None

__all__ = ["BACKEND", "shuffle", "unshuffle", "compress", "decompress"]

BACKEND = "isal" if _isal is not None else "zlib"


def shuffle(arr: np.ndarray) -> bytes:
    """HDF5's shuffle filter: byte ``k`` of every element together, for k = 0..itemsize-1."""
    a = np.ascontiguousarray(arr)
    if a.itemsize == 1:
        return a.tobytes()
    return np.ascontiguousarray(a.reshape(-1).view(np.uint8).reshape(-1, a.itemsize).T).tobytes()


def unshuffle(buf: bytes, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """Inverse of :func:`shuffle`: an array of ``dtype`` and ``shape``."""
    dtype = np.dtype(dtype)
    raw = np.frombuffer(buf, np.uint8)
    if dtype.itemsize == 1:
        return raw.view(dtype).reshape(shape).copy()
    return np.ascontiguousarray(raw.reshape(dtype.itemsize, -1).T).view(dtype).reshape(shape)


def compress(data: bytes, level: int) -> bytes:
    """A zlib stream of ``data``. Level 1 uses ISA-L's level 1 when available (as fast as it gets,
    a little smaller than zlib's level 1); other levels use zlib itself."""
    if level == 1 and _isal is not None:
        return _isal.compress(data, 1)
    return zlib.compress(data, level)


def decompress(data: bytes) -> bytes:
    return _isal.decompress(data) if _isal is not None else zlib.decompress(data)
