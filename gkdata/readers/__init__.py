"""Dataset readers: one module per source format. They yield Samples and Problems; no h5py here."""

from __future__ import annotations

from gkdata.readers.common import SampleError, SampleRef, SourceTree
from gkdata.readers.cornell import CornellReader
from gkdata.readers.jacquard import JacquardReader

__all__ = [
    "CornellReader",
    "JacquardReader",
    "SampleError",
    "SampleRef",
    "SourceTree",
    "make_reader",
    "FORMATS",
]

FORMATS = ("cornell", "jacquard")


def make_reader(fmt: str, root: str, *, object_map: str | None = None) -> CornellReader | JacquardReader:
    """The reader for ``fmt`` (``cornell`` or ``jacquard``) over ``root``."""
    if fmt == "cornell":
        return CornellReader(root, object_map=object_map)
    if fmt == "jacquard":
        if object_map is not None:
            raise ValueError(
                "--object-map applies to Cornell only (Jacquard object ids come from its folder names)"
            )
        return JacquardReader(root)
    raise ValueError(f"unknown dataset format {fmt!r}; expected one of {', '.join(FORMATS)}")
