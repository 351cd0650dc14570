"""What ``gkdata synth`` generates: its options, one image's ground truth, the names it uses."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

DEFECTS = ("one_sided", "implausible", "sparse", "orientation_dependent")
OBJECT_KINDS = ("box", "cylinder", "l_shape", "t_shape", "mug", "tool")
MANIFEST_VERSION = "1.0"
#: the manifest's version when per-grasp defects are planted (1.1 adds grasp_defect_rate and the
#: images' grasp_defects / missing_grasps; without them a manifest stays 1.0, byte for byte)
MANIFEST_VERSION_GRASP_DEFECTS = "1.1"

#: How the files are encoded (:mod:`gkdata.synth.files`).
COMPRESSIONS = ("format", "none")


@dataclass(frozen=True)
class SynthOptions:
    """What to generate.

    Args:
        fmt: ``cornell`` or ``jacquard``.
        n: number of images.
        out: output folder (created; must be empty or absent).
        seed: random seed; the same seed gives the same files.
        size: Jacquard image size in pixels (Cornell is always 640 x 480, the format's size).
        views: views (poses) per object.
        defect_fraction: Jacquard share of images planted with one of the four defects.
        max_opening: gripper's maximum opening, as a fraction of the image width.
        compression: ``format`` writes PNGs deflated and depth TIFFs LZW-compressed, as the real
            files are; ``none`` writes stored PNGs and uncompressed TIFFs (valid files of the same
            formats, the readers take them unchanged; Jacquard: ~7x the disk, under half the time to write).
        grasp_defect_rate: Jacquard share of grasp lines planted with a per-grasp defect
            (:func:`gkdata.synth.defects.plant_grasp_defects`); 0 plants none and leaves every
            file and the manifest as they were without the option.
    """

    fmt: str
    n: int
    out: str
    seed: int = 0
    size: int = 1024
    views: int = 5
    defect_fraction: float = 0.3
    max_opening: float = 0.2
    compression: str = "format"
    grasp_defect_rate: float = 0.0


@dataclass
class SynthImage:
    """One generated image and its ground truth (what the readers must give back)."""

    key: str
    object_id: str
    kind: str
    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    grasps: np.ndarray
    neg_grasps: np.ndarray
    defect: str | None = None
    stereo_depth: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)
