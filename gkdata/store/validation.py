"""What a store file holds and whether it is sound: :func:`describe_store` (its layout as a JSON
document) and :func:`validate_store` (that document against ``store.schema.json``, then every
sample decoded and checked)."""

from __future__ import annotations

import json
import os
from typing import Any

import h5py
import numpy as np

from gkdata.store.format import ARRAYS, GRASP_ARRAYS, IMAGE_ARRAYS, StoreError
from gkdata.store.reading import Store


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    elif isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


def _why(exc: BaseException) -> str:
    from gkdata.inputs import excerpt

    text = str(exc).strip() or "no message"
    return f"{type(exc).__name__}: {text if len(text) <= 200 else excerpt(text, 200)}"


def _describe(path: str | os.PathLike[str]) -> tuple[dict[str, Any], list[str]]:
    """The layout document of :func:`describe_store`, and what could not be described: one line
    per damaged object or attribute, naming its path in the file and what is wrong (a link that
    points to nothing, an object header or attribute h5py cannot read). The damaged parts are left
    out of the document. StoreError when the file cannot be opened as HDF5 at all."""
    damaged: list[str] = []

    def attrs_of(obj: h5py.HLObject, where: str) -> dict[str, Any]:
        out: dict[str, Any] = {}
        try:
            names = list(obj.attrs.keys())
        except Exception as exc:  # h5py raises many kinds on damaged metadata
            damaged.append(f"{where}: its attributes cannot be listed ({_why(exc)})")
            return out
        for k in names:
            try:
                out[k] = _plain(obj.attrs[k])
            except Exception as exc:
                damaged.append(f"{where}: attribute {k!r} cannot be read ({_why(exc)})")
        return out

    def ds_of(ds: h5py.Dataset, where: str) -> dict[str, Any]:
        dt = ds.dtype
        kind = "string" if h5py.check_string_dtype(dt) is not None else dt.str.lstrip("<>|=")
        return {"dtype": kind, "shape": list(ds.shape), "attrs": attrs_of(ds, where)}

    def group_of(g: h5py.Group, where: str) -> dict[str, Any]:
        d: dict[str, Any] = {"attrs": attrs_of(g, where), "groups": {}, "datasets": {}}
        try:
            names = list(g.keys())
        except Exception as exc:
            damaged.append(f"{where}: its members cannot be listed ({_why(exc)})")
            return d
        for name in names:
            p = f"{where.rstrip('/')}/{name}"
            try:
                obj = g.get(name)
                if obj is None:  # h5py hands out None for a link whose target is missing
                    link = g.get(name, getlink=True)
                    if isinstance(link, h5py.SoftLink):
                        what = f"a link to {link.path!r}, which does not exist"
                    elif isinstance(link, h5py.ExternalLink):
                        what = (
                            f"a link to {link.path!r} in the file {link.filename!r}, which cannot be opened"
                        )
                    else:
                        what = "an entry that points to no object"
                    damaged.append(f"{p}: {what}")
                elif isinstance(obj, h5py.Group):
                    d["groups"][name] = group_of(obj, p)
                elif isinstance(obj, h5py.Dataset):
                    d["datasets"][name] = ds_of(obj, p)
                else:
                    damaged.append(f"{p}: neither a group nor a dataset ({type(obj).__name__})")
            except Exception as exc:
                damaged.append(f"{p}: cannot be read ({_why(exc)})")
        return d

    try:
        h = h5py.File(path, "r")
    except Exception as exc:
        raise StoreError(f"{path}: not a readable HDF5 file ({_why(exc)})") from None
    try:
        return group_of(h, "/"), damaged
    finally:
        try:
            h.close()
        except Exception:  # pragma: no cover - closing a damaged file
            pass


def describe_store(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A JSON-like description of the file's layout (groups, datasets with dtype and shape,
    attributes), the document that :func:`validate_store` checks against the schema. StoreError
    for a file that is not HDF5, or whose metadata is damaged (naming the first damaged object or
    attribute by its path in the file and what is wrong)."""
    doc, damaged = _describe(path)
    if damaged:
        more = f" (and {len(damaged) - 1} more)" if len(damaged) > 1 else ""
        raise StoreError(f"{path}: damaged metadata: {damaged[0]}{more}")
    return doc


def validate_store(path: str | os.PathLike[str], *, check_data: bool = True) -> list[str]:
    """Errors found in a store file (empty list: valid).

    Checks the layout against ``schemas/store.schema.json`` and, with ``check_data``, what a
    schema cannot say: the index matches the sample groups, every array of every sample decodes
    (each chunk is inflated: a damaged chunk is named by sample and array), image arrays of one
    sample agree in size, grasp arrays are finite with positive sizes and normalised angles, and
    the JSON attributes parse (the samples' and the ingest report's; the ingest's problem list),
    every array holds numbers (not a string dataset). Damaged metadata (a link to nothing, an object header or attribute
    h5py cannot read) is one error per damaged path, named. Raises StoreError only when the file
    is no HDF5 file at all.
    """
    from gkdata.schemas import load_schema, validate

    doc, damaged = _describe(path)
    errors = [f"{path}: {d}" for d in damaged]
    errors += [f"{path}: {e}" for e in validate(doc, load_schema("store"))]
    if not check_data or any("/groups/index" in e or "/groups/samples:" in e for e in errors):
        return errors
    try:
        store = Store(path)
        keys = store.keys
    except StoreError as exc:
        return errors + [str(exc)]
    for what in ("ingest_report", "problems"):  # the JSON records of /ingest (a garbage report, say)
        try:
            getattr(store, what)
        except StoreError as exc:
            errors.append(str(exc))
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
    for name in list(arrays):
        a = arrays[name]
        if a is not None and (not isinstance(a, np.ndarray) or a.dtype.kind not in "biuf" or a.ndim < 1):
            if isinstance(a, np.ndarray):
                kind = f"a {a.dtype} array of shape {a.shape}"
            else:
                kind = "a string dataset" if isinstance(a, (bytes, str)) else f"a {type(a).__name__}"
            errors.append(f"{where}/{name}: is {kind}, not an array of numbers")
            arrays[name] = None  # the checks below are about arrays of numbers
    shapes = {
        name: tuple(a.shape[:2])
        for name, a in arrays.items()
        if name in IMAGE_ARRAYS and a is not None and a.ndim >= 2
    }
    for name in IMAGE_ARRAYS:
        a = arrays.get(name)
        if a is not None and a.ndim < 2:
            errors.append(f"{where}/{name}: shape {a.shape}, not an image (H, W[, C])")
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
