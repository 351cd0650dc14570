"""The representations of :mod:`gkdata.representations` on the torch side: LmRm through today's
decoder (:mod:`gknet.representations.lmrm`) and the oracle ceiling of every representation
(:mod:`gknet.representations.ceiling`)."""

from __future__ import annotations

from gknet.representations.ceiling import CeilingSample, representation_ceiling, samples_from_store

__all__ = ["CeilingSample", "representation_ceiling", "samples_from_store"]
