"""The in-memory record of one dataset image: what a reader yields and what the store returns.

Conventions (../shared/CONVENTIONS.md): images are indexed ``[y, x]``; grasps are ``(N, 5)`` float32
rows ``(cx, cy, w, h, theta)`` in pixels and radians, theta in ``[-pi/2, pi/2)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Sample", "SourceFile", "Problem", "SEVERITIES"]

SEVERITIES = ("error", "warning")


@dataclass(frozen=True)
class Problem:
    """Something wrong found while reading a source file.

    ``severity`` is ``"error"`` when the sample could not be ingested at all (it is skipped) and
    ``"warning"`` when the sample was ingested without the faulty part (a dropped rectangle, say).
    ``line`` is 1-based, ``None`` when the problem concerns the whole file.
    """

    kind: str
    file: str
    message: str
    severity: str = "warning"
    line: int | None = None
    value: str | None = None
    key: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "severity": self.severity,
            "key": self.key,
            "file": self.file,
            "line": self.line,
            "value": self.value,
            "message": self.message,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Problem:
        return cls(
            kind=d["kind"],
            file=d["file"],
            message=d["message"],
            severity=d.get("severity", "warning"),
            line=d.get("line"),
            value=d.get("value"),
            key=d.get("key"),
        )

    def __str__(self) -> str:
        where = self.file + (f":{self.line}" if self.line is not None else "")
        val = f" (value {self.value!r})" if self.value is not None else ""
        return f"{where}: {self.kind}: {self.message}{val}"


@dataclass(frozen=True)
class SourceFile:
    """Provenance of one source file: its path relative to the dataset root, role, size and sha256."""

    role: str
    path: str
    sha256: str
    bytes: int


@dataclass
class Sample:
    """One image of a grasp dataset with its annotations.

    Attributes:
        key: unique sample key (Cornell ``pcd0100``; Jacquard ``<n>_<object-id>``).
        source: ``"cornell"`` or ``"jacquard"`` (or a derived store's source).
        object_id: the object's id, or None when unknown (Cornell without an object map).
        rgb: (H, W, 3) uint8, RGB channel order.
        depth: (H, W) float32 metres, NaN where invalid (Jacquard: the perfect depth).
        stereo_depth: (H, W) float32 metres, NaN where invalid (Jacquard only).
        mask: (H, W) uint8, 1 on the object, 0 elsewhere (Jacquard only).
        grasps: (N, 5) float32 positive grasps (cx, cy, w, h, theta).
        neg_grasps: (M, 5) float32 negative grasps (Cornell only), else None.
        background: name of the matching background frame (Cornell, when mapped).
        files: provenance of the source files the sample was read from.
        problems: what was wrong but did not stop the sample being ingested.
    """

    key: str
    source: str
    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None
    stereo_depth: np.ndarray | None = None
    mask: np.ndarray | None = None
    grasps: np.ndarray | None = None
    neg_grasps: np.ndarray | None = None
    object_id: str | None = None
    background: str | None = None
    files: list[SourceFile] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)

    @property
    def image_size(self) -> tuple[int, int] | None:
        """(width, height) of the RGB image, or None."""
        if self.rgb is None:
            return None
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])

    def __repr__(self) -> str:
        n = 0 if self.grasps is None else len(self.grasps)
        return f"Sample(key={self.key!r}, source={self.source!r}, object_id={self.object_id!r}, size={self.image_size}, grasps={n})"
