"""Deterministic dataset splits.

A sample's split comes from a hash of its object id (Jacquard / AJD, or Cornell with an object
map), so no object is ever in two splits; without an object id, from a hash of the sample key
(image-wise). The same id always lands in the same split, on every machine and in every run.

A split can also be given (:func:`read_split_file`, ``--split-file FILE`` of ``gknet train``,
``gknet cv`` and ``gknet eval``), so a peer's split is reproduced exactly. The accepted forms
(``schemas/split-file.schema.json`` for the JSON ones):

* **parts**: a JSON object with one or more of ``"train"``, ``"val"``, ``"test"``, each a list of
  sample keys. A part given is used exactly, in the file's order. ``train`` left out: every store
  key in no other part (store order). ``val`` or ``test`` left out: empty (no val: ``best.pt`` is
  the last epoch). With ``train`` given, store keys in no part are not used (counted).
* **folds**: a JSON object ``{"folds": [[keys], [keys], ...]}``, at least two non-empty folds. Fold
  ``i``'s test part is ``folds[i]``; the keys of the other folds are its training keys, of which a
  hashed 10 % is its val part (:func:`kfold_split`'s rule: by key, or by object for object-wise
  folds). Store keys in no fold are not used (counted).
* **test list**: any other text: one key a line, the test part (surrounding spaces stripped; empty
  lines and lines starting with ``#`` skipped); train is every other store key, val empty.

Every key must be a store key (unknown ones are named, the first five and the count) and may be
in one part (or fold) only, once. The file is read through :func:`gkdata.inputs.read_text` (at
most ``TEXT_CAPS["keys"]``, 64 MB); its record (:func:`read_split_file`) holds the path, the
sha256 of its UTF-8 text (a byte-order mark left out) and the lists, and is what ``config.json``
and ``cv.json`` keep.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Sequence
from typing import Any

__all__ = [
    "SPLITS",
    "DEFAULT_FRACTIONS",
    "split_of",
    "unit_hash",
    "kfold_of",
    "kfold_split",
    "kfold_keys",
    "SplitFileError",
    "SPLIT_FILE_FORMS",
    "read_split_file",
    "check_split_record",
    "split_file_parts",
    "split_kind",
    "describe_split",
]

SPLITS = ("train", "val", "test")
DEFAULT_FRACTIONS = (0.8, 0.1, 0.1)


def unit_hash(text: str) -> float:
    """A stable number in [0, 1) from a string (sha256)."""
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big") / 2**64


def split_of(
    key: str, object_id: str | None, fractions: tuple[float, float, float] = DEFAULT_FRACTIONS
) -> str:
    """``train``, ``val`` or ``test`` for a sample (object-wise when it has an object id)."""
    if abs(sum(fractions) - 1) > 1e-9 or min(fractions) < 0:
        raise ValueError(f"split fractions must be non-negative and sum to 1, got {fractions}")
    u = unit_hash(f"object:{object_id}" if object_id is not None else f"key:{key}")
    if u < fractions[0]:
        return "train"
    if u < fractions[0] + fractions[1]:
        return "val"
    return "test"


def kfold_of(key: str, object_id: str | None, k: int, *, object_wise: bool) -> int:
    """The fold (0 .. k-1) of a sample for k-fold cross-validation (Cornell's protocol).

    Image-wise: from a hash of the key; object-wise: from a hash of the object id, so every view
    of an object lands in one fold (needs an object id: Cornell with an object map)."""
    if k < 2:
        raise ValueError(f"k-fold needs k >= 2, got {k}")
    if object_wise and object_id is None:
        raise ValueError(f"{key}: object-wise folds need an object id (ingest Cornell with --object-map)")
    u = unit_hash(f"fold:object:{object_id}" if object_wise else f"fold:key:{key}")
    return min(int(u * k), k - 1)


def kfold_split(
    key: str, object_id: str | None, k: int, fold: int, *, object_wise: bool, val_fraction: float = 0.1
) -> str:
    """``test`` for the samples of fold ``fold``; of the others, ``val`` for a hashed
    ``val_fraction`` (by object when object-wise, so val objects are not trained on either) and
    ``train`` for the rest. Checkpoints are chosen on ``val``, never on the test fold."""
    if not 0 <= fold < k:
        raise ValueError(f"fold must be in 0 .. {k - 1}, got {fold}")
    if kfold_of(key, object_id, k, object_wise=object_wise) == fold:
        return "test"
    u = unit_hash(f"kval:object:{object_id}" if object_wise else f"kval:key:{key}")
    return "val" if u < val_fraction else "train"


def kfold_keys(
    keys_and_objects: list[tuple[str, str | None]],
    k: int,
    fold: int,
    *,
    object_wise: bool,
    val_fraction: float = 0.1,
) -> dict[str, list[str]]:
    """``{"train": [...], "val": [...], "test": [...]}`` keys (input order) of one fold."""
    out: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for key, obj in keys_and_objects:
        out[kfold_split(key, obj, k, fold, object_wise=object_wise, val_fraction=val_fraction)].append(key)
    return out


# --------------------------------------------------------------------------------------------
# a split given in a file
# --------------------------------------------------------------------------------------------

#: the forms of a split file (module docstring)
SPLIT_FILE_FORMS = ("parts", "folds", "test-list")

#: unknown keys named in an error message before "... and N more"
_NAMED = 5


class SplitFileError(ValueError):
    """A split file that cannot be used; ``kind``: ``unreadable`` (as :mod:`gkdata.inputs` says
    why), ``form`` (not one of the accepted forms), ``unknown_keys``, ``duplicate``, ``empty``."""

    def __init__(self, message: str, *, kind: str) -> None:
        super().__init__(message)
        self.kind = kind


def _key_list(value: Any, where: str, path: str) -> list[str]:
    from gkdata.inputs import excerpt

    if not isinstance(value, list):
        raise SplitFileError(
            f"{path}: {where} must be a list of sample keys, got {type(value).__name__} {excerpt(value)}",
            kind="form",
        )
    for i, k in enumerate(value):
        if not isinstance(k, str) or not k:
            raise SplitFileError(
                f"{path}: {where}[{i}] must be a sample key (a non-empty string), got {excerpt(k)}",
                kind="form",
            )
    return list(value)


def _parse(text: str, path: str) -> dict[str, Any]:
    """The lists of a split file's text: ``{"form", "train", "val", "test", "folds"}`` (None: not given)."""
    from gkdata.inputs import excerpt

    rec: dict[str, Any] = {"form": "", "train": None, "val": None, "test": None, "folds": None}
    head = text.lstrip()
    if head.startswith(("{", "[")):
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SplitFileError(
                f"{path}:{exc.lineno}:{exc.colno}: the split file is not valid JSON ({exc.msg})", kind="form"
            ) from None
        except RecursionError:
            raise SplitFileError(f"{path}: the split file nests too deeply to read", kind="form") from None
        if not isinstance(doc, dict):
            raise SplitFileError(
                f'{path}: a JSON split file must be an object, {{"train": [...], "val": [...], "test": '
                f'[...]}} or {{"folds": [[...], ...]}}; got a {type(doc).__name__}',
                kind="form",
            )
        if "folds" in doc:
            extra = sorted(set(doc) - {"folds"})
            if extra:
                raise SplitFileError(
                    f'{path}: a fold file holds only "folds"; also found {", ".join(map(repr, extra[:5]))}',
                    kind="form",
                )
            folds = doc["folds"]
            if not isinstance(folds, list) or len(folds) < 2:
                raise SplitFileError(
                    f'{path}: "folds" must be a list of at least two lists of keys, got {excerpt(folds)}',
                    kind="form",
                )
            rec["folds"] = [_key_list(f, f"folds[{i}]", path) for i, f in enumerate(folds)]
            empty = [i for i, f in enumerate(rec["folds"]) if not f]
            if empty:
                raise SplitFileError(f"{path}: fold {empty[0]} holds no keys", kind="empty")
            rec["form"] = "folds"
            return rec
        unknown = sorted(set(doc) - set(SPLITS))
        if unknown or not doc:
            raise SplitFileError(
                f"{path}: a split file's members are train, val and test (or folds alone); "
                + (f"unknown: {', '.join(map(repr, unknown[:5]))}" if unknown else "it has none"),
                kind="form",
            )
        for part in SPLITS:
            if part in doc:
                rec[part] = _key_list(doc[part], f'"{part}"', path)
        rec["form"] = "parts"
        return rec
    keys = []
    for n, line in enumerate(text.splitlines(), 1):
        k = line.strip()
        if not k or k.startswith("#"):
            continue
        if any(c.isspace() for c in k):
            raise SplitFileError(
                f"{path}:{n}: {excerpt(k)} holds a space; a key list holds one key a line", kind="form"
            )
        keys.append(k)
    if not keys:
        raise SplitFileError(f"{path}: the key list holds no keys", kind="empty")
    rec["test"], rec["form"] = keys, "test-list"
    return rec


def _named(keys: Sequence[str]) -> str:
    shown = ", ".join(repr(k) for k in keys[:_NAMED])
    return shown + (f" ... and {len(keys) - _NAMED} more" if len(keys) > _NAMED else "")


def check_split_record(rec: dict[str, Any], store_keys: Iterable[str], store: str = "the store") -> None:
    """Refuse a split record (:func:`read_split_file`) whose keys are not all ``store_keys``, or
    with a key in two parts (folds) or twice in one.

    Raises:
        SplitFileError: kind ``unknown_keys`` (the first five named, and the count) or ``duplicate``.
    """
    path = rec.get("path", "split file")
    lists = (
        [(f"fold {i}", f) for i, f in enumerate(rec["folds"])]
        if rec["form"] == "folds"
        else [(p, rec[p]) for p in SPLITS if rec.get(p) is not None]
    )
    where: dict[str, str] = {}
    for name, keys in lists:
        for k in keys:
            if k in where:
                both = f"twice in {name}" if where[k] == name else f"in both {where[k]} and {name}"
                raise SplitFileError(
                    f"{path}: key {k!r} is {both}; a key belongs to one part only", kind="duplicate"
                )
            where[k] = name
    known = set(store_keys)
    unknown = [k for _, keys in lists for k in keys if k not in known]
    if unknown:
        raise SplitFileError(
            f"{path}: {len(unknown)} of its {len(where)} keys are not samples of {store}: {_named(unknown)}",
            kind="unknown_keys",
        )


def read_split_file(
    path: str | os.PathLike[str], store_keys: Iterable[str] | None = None, store: str = "the store"
) -> dict[str, Any]:
    """The record of a split file (module docstring): ``{"path", "sha256", "form", "train", "val",
    "test", "folds"}``, the lists as the file gives them (None: a part or the folds not given).

    ``store_keys``: checked against them (:func:`check_split_record`) when given.

    Raises:
        SplitFileError: the file cannot be read (kind ``unreadable``), is none of the forms, names
            unknown keys or a key twice.
    """
    from gkdata.inputs import TEXT_CAPS, InputError, read_text

    try:
        text = read_text(path, TEXT_CAPS["keys"], what="split file")
    except InputError as exc:
        raise SplitFileError(str(exc), kind="unreadable") from None
    rec = {
        "path": os.fspath(path),
        "sha256": hashlib.sha256(text.encode()).hexdigest(),
        **_parse(text, os.fspath(path)),
    }
    if store_keys is not None:
        check_split_record(rec, store_keys, store)
    return rec


def split_file_parts(
    rec: dict[str, Any],
    keys_and_objects: Sequence[tuple[str, str | None]],
    *,
    fold: int | None = None,
    object_wise: bool = False,
    val_fraction: float = 0.1,
) -> dict[str, list[str]]:
    """``{"train", "val", "test", "unused"}`` keys of a split record on a store whose keys and
    object ids are ``keys_and_objects`` (store order): the rules of the module docstring.
    ``fold``: which fold is the test part (a fold file; required there, refused otherwise).

    Raises:
        SplitFileError: a fold asked of a parts file or none of a fold file, a fold out of range.
    """
    path = rec.get("path", "split file")
    order = [k for k, _ in keys_and_objects]
    if rec["form"] == "folds":
        folds = rec["folds"]
        if fold is None or not 0 <= fold < len(folds):
            raise SplitFileError(
                f"{path}: holds {len(folds)} folds; the fold held out must be 0 .. {len(folds) - 1}, got {fold}",
                kind="form",
            )
        objects = dict(keys_and_objects)
        test = list(folds[fold])
        rest = [k for i, f in enumerate(folds) if i != fold for k in f]
        val, train = [], []
        for k in rest:
            o = objects.get(k)
            h = f"kval:object:{o}" if object_wise and o is not None else f"kval:key:{k}"
            (val if unit_hash(h) < val_fraction else train).append(k)
        named = {k for f in folds for k in f}
        return {"train": train, "val": val, "test": test, "unused": [k for k in order if k not in named]}
    if fold is not None:
        raise SplitFileError(f"{path}: a fold was asked ({fold}) but the file gives no folds", kind="form")
    val, test = list(rec.get("val") or []), list(rec.get("test") or [])
    if rec.get("train") is not None:
        train = list(rec["train"])
    else:
        taken = set(val) | set(test)
        train = [k for k in order if k not in taken]
    named = set(train) | set(val) | set(test)
    return {"train": train, "val": val, "test": test, "unused": [k for k in order if k not in named]}


def split_kind(parts: Sequence[Sequence[str]], objects: dict[str, str | None]) -> str:
    """``object`` when the parts (or folds) are object-wise: every key has an object id, no object
    is in two parts, and some object has several images (else the split is image-wise, however it
    was drawn); ``image`` otherwise."""
    owner: dict[str, int] = {}
    seen: dict[str, int] = {}
    for i, keys in enumerate(parts):
        for k in keys:
            o = objects.get(k)
            if o is None:
                return "image"
            if owner.setdefault(o, i) != i:
                return "image"
            seen[o] = seen.get(o, 0) + 1
    return "object" if any(n > 1 for n in seen.values()) else "image"


def describe_split(rec: dict[str, Any], parts: dict[str, list[str]], fold: int | None = None) -> str:
    """``split: FILE (train 80 / val 9 / test 10)``: the file as given, the part sizes (of fold
    ``fold`` of a fold file) and the store keys in no part."""
    head = f"fold {fold} of {len(rec['folds'])}: " if rec["form"] == "folds" and fold is not None else ""
    unused = f"; {len(parts['unused'])} store keys in no part, not used" if parts.get("unused") else ""
    return (
        f"split: {rec['path']} ({head}train {len(parts['train'])} / val {len(parts['val'])} / "
        f"test {len(parts['test'])}){unused}"
    )
