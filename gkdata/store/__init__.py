"""The HDF5 store: one file per dataset, readable with plain h5py + numpy, and its write path.

The only package of gkdata that imports h5py, and only when its API is first used (the names
below load their module on first access, so the reading process of an ingest, which imports
:mod:`gkdata.store.shard`, never loads h5py). Layout (``schemas/store.schema.json`` is the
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

The modules, in the order a sample travels (each imports only those above it)::

    format      the format name and version, codecs, array names, StoreError (no h5py)
    deflate     deflate chunks and HDF5's byte shuffle by hand (ISA-L), no h5py
    codecs      each codec's HDF5 filters; the plugin codecs' chunks made in memory
    shard       a sample prepared as the bytes the store will hold; the flat shard files of an ingest
    writing     records into sample groups; ShardAssembler / merge_shards; StoreBuilder; write_derived
    assembler   the assembler process of ``gkdata ingest`` (``python -m gkdata.store.assembler``)
    direct      reads that bypass HDF5's filter pipeline (ISA-L inflate, one pread per known array)
    reading     Store, open_store, read_derived
    validation  describe_store, validate_store

:mod:`gkdata.ingest` (the pipeline step from a dataset's reader to a store) drives the shards and
the assembler process; it sits beside :mod:`gkdata.readers`, so this package never imports a reader.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "CODECS",
    "ARRAYS",
    "Store",
    "StoreError",
    "open_store",
    "merge_shards",
    "ShardAssembler",
    "describe_store",
    "validate_store",
    "write_derived",
    "write_derived_groups",
    "read_derived",
    "StoreBuilder",
]

#: public name -> the module that defines it (loaded on first access)
_HOME = {
    "FORMAT": "format",
    "FORMAT_VERSION": "format",
    "CODECS": "format",
    "PLUGIN_CODECS": "format",
    "ARRAYS": "format",
    "IMAGE_ARRAYS": "format",
    "GRASP_ARRAYS": "format",
    "StoreError": "format",
    "Store": "reading",
    "open_store": "reading",
    "read_derived": "reading",
    "ShardAssembler": "writing",
    "merge_shards": "writing",
    "StoreBuilder": "writing",
    "write_derived": "writing",
    "write_derived_groups": "writing",
    "describe_store": "validation",
    "validate_store": "validation",
    "check_codec": "codecs",
}


def __getattr__(name: str) -> Any:
    home = _HOME.get(name)
    if home is None:  # AttributeError lets ``from gkdata.store import shard`` import the submodule
        raise AttributeError(f"module 'gkdata.store' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"gkdata.store.{home}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOME))
