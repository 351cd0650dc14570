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

try:  # cv2.merge interleaves byte planes ~20x faster than a numpy transpose (see unshuffle)
    import cv2 as _cv2
except ImportError:  # pragma: no cover - OpenCV is a dependency; numpy fallback all the same
    _cv2 = None

__all__ = ["BACKEND", "shuffle", "unshuffle", "compress", "decompress"]

BACKEND = "isal" if _isal is not None else "zlib"


def shuffle(arr: np.ndarray) -> bytes:
    """HDF5's shuffle filter: byte ``k`` of every element together, for k = 0..itemsize-1."""
    a = np.ascontiguousarray(arr)
    if a.itemsize == 1:
        return a.tobytes()
    return np.ascontiguousarray(a.reshape(-1).view(np.uint8).reshape(-1, a.itemsize).T).tobytes()


def unshuffle(buf: bytes, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """Inverse of :func:`shuffle`: a new (writable) array of ``dtype`` and ``shape``.

    The byte planes are interleaved by ``cv2.merge`` (each plane one channel of a
    ``count x 1`` image): the same bytes as the numpy transpose ``raw.reshape(itemsize, -1).T``,
    ~20x faster (0.05 against 1.0 ms for a 512 x 512 float32 depth map; the transpose walks
    memory with a stride of ``count`` bytes). numpy where OpenCV cannot (empty arrays, more than
    2**31 - 1 elements or 512 bytes per element)."""
    dtype = np.dtype(dtype)
    raw = np.frombuffer(buf, np.uint8)
    n = dtype.itemsize
    if n == 1:
        return raw.view(dtype).reshape(shape).copy()
    count = raw.size // n
    if raw.size != count * n:
        raise ValueError(f"unshuffle: {raw.size} bytes is not a whole number of {n}-byte elements")
    planes = raw.reshape(n, count)
    if _cv2 is not None and 0 < count < 2**31 - 1 and n <= 512:
        out = _cv2.merge([planes[k] for k in range(n)])  # (count, 1, n) uint8, C order
        return out.reshape(-1).view(dtype).reshape(shape)
    out = np.empty((count, n), np.uint8)
    out[...] = planes.T
    return out.reshape(-1).view(dtype).reshape(shape)


def compress(data: bytes, level: int) -> bytes:
    """A zlib stream of ``data``. Level 1 uses ISA-L's level 1 when available (as fast as it gets,
    a little smaller than zlib's level 1); other levels use zlib itself."""
    if level == 1 and _isal is not None:
        return _isal.compress(data, 1)
    return zlib.compress(data, level)


def decompress(data: bytes, size: int | None = None) -> bytes:
    """Inflate a zlib stream. ``size``: the expected output size, when known (an HDF5 chunk's):
    the output buffer is allocated once, ``size + 1`` bytes (one more than needed, so the
    decoder never has to grow it to find out that the stream has ended; with exactly ``size``,
    ISA-L grows and shrinks it again, which at 1 MB doubles the time: fresh pages to fault in).
    The result is whatever the stream holds; callers check its length."""
    if size is None:
        return _isal.decompress(data) if _isal is not None else zlib.decompress(data)
    bufsize = max(1, int(size) + 1)
    return _isal.decompress(data, 15, bufsize) if _isal is not None else zlib.decompress(data, 15, bufsize)
