"""gkdata validate on a store whose metadata is damaged (issue 29, point 12): it names what is damaged
(the path in the file and what is wrong) instead of "not a readable HDF5 file (AttributeError:
'NoneType' object has no attribute 'dtype')"."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import pytest
from click.testing import CliRunner
from factories import write_jacquard

from gkcli.gkdata_cli import cli
from gkdata.ingest import IngestOptions, ingest
from gkdata.store import StoreError, describe_store, validate_store


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("damaged")
    write_jacquard(root / "src", 1, 2, size=32, seed=5)
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "s.h5")))
    return root / "s.h5"


def _damaged(store: Path, tmp_path: Path) -> tuple[Path, str, str]:
    """A copy of ``store`` whose first sample's grasps dataset is replaced by a link to nothing and
    whose index keys by a link into a file that does not exist (h5py hands out None for both)."""
    bad = tmp_path / "bad.h5"
    shutil.copy(store, bad)
    with h5py.File(bad, "a") as h:
        key = sorted(h["samples"].keys())[0]
        grasps = f"/samples/{key}/grasps"
        del h[grasps]
        h[grasps] = h5py.SoftLink(f"/samples/{key}/gone")
        keys = "/index/keys"
        del h[keys]
        h[keys] = h5py.ExternalLink("no-such-file.h5", "/keys")
    return bad, grasps, keys


def test_validate_names_each_damaged_path(store: Path, tmp_path: Path) -> None:
    assert validate_store(store) == []
    bad, grasps, keys = _damaged(store, tmp_path)
    errors = validate_store(bad)
    assert f"{bad}: {grasps}: a link to '{grasps.rsplit('/', 1)[0]}/gone', which does not exist" in errors
    assert f"{bad}: {keys}: a link to '/keys' in the file 'no-such-file.h5', which cannot be opened" in errors
    assert not any("NoneType" in e for e in errors)
    with pytest.raises(StoreError, match=r"damaged metadata: /index/keys: a link to '/keys'"):
        describe_store(bad)


def test_cli_validate_reports_the_damage_in_lines_not_a_traceback(store: Path, tmp_path: Path) -> None:
    bad, grasps, keys = _damaged(store, tmp_path)
    r = CliRunner().invoke(cli, ["validate", str(bad)])
    assert r.exit_code == 1, r.output
    assert f"{grasps}: a link to" in r.output and f"{keys}: a link to" in r.output
    assert "Traceback" not in r.output and "not a readable HDF5 file" not in r.output
    # a file that is no HDF5 at all is still that one line
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5" * 100)
    with pytest.raises(StoreError, match="not a readable HDF5 file"):
        validate_store(junk)
