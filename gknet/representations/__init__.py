"""The representations of :mod:`gkdata.representations` on the torch side: LmRm through today's
code (:mod:`gknet.representations.lmrm`), every representation's heads and loss terms
(:mod:`gknet.representations.losses`) and its oracle ceiling (:mod:`gknet.representations.ceiling`)."""

from __future__ import annotations

from gknet.representations.ceiling import CeilingSample, representation_ceiling, samples_from_store

__all__ = ["CeilingSample", "representation_ceiling", "samples_from_store"]
