"""gkdata info on a store with damaged metadata: it prints what it can read, names the first damaged
path in one error line (as gkdata validate words it) and exits 3; a sound store is unchanged."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import pytest
from click.testing import CliRunner
from factories import write_jacquard

from gkdata.ingest import IngestOptions, ingest
from gkdata.store import open_store


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("info")
    write_jacquard(root / "src", 2, 2, size=32, seed=3)
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "s.h5")))
    return root / "s.h5"


def _link_to_nothing(path: Path, where: str) -> None:
    with h5py.File(path, "r+") as h:
        del h[where]
        h[where] = h5py.SoftLink("/nowhere")


def test_info_prints_what_it_can_and_names_the_damaged_paths(store: Path, tmp_path: Path) -> None:
    from gkcli.gkdata_cli import cli

    s = open_store(store)
    keys = s.keys
    grasps = {k: len(s[k].grasps) for k in keys}
    s.close()
    bad = tmp_path / "bad.h5"
    shutil.copy(store, bad)
    _link_to_nothing(bad, f"/samples/{keys[1]}/grasps")
    _link_to_nothing(bad, f"/samples/{keys[2]}")
    runner = CliRunner()
    r = runner.invoke(cli, ["info", str(bad)], env={"COLUMNS": "200"})
    assert r.exit_code == 3 and "Traceback" not in r.output
    first = f"/samples/{keys[1]}/grasps: a link to '/nowhere', which does not exist"
    assert (
        r.stderr.strip()
        == f"gkdata: error: {bad}: damaged metadata: {first} (and 1 more: gkdata validate lists them)"
    )
    # the summary of what could be read: every listed sample, the grasps of the two sound ones
    readable = grasps[keys[0]] + grasps[keys[3]]
    rows = {
        ln.split("  ")[0].strip(): ln.split("  ", 1)[-1].strip() for ln in r.stdout.splitlines() if "  " in ln
    }
    assert rows["samples"] == "4" and rows["grasps"] == str(readable)
    assert rows["damaged metadata"] == "2 paths, not counted above"
    r = runner.invoke(cli, ["info", str(bad), "--json"])
    assert r.exit_code == 3
    d = json.loads(r.stdout)
    assert d["damaged"] == [first, f"/samples/{keys[2]}: a link to '/nowhere', which does not exist"]
    assert d["grasps"] == readable and d["samples"] == 4
    # the same paths as gkdata validate names them
    r = runner.invoke(cli, ["validate", str(bad)])
    assert r.exit_code == 1 and all(f"{bad}: {line}" in r.output for line in d["damaged"])


def test_info_on_a_sound_store_exits_0_with_nothing_damaged(store: Path) -> None:
    from gkcli.gkdata_cli import cli

    r = CliRunner().invoke(cli, ["info", str(store), "--json"])
    assert r.exit_code == 0 and r.stderr == ""
    d = json.loads(r.stdout)
    s = open_store(store)
    assert d["damaged"] == [] and d["grasps"] == sum(len(s[k].grasps) for k in s.keys)
