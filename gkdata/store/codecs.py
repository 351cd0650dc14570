"""The HDF5 side of each store codec: the filter arguments of h5py, the opt-in plugin codecs
(hdf5plugin), PNG-encoded arrays, and :func:`filter_chunk`, which runs a plugin codec's filter
in memory so that a shard carries the chunk HDF5 will store. The deflate codecs' chunks are made
by hand (:mod:`gkdata.store.deflate`, through :func:`gkdata.store.shard.prepare_array`)."""

from __future__ import annotations

import itertools
import os
from typing import Any

import h5py
import numpy as np

from gkdata.store.format import CODECS, PLUGIN_CODECS, StoreError

_FILTER_NAMES = itertools.count()


def require_hdf5plugin(why: str) -> Any:
    """The hdf5plugin module (importing it registers the Blosc filter with HDF5), or a StoreError:
    ``why`` and how to install it."""
    try:
        import hdf5plugin
    except ImportError:
        raise StoreError(f"{why}: pip install 'gkdata-gknet[codecs]'") from None
    return hdf5plugin


def filter_kwargs(codec: str, dtype: np.dtype) -> dict[str, Any]:
    floaty = dtype.itemsize > 1
    if codec in ("gzip", "png"):
        return {"compression": "gzip", "compression_opts": 1, "shuffle": floaty}
    if codec.startswith("gzip-"):
        return {"compression": "gzip", "compression_opts": int(codec[5:]), "shuffle": floaty}
    if codec in PLUGIN_CODECS:
        hdf5plugin = require_hdf5plugin(f"codec {codec!r} needs the hdf5plugin package")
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


def decode_png(buf: np.ndarray) -> np.ndarray:
    import cv2

    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img


_FILTER_FILE: list[Any] = []  # [in-memory h5py.File, datasets made in it]


def filter_chunk(arr: np.ndarray, codec: str) -> tuple[bytes, int]:
    """``arr`` as one chunk through ``codec``'s HDF5 filters (the plugin codecs): the bytes and
    filter mask that HDF5 stores, made in an in-memory file (renewed every 256 arrays)."""
    if not _FILTER_FILE or _FILTER_FILE[1] >= 256:
        if _FILTER_FILE:
            _FILTER_FILE[0].close()
        name = f"gkdata-filter-{os.getpid()}-{next(_FILTER_NAMES)}"
        _FILTER_FILE[:] = [h5py.File(name, "w", driver="core", backing_store=False), 0]
    h, n = _FILTER_FILE
    _FILTER_FILE[1] = n + 1
    ds = h.create_dataset(f"a{n}", data=arr, chunks=arr.shape, **filter_kwargs(codec, arr.dtype))
    mask, data = ds.id.read_direct_chunk((0,) * arr.ndim)
    del h[f"a{n}"]
    return bytes(data), int(mask)


def check_codec(codec: str) -> None:
    """Raise :class:`StoreError` for a codec this gkdata cannot write (unknown, or a plugin codec
    without hdf5plugin installed), naming it and what to do."""
    filter_kwargs(codec, np.dtype(np.uint8))
