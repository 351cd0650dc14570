"""Synthetic grasp datasets written in the real on-disk formats (Cornell, Jacquard).

Scenes are procedural objects seen from above on a table plane: boxes, cylinders, L and T shapes,
mugs with handles and thin tools, several views (poses) per object. Each scene has a height map
(metres above the table) from which the depth, the mask and the shading of the RGB image all
follow, so they agree with each other. The depth is the table and object seen through each
dataset's real camera, tilted as in every real sample (``jacquard_depth``, ``cornell_points``).

Grasps are analytic and physically meaningful. A candidate (centre, angle) is kept when:
- the line through it along the opening axis crosses the object in one contiguous segment;
- the surface normals at both contact points lie within a friction cone around that axis
  (antipodal);
- both jaw rectangles, just outside the contacts, are free of the object;
- the opening (the segment plus a clearance on each side) is within the gripper's maximum.
Jacquard images carry many grasps, with jaw-size repeats like the real files; Cornell frames a
few positives and negatives (candidates that fail a test).

A chosen fraction of Jacquard images is deliberately defective in the paper's four ways (section
"Jacquard Dataset"): one-sided, implausible, sparse, orientation-dependent. Each is recorded in
``manifest.json``, so the AJD filter and the review queue have real work and a known answer.
With ``grasp_defect_rate`` (``--grasp-defects``) single grasp lines are planted too: moved off
the object, turned 90 degrees, opening shrunk, degenerate, repeated exactly or nearly, removed;
each recorded per image (``grasp_defects``, ``missing_grasps``) for ``gkdata check-grasps``.

Everything is deterministic for a seed. This package never imports the readers; the round-trip
tests do.

The modules, in the order the work flows (each imports only those above it)::

    options    SynthOptions, SynthImage (one image's truth), DEFECTS, OBJECT_KINDS, COMPRESSIONS
    shapes     the procedural objects: mask and height map of one object kind at a random pose
    grasps     the antipodal grasp sampler on a mask (vectorised over candidates)
    cameras    Jacquard's tilted z depth and quantised stereo depth, Cornell's range and noise
    scenes     the tables (Jacquard floor, Cornell board), shading, one scene (make_scene)
    defects    the paper's four annotation failures, and per-grasp defects, planted in Jacquard images
    text       format_rows: number rows as text by array arithmetic (the PCD files)
    files      PNG / depth TIFF encoding as the real files are encoded
    jacquard   the Jacquard writer: five files per image, grasp lines with jaw-size repeats
    cornell    the Cornell writer: image, rectangles, point cloud; backgrounds and object maps
    dataset    synth_dataset: the whole tree, never half-written, in one or several processes
"""

from __future__ import annotations

from .cameras import (
    CAMERA_NOISE_RGB,
    CORNELL_CAMERA,
    JACQUARD_CAMERA_DISTANCE,
    JACQUARD_TABLE_INV_DEPTH,
    STEREO_HOLE_SEEDS_TABLE,
    STEREO_HOLES_NEAR,
    STEREO_STEP,
    cornell_points,
    jacquard_depth,
)
from .cornell import CORNELL_BACKGROUNDS
from .dataset import WRITE_THREADS, synth_dataset
from .defects import GRASP_DEFECTS, plant_grasp_defects
from .options import COMPRESSIONS, DEFECTS, MANIFEST_VERSION, OBJECT_KINDS, SynthImage, SynthOptions
from .scenes import JACQUARD_LIGHT, make_scene
from .text import format_rows

__all__ = [
    "SynthOptions",
    "SynthImage",
    "make_scene",
    "jacquard_depth",
    "cornell_points",
    "synth_dataset",
    "format_rows",
    "DEFECTS",
    "GRASP_DEFECTS",
    "plant_grasp_defects",
    "OBJECT_KINDS",
    "COMPRESSIONS",
    "MANIFEST_VERSION",
    "CAMERA_NOISE_RGB",
    "CORNELL_CAMERA",
    "CORNELL_BACKGROUNDS",
    "JACQUARD_CAMERA_DISTANCE",
    "JACQUARD_LIGHT",
    "JACQUARD_TABLE_INV_DEPTH",
    "STEREO_HOLE_SEEDS_TABLE",
    "STEREO_HOLES_NEAR",
    "STEREO_STEP",
    "WRITE_THREADS",
]
