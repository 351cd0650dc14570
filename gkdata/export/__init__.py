"""Exports: a store written back as a dataset folder that other programs read as it is.

``gkdata export STORE -o DIR --format jacquard|cornell|gknet-coco|gknet-cornell`` (:func:`export`):

- ``jacquard``: Jacquard's own folders and files, what GG-CNN, GR-ConvNet and their forks load;
- ``cornell``: the Cornell download's layout (frames, corner files, ``z.txt``, backgrounds);
- ``gknet-coco``: the GKNet release's COCO layout of the AJD (RG-D PNGs, one annotation per grasp,
  the orientation class as its category), split object-wise as gknet trains;
- ``gknet-cornell``: the GKNet release's Cornell layout (``Cornell/rgd_5_5_5_corner_p_full/data``:
  RG-D PNGs, one ``cls xmin ymin xmax ymax angle`` line per grasp, split files), as its own
  Cornell loader reads it.

Every export is written into a hidden sibling of DIR and renamed when complete (never a
half-written folder), and ingesting a ``jacquard`` or ``cornell`` export gives back the store's
keys, object ids, arrays and grasps (grasps to the text files' float32 precision; tested).

The package, by job::

    writer      ExportOptions, ExportError, choosing the samples, the staged folder, the report
    exporter    export(): a format's writer over the chosen samples, published when complete
    jacquard    the jacquard format
    cornell     the cornell format
    gknet_coco  the gknet-coco format, and read_gknet_coco to read one back
    gknet_cornell  the gknet-cornell format, and read_gknet_cornell to read one back
"""

from __future__ import annotations

from gkdata.export.exporter import export
from gkdata.export.gknet_coco import read_gknet_coco
from gkdata.export.gknet_cornell import read_gknet_cornell
from gkdata.export.writer import FORMATS, REPORT_FILE, ExportError, ExportOptions, printed_report

__all__ = [
    "FORMATS",
    "REPORT_FILE",
    "ExportError",
    "ExportOptions",
    "export",
    "read_gknet_coco",
    "read_gknet_cornell",
    "printed_report",
]
