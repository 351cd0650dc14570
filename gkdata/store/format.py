"""What a store file is: its format name and version, the codecs, the arrays a sample may hold,
and :class:`StoreError`. No h5py here (the shard writer of the reading process imports it)."""

from __future__ import annotations

from typing import Any

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "CODECS",
    "PLUGIN_CODECS",
    "IMAGE_ARRAYS",
    "GRASP_ARRAYS",
    "ARRAYS",
    "StoreError",
    "attr_text",
]

FORMAT = "gkdata-store"
FORMAT_VERSION = "1.0"
CODECS = ("gzip", "gzip-4", "gzip-9", "png", "lz4", "zstd")
PLUGIN_CODECS = ("lz4", "zstd")  #: codecs whose HDF5 filter comes from hdf5plugin (to write and to read)
IMAGE_ARRAYS = ("rgb", "depth", "stereo_depth", "mask")
GRASP_ARRAYS = ("grasps", "neg_grasps")
ARRAYS = IMAGE_ARRAYS + GRASP_ARRAYS  #: every array a sample may hold (Store.read)


class StoreError(Exception):
    """A store file that cannot be used: missing, not a store, too new, or malformed."""

    __module__ = "gkdata.store"  # its public home (tracebacks and messages name gkdata.store.StoreError)


def attr_text(v: Any) -> str:
    """An HDF5 attribute as str (h5py gives bytes or numpy scalars for some writers)."""
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    return "" if v is None else str(v)
