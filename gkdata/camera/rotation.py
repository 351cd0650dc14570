"""Rotation matrices <-> unit quaternions ``(x, y, z, w)`` (the order ROS writes them), numpy only.

A rotation matrix ``R`` maps vectors of the rotated frame to the reference frame (``v_ref = R v``),
as the grasp poses' matrices do (CONVENTIONS.md, "3-D grasp poses").
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["matrix_to_quaternion", "quaternion_to_matrix"]


def matrix_to_quaternion(rotation: npt.ArrayLike) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` ``(x, y, z, w)`` with
    ``w >= 0`` (``q`` and ``-q`` are the same rotation; this picks one). Shepperd's method: the
    largest of ``w, x, y, z`` is computed from the trace, the others from it, which stays accurate
    near half turns."""
    r = np.asarray(rotation, np.float64)
    shape = r.shape[:-2]
    m = r.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], 1)  # which of w, x, y, z is largest
    pick = np.argmax(diag, axis=1)
    q = np.empty((len(m), 4))  # (x, y, z, w)
    for i in range(len(m)):
        a = m[i]
        if pick[i] == 0:
            s = 2.0 * np.sqrt(max(1.0 + tr[i], 0.0))
            q[i] = [(a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s, 0.25 * s]
        elif pick[i] == 1:
            s = 2.0 * np.sqrt(max(1.0 + a[0, 0] - a[1, 1] - a[2, 2], 0.0))
            q[i] = [0.25 * s, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s, (a[2, 1] - a[1, 2]) / s]
        elif pick[i] == 2:
            s = 2.0 * np.sqrt(max(1.0 + a[1, 1] - a[0, 0] - a[2, 2], 0.0))
            q[i] = [(a[0, 1] + a[1, 0]) / s, 0.25 * s, (a[1, 2] + a[2, 1]) / s, (a[0, 2] - a[2, 0]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 + a[2, 2] - a[0, 0] - a[1, 1], 0.0))
            q[i] = [(a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, 0.25 * s, (a[1, 0] - a[0, 1]) / s]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(shape + (4,))


def quaternion_to_matrix(quaternion: npt.ArrayLike) -> np.ndarray:
    """Quaternions ``(..., 4)`` ``(x, y, z, w)`` (normalised here; must not be zero) -> rotation
    matrices ``(..., 3, 3)``."""
    q = np.asarray(quaternion, np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0) or not np.isfinite(q).all():
        raise ValueError(f"a quaternion must be finite and non-zero, got {q.tolist()}")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
