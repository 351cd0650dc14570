from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def samples_root() -> Path | None:
    """The real samples: $GKDATA_SAMPLES, else ../shared/data beside the repository."""
    env = os.environ.get("GKDATA_SAMPLES")
    p = Path(env) if env else REPO.parent / "shared" / "data"
    return p if (p / "cornell").is_dir() and (p / "jacquard").is_dir() else None


@pytest.fixture(scope="session")
def samples() -> Path:
    root = samples_root()
    if root is None:
        pytest.skip("real samples not found: set GKDATA_SAMPLES or put shared/data beside the repository")
    return root
