"""Grasp keypoint representations (paper, "Grasp Keypoint Representation Study", Table eodgr):
what each encodes, its ground truth, its decoder and its rebuild rule, behind one interface
(:class:`~gkdata.representations.base.Representation`; numpy only, torch-free).

    base     the interface, the generalised collision-free mapping, oracle maps, the decoder
    corners  which corner is top-left (the orientation-class rule) for the three corner ones
    lmrm     LmRm: left-middle, right-middle (GKNet; gkdata.render's ground truth, bit for bit)
    tlbr     TlBr: top-left, bottom-right; slope from the class
    tlbrori  TlBrOri: TlBr plus a regressed orientation offset averaged over the two corners
    tlblbr   TlBlBr: three corners grouped as triplets
    lere     LeRe: edge points on the object's boundary (needs masks)
    targets  training targets (Gaussian heatmaps, padded keypoint arrays) of any of them
    stored   a whole store's ground truth of one representation (gkdata render-gt --representation)
"""

from __future__ import annotations

from gkdata.representations.base import (
    REASONS,
    Encoded,
    Keypoint,
    KeypointDecoded,
    MaskRequiredError,
    Representation,
    RepresentationError,
)
from gkdata.representations.lere import LeRe, mean_clearance
from gkdata.representations.lmrm import LmRm
from gkdata.representations.tlblbr import TlBlBr
from gkdata.representations.tlbr import TlBr
from gkdata.representations.tlbrori import TlBrOri

__all__ = [
    "REPRESENTATIONS",
    "get_representation",
    "Representation",
    "Keypoint",
    "Encoded",
    "KeypointDecoded",
    "RepresentationError",
    "MaskRequiredError",
    "REASONS",
    "LmRm",
    "TlBr",
    "TlBrOri",
    "TlBlBr",
    "LeRe",
    "mean_clearance",
]

#: the representations by name, in the paper's table order
REPRESENTATIONS: dict[str, type[Representation]] = {
    "tlblbr": TlBlBr,
    "tlbr": TlBr,
    "tlbrori": TlBrOri,
    "lere": LeRe,
    "lmrm": LmRm,
}


def get_representation(name: str, **kwargs: float) -> Representation:
    """The representation called ``name`` (:data:`REPRESENTATIONS`), built with ``kwargs``
    (LmRm / LeRe: ``tau_orient``; LeRe: ``margin``).

    Raises:
        RepresentationError: an unknown name (``kind`` ``unknown``).
    """
    if name not in REPRESENTATIONS:
        raise RepresentationError(
            f"unknown representation {name!r}; expected one of {', '.join(REPRESENTATIONS)}", kind="unknown"
        )
    return REPRESENTATIONS[name](**kwargs)  # type: ignore[arg-type]
