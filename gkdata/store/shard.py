"""Samples made ready for the store, and the shard files of ``gkdata ingest`` that carry them.

No h5py here. A sample is turned into a *record* (:func:`prepare_sample`): its group attributes and
its arrays, each already in the bytes the store will hold (a deflate chunk of HDF5's standard
shuffle + deflate pipeline, made with ISA-L; PNG bytes; or, for the opt-in plugin codecs, the
chunk HDF5's own filter wrote, in memory, through :mod:`gkdata.store.codecs`).
:func:`gkdata.store.writing._put_record` turns a record into a store group; every sample the
store holds goes through the two, whether it comes from an ingest or from
:class:`gkdata.store.StoreBuilder`.

The ingest's reading process writes records to flat shard files (:class:`ShardWriter`) and never
calls h5py: h5py holds the GIL through each call (measured: ~2 ms per Cornell frame), which slowed
the reading thread's file reads 3x when the shards were HDF5 files (BENCHMARKS.md). The store's
assembler (``python -m gkdata.store.assembler``, or :func:`gkdata.store.merge_shards`) reads them back
(:func:`read_shard`) and does all the HDF5 writing.

Shard file (little-endian; internal to an ingest, in ``STORE.partial/``, never a published format)::

    b"GKSHARD1"
    per sample:  u64 n, n bytes of header JSON {"attrs": {...}, "arrays": [[name, kind, dtype,
                 shape, nbytes, level, shuffle, mask], ...]}, then the arrays' bytes in that order
    trailer:     results JSON (the per-sample ingest results), then u64 offset of the results,
                 u64 their length, u32 CRC-32 of every byte before the CRC, b"GKSHEND2"

:func:`verify_shard` checks the CRC: ``gkdata ingest --resume`` redoes a committed shard whose
bytes changed since it was written (a damaged disk, a stray write) instead of trusting it.

A shard is written to ``<path>.tmp-<pid>`` and renamed into place after an fsync
(:meth:`ShardWriter.publish`): it exists whole or not at all.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from gkdata.sample import Sample
from gkdata.store import deflate
from gkdata.store.format import GRASP_ARRAYS, IMAGE_ARRAYS

__all__ = [
    "SUFFIX",
    "Array",
    "Record",
    "prepare_array",
    "prepare_arrays",
    "prepare_sample",
    "record_attrs",
    "sample_arrays",
    "ShardWriter",
    "ShardError",
    "read_shard",
    "read_shard_results",
    "verify_shard",
    "deflate_level",
]

#: file name suffix of a shard (``shard-000000.shard``)
SUFFIX = ".shard"
MAGIC = b"GKSHARD2"
END = b"GKSHEND2"
_TRAILER = struct.Struct("<QQI8s")
_CRC_AT = 16  # the CRC's offset inside the trailer: the CRC covers everything before it
_LEN = struct.Struct("<Q")


class ShardError(Exception):
    """A shard file that is not one, or is cut short."""


class Array(NamedTuple):
    """One array of a record, in the bytes the store will hold.

    ``kind``: ``"chunk"`` (``data`` is the one compressed chunk of HDF5's deflate pipeline, byte
    shuffle first when ``shuffle``, at ``level``), ``"png"`` (PNG bytes; ``shape`` is the image's),
    ``"filtered"`` (the one chunk as the codec's HDF5 filter pipeline wrote it: lz4 / zstd through
    hdf5plugin), ``"raw"`` (the array's C-order bytes: empty arrays) or ``"plain"`` (raw bytes,
    stored without filters: grasp arrays)."""

    name: str
    kind: str
    dtype: str
    shape: tuple[int, ...]
    data: bytes
    level: int = 0
    shuffle: bool = False
    mask: int = 0  #: ``"filtered"``: HDF5's filter mask of the chunk (0: every filter applied)

    def array(self) -> np.ndarray:
        """The raw / plain bytes as an array (read-only view)."""
        return np.frombuffer(self.data, np.dtype(self.dtype)).reshape(self.shape)


class Record(NamedTuple):
    """A sample ready for the store: the group's attributes (str values, in order) and arrays."""

    key: str
    attrs: dict[str, str]
    arrays: list[Array]


def deflate_level(codec: str) -> int | None:
    """The deflate level of a codec whose images are HDF5 deflate chunks, else None."""
    if codec in ("gzip", "png"):
        return 1
    if codec.startswith("gzip-"):
        return int(codec[5:])
    return None


def _encode_png(img: np.ndarray) -> bytes:
    import cv2

    arr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
    ok, buf = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def prepare_array(name: str, arr: np.ndarray, codec: str) -> Array:
    """An image array (rgb, depth, stereo_depth, mask, a background) as the store will hold it."""
    arr = np.ascontiguousarray(arr)
    shape = tuple(int(s) for s in arr.shape)
    if codec == "png" and name in ("rgb", "mask"):
        return Array(name, "png", arr.dtype.str, shape, _encode_png(arr))
    level = deflate_level(codec)
    if level is not None and arr.size:
        shuffle = arr.dtype.itemsize > 1
        data = deflate.shuffle(arr) if shuffle else arr.tobytes()
        return Array(name, "chunk", arr.dtype.str, shape, deflate.compress(data, level), level, shuffle)
    if level is None and arr.size:
        # a plugin codec (lz4, zstd): HDF5 itself runs the filter, in memory (imported here: the
        # reading process of an ingest never loads h5py for the deflate codecs)
        from gkdata.store.codecs import filter_chunk

        data, mask = filter_chunk(arr, codec)
        return Array(name, "filtered", arr.dtype.str, shape, data, mask=mask)
    return Array(name, "raw", arr.dtype.str, shape, arr.tobytes())


def record_attrs(sample: Sample) -> dict[str, str]:
    """The store group attributes of ``sample``: key, source, object_id?, background?, files and
    problems (JSON), in that order."""
    attrs = {"key": sample.key, "source": sample.source}
    if sample.object_id is not None:
        attrs["object_id"] = sample.object_id
    if sample.background is not None:
        attrs["background"] = sample.background
    attrs["files"] = json.dumps([f.__dict__ for f in sample.files])
    attrs["problems"] = json.dumps([p.to_dict() for p in sample.problems])
    return attrs


def prepare_arrays(arrays: dict[str, np.ndarray], codec: str) -> list[Array]:
    """Image arrays compressed per ``codec`` (:func:`prepare_array`) and grasp arrays as (N, 5)
    float32, in the store's order (IMAGE_ARRAYS, then GRASP_ARRAYS); missing names are skipped."""
    out = []
    for name in IMAGE_ARRAYS:
        arr = arrays.get(name)
        if arr is not None:
            out.append(prepare_array(name, arr, codec))
    for name in GRASP_ARRAYS:
        arr = arrays.get(name)
        if arr is not None:
            g = np.ascontiguousarray(np.asarray(arr, np.float32).reshape(-1, 5))
            out.append(Array(name, "plain", g.dtype.str, tuple(g.shape), g.tobytes()))
    return out


def sample_arrays(sample: Sample) -> dict[str, np.ndarray]:
    """The arrays ``sample`` holds, by store name."""
    return {n: a for n in IMAGE_ARRAYS + GRASP_ARRAYS if (a := getattr(sample, n)) is not None}


def prepare_sample(sample: Sample, codec: str) -> Record:
    """``sample`` as a record: :func:`record_attrs` and :func:`prepare_arrays`."""
    return Record(sample.key, record_attrs(sample), prepare_arrays(sample_arrays(sample), codec))


def fsync_path(path: Path) -> None:
    """fsync a file or a folder by path."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class ShardWriter:
    """Writes samples into one shard file, atomically: records go to ``<path>.tmp-<pid>``, which
    is renamed to ``path`` only by :meth:`publish`, after an fsync. A shard either exists whole or
    not at all, which is what makes an interrupted ingest resumable. No h5py: see the module doc."""

    def __init__(self, path: str | os.PathLike[str], *, codec: str = "gzip"):
        self.path = Path(path)
        # unique per process: an orphaned worker of a killed run can never write into our file
        self.tmp = self.path.with_name(f"{self.path.name}.tmp-{os.getpid()}")
        self.codec = codec
        self._f = open(self.tmp, "wb")
        self._crc = 0
        self._write(MAGIC)

    def _write(self, data: bytes) -> None:
        self._crc = zlib.crc32(data, self._crc)
        self._f.write(data)

    def write(self, sample: Sample) -> None:
        """Prepare ``sample`` (compression included) and append it."""
        self.write_record(prepare_sample(sample, self.codec))

    def write_record(self, rec: Record) -> None:
        """Append a prepared record."""
        head = json.dumps(
            {
                "attrs": rec.attrs,
                "arrays": [
                    [a.name, a.kind, a.dtype, list(a.shape), len(a.data), a.level, a.shuffle, a.mask]
                    for a in rec.arrays
                ],
            }
        ).encode()
        self._write(_LEN.pack(len(head)))
        self._write(head)
        for a in rec.arrays:
            self._write(a.data)

    def commit(self, results: list[dict[str, Any]]) -> None:
        """:meth:`close` then :meth:`publish`."""
        self.close(results)
        self.publish()

    def close(self, results: list[dict[str, Any]]) -> None:
        """Append the shard's per-sample results and close the file (still under its tmp name)."""
        f = self._f
        offset = f.tell()
        body = json.dumps(results).encode()
        self._write(body)
        head = struct.pack("<QQ", offset, len(body))
        crc = zlib.crc32(head, self._crc)
        f.write(_TRAILER.pack(offset, len(body), crc, END))
        f.close()

    def publish(self) -> None:
        """fsync the closed file and rename it into place: from now on the shard is committed."""
        fsync_path(self.tmp)
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        try:
            self._f.close()
        finally:
            self.tmp.unlink(missing_ok=True)


def _trailer(f: Any, path: Path) -> tuple[int, int]:
    f.seek(0, os.SEEK_END)
    size = f.tell()
    if size < len(MAGIC) + _TRAILER.size:
        raise ShardError(f"{path}: not a gkdata shard ({size} bytes)")
    f.seek(0)
    if f.read(len(MAGIC)) != MAGIC:
        raise ShardError(f"{path}: not a gkdata shard (bad magic)")
    f.seek(size - _TRAILER.size)
    offset, length, _, end = _TRAILER.unpack(f.read(_TRAILER.size))
    if end != END or offset + length + _TRAILER.size != size:
        raise ShardError(f"{path}: shard cut short or damaged (bad trailer)")
    return offset, length


def verify_shard(path: str | os.PathLike[str]) -> None:
    """Raise :class:`ShardError` unless the shard's bytes match the CRC-32 written with them."""
    path = Path(path)
    with open(path, "rb") as f:
        offset, length = _trailer(f, path)
        covered = offset + length + _CRC_AT
        f.seek(0)
        crc, left = 0, covered
        while left:
            block = f.read(min(left, 1 << 22))
            if not block:
                raise ShardError(f"{path}: shard cut short")
            crc = zlib.crc32(block, crc)
            left -= len(block)
        (stored,) = struct.unpack("<I", f.read(4))
    if crc != stored:
        raise ShardError(f"{path}: shard damaged (CRC-32 {crc:08x}, written {stored:08x})")


def read_shard_results(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The per-sample results recorded in a shard's trailer."""
    path = Path(path)
    with open(path, "rb") as f:
        offset, length = _trailer(f, path)
        f.seek(offset)
        return json.loads(f.read(length))


def read_shard(path: str | os.PathLike[str]) -> Iterator[Record]:
    """The records of a shard, in the order they were written (one at a time in memory)."""
    path = Path(path)
    with open(path, "rb") as f:
        end, _ = _trailer(f, path)
        f.seek(len(MAGIC))
        pos = f.tell()
        while pos < end:
            (n,) = _LEN.unpack(f.read(_LEN.size))
            head = json.loads(f.read(n))
            arrays = []
            for name, kind, dtype, shape, nbytes, level, shuffle, mask in head["arrays"]:
                data = f.read(nbytes)
                if len(data) != nbytes:
                    raise ShardError(f"{path}: record {head['attrs'].get('key')!r} cut short")
                arrays.append(Array(name, kind, dtype, tuple(shape), data, level, shuffle, mask))
            yield Record(head["attrs"]["key"], head["attrs"], arrays)
            pos = f.tell()
        if pos != end:
            raise ShardError(f"{path}: records overrun the results at byte {end}")
