"""gkdata: Cornell and Jacquard grasp datasets in one HDF5 store; curation, ground truth, inspection.

Public API::

    import gkdata
    store = gkdata.open_store("cornell.h5")
    sample = store["pcd0100"]          # or store[0]
    sample.rgb, sample.depth, sample.grasps   # (H, W, 3) uint8, (H, W) float32 m, (N, 5) float32

gkdata never imports torch. h5py is imported by gkdata.store only, on first use of the store API.
"""

from __future__ import annotations

from typing import Any

from gkdata.sample import Problem, Sample

__version__ = "0.1.0"
__all__ = ["open_store", "Store", "Sample", "Problem", "__version__"]


def __getattr__(name: str) -> Any:
    if name in ("open_store", "Store", "StoreError"):
        from gkdata import store

        return getattr(store, name)
    raise AttributeError(f"module 'gkdata' has no attribute {name!r}")
