"""GKNet's two dataset presets, and which one a store takes: the one table of the settings that
depend on the dataset alone (numpy-free, torch-free, so ``gkdata render-gt`` and every gknet
module read the same numbers).

From the paper's "Cornell Dataset" and "Jacquard Dataset" sections: Cornell images are
letterboxed to 256 x 256 with 18 orientation classes (bins of 10 degrees), Jacquard and the AJD to
512 x 512 with 36 (bins of 5 degrees); both use the output stride 4. A store whose source is
``cornell`` takes the ``cornell`` preset, every other store (Jacquard, AJD, a synthetic Jacquard)
``ajd``: :func:`preset_name_for_source`. gknet's decoder thresholds (``gknet.decode.PRESETS``),
``eval``'s default input size and training's per-preset defaults are built on this table.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DatasetPreset", "DATASET_PRESETS", "preset_name_for_source", "preset_for_source"]


@dataclass(frozen=True)
class DatasetPreset:
    """What a dataset fixes of the ground truth and the network input.

    Attributes:
        name: ``cornell`` or ``ajd``.
        num_classes: orientation classes C (bin width pi / C).
        input_size: side of the square network input, pixels.
        stride: output stride R of the heatmaps.
    """

    name: str
    num_classes: int
    input_size: int
    stride: int = 4


#: The presets by name.
DATASET_PRESETS: dict[str, DatasetPreset] = {
    "cornell": DatasetPreset("cornell", num_classes=18, input_size=256),
    "ajd": DatasetPreset("ajd", num_classes=36, input_size=512),
}


def preset_name_for_source(source: str) -> str:
    """``cornell`` for a store whose source is ``cornell``, ``ajd`` for any other."""
    return "cornell" if source == "cornell" else "ajd"


def preset_for_source(source: str) -> DatasetPreset:
    """The :class:`DatasetPreset` of a store whose source is ``source``."""
    return DATASET_PRESETS[preset_name_for_source(source)]
