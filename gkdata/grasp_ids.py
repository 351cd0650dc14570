"""Content ids of grasps: a grasp's name that survives re-ingest and reordering.

A grasp is named by what it is, never by its position in the list alone:

    q  = rint(float64(v) * scale)  for (v, scale) in ((x, 100), (y, 100), (theta, 10**4),
                                                      (w, 100), (h, 100))
    id = sha1(utf8(key) + b"|" + q as 5 little-endian int64)[:12 hex digits]

where ``key`` is the sample key and ``x, y, w, h, theta`` the stored float32 values of the grasp
(CONVENTIONS.md: pixels; theta normalised to ``[-pi/2, pi/2)``, radians), so x, y, w, h count
in steps of 0.01 px and theta in steps of 1e-4 rad (``rint``: IEEE round half to even). The
steps make the id blind to float noise below them (a re-ingest from the same files gives
bit-identical float32 values anyway). Two grasps of one image whose quantised values are all
equal (an exact repeat) share the digest; the second, third... occurrence in stored order gets
``~2``, ``~3``... appended, so every grasp of an image has a distinct id and, the repeats being
identical, it does not matter which one carries which suffix.

Ids are per image (the key is part of the digest): the same rectangle in two images has two ids.
A grasp whose values change (a resize, a correction) gets a new id; what it came from is recorded
where the change is made. ``GRASP_ID_VERSION`` names this definition; a change to it is a new
version, and data that stores ids stores the version with them.
"""

from __future__ import annotations

import hashlib

import numpy as np

__all__ = ["GRASP_ID_VERSION", "GRASP_ID_LENGTH", "grasp_ids", "grasp_id_bytes"]

GRASP_ID_VERSION = "1"
#: hex digits of the sha1 digest kept (48 bits: a collision among the ~100 grasps of an image has
#: a probability of about 2e-11)
GRASP_ID_LENGTH = 12


#: the quantisation steps' inverses, in the hashed order (x, y, theta, w, h)
_SCALE = np.array([100.0, 100.0, 1e4, 100.0, 100.0])


def grasp_id_bytes(key: str, grasps: np.ndarray) -> list[bytes]:
    """The bytes hashed for every grasp of sample ``key`` (module docstring): ``(N, 5)``
    ``(cx, cy, w, h, theta)`` in, one ``key|`` + 40-byte string per grasp out."""
    v = np.asarray(grasps, np.float32).reshape(-1, 5).astype(np.float64)[:, [0, 1, 4, 2, 3]]
    q = np.rint(v * _SCALE).astype("<i8")
    head = key.encode() + b"|"
    return [head + row for row in map(bytes, q)]


def grasp_ids(key: str, grasps: np.ndarray) -> list[str]:
    """The content id of every grasp of one image, in stored order (module docstring).

    Args:
        key: the sample key (``pcd0100``, ``0_1a9f...``).
        grasps: (N, 5) float32 ``(cx, cy, w, h, theta)``, pixels and radians.

    Returns:
        N distinct strings: 12 hex digits, with ``~k`` appended to the k-th exact repeat (k >= 2).
    """
    seen: dict[str, int] = {}
    out = []
    for data in grasp_id_bytes(key, grasps):
        digest = hashlib.sha1(data).hexdigest()[:GRASP_ID_LENGTH]
        k = seen.get(digest, 0) + 1
        seen[digest] = k
        out.append(digest if k == 1 else f"{digest}~{k}")
    return out
