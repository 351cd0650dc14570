"""Dataset readers: one module per source format. They yield Samples and Problems; no h5py here.

Modules, lowest first:

* :mod:`~gkdata.readers.archive`: tar archives (plain and ``.tar.gz``) read member by member
  through an index, the member-name checks shared with zips.
* :mod:`~gkdata.readers.common`: the source tree (a folder, zip or tar archives), size caps,
  safe image and text decoding, plain-decimal parsing, :class:`SampleError`, :class:`SampleRef`.
* :mod:`~gkdata.readers.base`: what a reader is (:class:`~gkdata.readers.base.DatasetReader`)
  and the reading of one sample's files with their provenance
  (:class:`~gkdata.readers.base.SampleFiles`).
* :mod:`~gkdata.readers.pcd`: Cornell's PCD point clouds -> depth images.
* :mod:`~gkdata.readers.cornell`: the Cornell reader (rectangles, object map / ``z.txt``,
  backgrounds).
* :mod:`~gkdata.readers.jacquard`: the Jacquard reader (``_grasps.txt``, mask and depths).

:func:`make_reader` picks the reader of a format name (:data:`FORMATS`).
"""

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
