"""Deterministic dataset splits.

A sample's split comes from a hash of its object id (Jacquard / AJD, or Cornell with an object
map), so no object is ever in two splits; without an object id, from a hash of the sample key
(image-wise). The same id always lands in the same split, on every machine and in every run.
"""

from __future__ import annotations

import hashlib

__all__ = ["SPLITS", "DEFAULT_FRACTIONS", "split_of", "unit_hash", "kfold_of", "kfold_split", "kfold_keys"]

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
