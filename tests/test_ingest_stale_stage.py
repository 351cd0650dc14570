"""What a killed ingest leaves (issue 25, point 11): the next run of the same command removes the stale
``<out>.partial`` stage of another job (its lock is free: the process that held it is gone) and says
so (a stage of the same job is continued: tests/test_store_ingest.py); a stage a running ingest holds
is left alone."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner
from factories import write_jacquard

from gkcli.gkdata_cli import cli
from gkdata.ingest import IngestError, IngestOptions, ingest
from gkdata.store import open_store, validate_store

fcntl = pytest.importorskip("fcntl")


@pytest.fixture()
def src(tmp_path: Path) -> Path:
    write_jacquard(tmp_path / "src", 1, 2, size=32, seed=9)
    return tmp_path / "src"


def _stale_stage(out: Path) -> Path:
    """The stage a kill -9 leaves: a job record, a committed shard, the lock file (no holder)."""
    work = out.with_name(out.name + ".partial")
    work.mkdir()
    (work / "job.json").write_text(
        json.dumps({"job_version": 1, "format": "a killed run's", "keys_sha256": "0"})
    )
    (work / "shard-000000.shard").write_bytes(b"half a shard")
    (work / "lock").write_text("")
    return work


def test_the_next_ingest_removes_a_killed_ingests_stage(src: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.h5"
    work = _stale_stage(out)
    r = CliRunner().invoke(cli, ["ingest", "jacquard", str(src), "-o", str(out)])
    assert r.exit_code == 0, r.output
    said = "".join(r.output.split())  # the table may wrap the line
    assert (
        "".join(
            f"removed {work}: the stage of an interrupted ingest of another job (1 committed shards)".split()
        )
        in said
    )
    assert not work.exists() and validate_store(out) == [] and len(open_store(out).keys) == 2
    # a stage that an ingest killed before it recorded its job: removed, said too
    out2 = tmp_path / "t.h5"
    work2 = out2.with_name(out2.name + ".partial")
    work2.mkdir()
    rep = ingest(IngestOptions("jacquard", str(src), str(out2)))
    assert rep["note"] == f"removed {work2}: the empty stage of an interrupted ingest"


def test_a_stage_a_running_ingest_holds_is_left_alone(src: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.h5"
    work = _stale_stage(out)
    with open(work / "lock", "a") as held:  # as the running ingest holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(IngestError, match="another gkdata ingest is writing this output right now"):
            ingest(IngestOptions("jacquard", str(src), str(out)))
        assert sorted(p.name for p in work.iterdir()) == ["job.json", "lock", "shard-000000.shard"]
        assert not out.exists()
