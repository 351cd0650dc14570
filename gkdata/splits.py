"""Deterministic dataset splits.

A sample's split comes from a hash of its object id (Jacquard / AJD, or Cornell with an object
map), so no object is ever in two splits; without an object id, from a hash of the sample key
(image-wise). The same id always lands in the same split, on every machine and in every run.
"""

from __future__ import annotations

import hashlib

__all__ = ["SPLITS", "DEFAULT_FRACTIONS", "split_of", "unit_hash"]

SPLITS = ("train", "val", "test")
DEFAULT_FRACTIONS = (0.8, 0.1, 0.1)


def unit_hash(text: str) -> float:
    """A stable number in [0, 1) from a string (sha256)."""
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big") / 2**64


def split_of(key: str, object_id: str | None, fractions: tuple[float, float, float] = DEFAULT_FRACTIONS) -> str:
    """``train``, ``val`` or ``test`` for a sample (object-wise when it has an object id)."""
    if abs(sum(fractions) - 1) > 1e-9 or min(fractions) < 0:
        raise ValueError(f"split fractions must be non-negative and sum to 1, got {fractions}")
    u = unit_hash(f"object:{object_id}" if object_id is not None else f"key:{key}")
    if u < fractions[0]:
        return "train"
    if u < fractions[0] + fractions[1]:
        return "val"
    return "test"
