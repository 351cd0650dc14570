"""Reading store files: :class:`Store` (lazy, one HDF5 handle per process, the fast repeated
reads of :mod:`gkdata.store.direct`), :func:`open_store` and :func:`read_derived`."""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gkdata.sample import Problem, Sample, SourceFile
from gkdata.store.codecs import require_hdf5plugin
from gkdata.store.direct import (
    ARRAY_SLOT,
    LOC_ABSENT,
    LOC_UNKNOWN,
    LOC_VIA_HDF5,
    ArrayLoc,
    ArrayLocations,
    array_loc,
    read_array,
    read_at_loc,
    read_id,
)
from gkdata.store.format import ARRAYS, FORMAT, FORMAT_VERSION, PLUGIN_CODECS, StoreError, attr_text


@dataclass
class _Handle:
    pid: int
    file: h5py.File
    #: the file descriptor of h5py's (sec2) driver, for reads that bypass HDF5; None otherwise
    fd: int | None = None
    #: where the arrays read so far lie in the file, filled by Store.read
    locations: ArrayLocations | None = None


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
                    require_hdf5plugin(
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
        if attr_text(attrs.get("format")) != FORMAT:
            raise StoreError(
                f"{self.path}: not a gkdata store (root attribute format={attr_text(attrs.get('format'))!r})"
            )
        version = attr_text(attrs.get("format_version", "0"))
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
            handle.locations = ArrayLocations(len(self.keys))
        locs, i = handle.locations, self._index[key]
        out: dict[str, np.ndarray | None] = {}
        gid = None
        for name in names:
            j = ARRAY_SLOT[name]
            loc = locs.get(i, j)
            if isinstance(loc, ArrayLoc) and fd is not None:  # seen before: one pread, no HDF5 call
                out[name] = read_at_loc(fd, loc, writeable)
                continue
            if loc == LOC_ABSENT:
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
                locs.set(i, j, LOC_ABSENT)
                out[name] = None
                continue
            try:
                found = array_loc(did) if fd is not None and loc == LOC_UNKNOWN else None
                if found is None:
                    locs.set(i, j, LOC_VIA_HDF5)
                    out[name] = read_id(did, writeable=writeable)
                else:
                    locs.set(i, j, found)
                    out[name] = read_at_loc(fd, found, writeable)  # type: ignore[arg-type]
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
            return attr_text(a["object_id"]) if "object_id" in a else None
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
        return read_array(self.h5["backgrounds"][name]["rgb"])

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

        Damaged metadata inside the store (a sample's group or array a link to nothing, an object
        or attribute h5py cannot read) does not stop it: what can be read is counted, and
        ``damaged`` lists one line per damaged path (``/samples/K/grasps: a link to '/x', which
        does not exist``), in the words of ``gkdata validate``; empty for a sound store. Raises
        StoreError only for a store whose header or index cannot be read."""
        damaged: list[str] = []
        try:
            samples = self.h5["samples"]
        except Exception as exc:  # checked at open; damaged since, or its header unreadable
            raise StoreError(
                f"{self.path}: /samples cannot be read ({_why(exc)}); the file is damaged"
            ) from None
        n_grasps, sizes, objects = [], set(), set()
        for k in self.keys:
            try:
                g = self.group(k)
            except StoreError:
                damaged.append(f"/samples/{k}: {damage_of(samples, k)}")
                continue
            for name in ("grasps", "rgb"):
                try:
                    if g.get(name, getlink=True) is None:  # the sample has no such array
                        continue
                    ds = g[name]
                    if name == "grasps":
                        n_grasps.append(int(ds.shape[0]))
                    else:
                        size = tuple(int(x) for x in ds.attrs.get("shape", ds.shape))[:2]
                        if len(size) != 2 or ds.dtype.kind not in "biuf":  # a string, say: no image
                            kind = "string" if h5py.check_string_dtype(ds.dtype) else str(ds.dtype)
                            damaged.append(
                                f"/samples/{k}/rgb: a {kind} dataset of shape {size}, not an image"
                            )
                            continue
                        sizes.add(size)
                except Exception as exc:  # h5py raises many kinds on damaged metadata
                    damaged.append(f"/samples/{k}/{name}: {damage_of(g, name, exc)}")
            try:
                if (o := self.object_id(k)) is not None:
                    objects.add(o)
            except StoreError as exc:
                damaged.append(f"/samples/{k}: {str(exc).split(': ', 1)[-1]}")

        def readable(what: str, get: Any, default: Any) -> Any:
            try:
                return get()
            except Exception as exc:  # StoreError naming the path, or h5py's own
                damaged.append(f"{what}: cannot be read ({_why(exc)})")
                return default

        rep = readable("/ingest", lambda: self.ingest_report, {})
        problems = readable("/ingest/problems", lambda: self.problems, [])
        backgrounds = readable("/backgrounds", lambda: self.background_names, [])
        a = self.h5.attrs
        return {
            "path": str(self.path),
            "format_version": self.format_version,
            "source": self.source,
            "codec": attr_text(a.get("codec", "")),
            "created": attr_text(a.get("created", "")),
            "samples": len(self),
            "objects": len(objects),
            "grasps": int(sum(n_grasps)),
            "grasps_per_sample": {
                "min": int(min(n_grasps, default=0)),
                "mean": float(np.mean(n_grasps)) if n_grasps else 0.0,
                "max": int(max(n_grasps, default=0)),
            },
            "image_sizes": [{"height": int(h), "width": int(w)} for h, w in sorted(sizes)],
            "backgrounds": len(backgrounds),
            "problems": len(problems),
            "problems_by_kind": rep.get("problems_by_kind", {}),
            "bytes": self.path.stat().st_size,
            "ingest": {
                k: rep.get(k) for k in ("source_path", "found", "skipped", "dropped_grasps", "finished")
            },
            "damaged": damaged,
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


def _why(exc: BaseException) -> str:
    from gkdata.inputs import excerpt

    text = str(exc).strip() or "no message"
    return f"{type(exc).__name__}: {text if len(text) <= 200 else excerpt(text, 200)}"


def damage_of(parent: h5py.Group, name: str, exc: BaseException | None = None) -> str:
    """Why ``parent[name]`` cannot be opened, as ``gkdata validate`` says it: a link to nothing
    (soft or external), an entry that is missing, or the error h5py raised (``exc``, or the
    one opening it raises now)."""
    try:
        target = parent.get(name)
    except Exception as e:  # h5py raises many kinds on damaged metadata
        target, exc = None, exc or e
    if target is None:
        try:
            link = parent.get(name, getlink=True)
        except Exception as e:
            link, exc = None, exc or e
        if isinstance(link, h5py.SoftLink):
            return f"a link to {link.path!r}, which does not exist"
        if isinstance(link, h5py.ExternalLink):
            return f"a link to {link.path!r} in the file {link.filename!r}, which cannot be opened"
        if link is None and exc is None:
            return "missing"
    return (
        f"cannot be read ({_why(exc)})" if exc is not None else "an entry that points to no readable object"
    )


def open_store(path: str | os.PathLike[str]) -> Store:
    """Open a store for reading (cheap; arrays are read on access)."""
    return Store(path)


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
