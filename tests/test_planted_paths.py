"""Files and folders planted where we write (verifier's N1, N2): an atomic write never writes through
a file or link at a guessable temporary name, and an ingest never removes nor writes into a folder
named like its stage unless it provably is one."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from factories import write_jacquard

from gkcli.gkdata_cli import cli
from gkdata.ingest import IngestError, IngestOptions, ingest
from gkdata.outputs import atomic_path, atomic_write

# -- N1: the temporary sibling is created exclusively ----------------------------------------------


def _plant(out: Path, victim: Path) -> list[Path]:
    """Links to ``victim`` at every name an atomic write used to (or might) take for ``out``."""
    links = []
    for name in (f"{out.name}.tmp", f".{out.name}.tmp", f"{out.name}.tmp-{os.getpid()}"):
        link = out.with_name(name)
        link.symlink_to(victim)
        links.append(link)
    return links


def test_atomic_write_never_writes_through_a_planted_link(tmp_path: Path) -> None:
    victim = tmp_path / "victim"
    victim.write_text("p8")
    out = tmp_path / "out.json"
    links = _plant(out, victim)
    atomic_write(out, "{}")
    assert victim.read_text() == "p8"
    assert out.read_text() == "{}" and not out.is_symlink() and stat.S_ISREG(os.lstat(out).st_mode)
    assert all(link.is_symlink() and os.readlink(link) == str(victim) for link in links)
    # nothing else left beside it: the victim, the links, the output
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["victim", "out.json", *(x.name for x in links)]
    )


def test_atomic_path_yields_a_fresh_file_of_ours_and_keeps_its_promises(tmp_path: Path) -> None:
    real = tmp_path / "real.txt"
    real.write_text("old")
    os.chmod(real, 0o640)
    link = tmp_path / "link.txt"
    link.symlink_to(real)
    names = set()
    for _ in range(2):
        with atomic_path(link, suffix=".tmp.pt2") as tmp:
            st = os.lstat(tmp)  # exists before the writer opens it: empty, a regular file, hidden
            assert stat.S_ISREG(st.st_mode) and st.st_size == 0 and st.st_nlink == 1
            assert (
                tmp.parent == tmp_path and tmp.name.startswith(".real.txt.") and tmp.name.endswith(".tmp.pt2")
            )
            names.add(tmp.name)
            tmp.write_text("new")
    assert len(names) == 2  # a new random name each time
    # a symlinked target is written at its real path, the link stays, the mode is kept
    assert link.is_symlink() and real.read_text() == "new" and stat.S_IMODE(os.stat(real).st_mode) == 0o640
    with pytest.raises(RuntimeError):
        with atomic_path(real) as tmp:
            tmp.write_text("half")
            raise RuntimeError("failed")
    assert real.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == [
        "link.txt",
        "real.txt",
    ]


def test_h5py_writes_into_the_yielded_file(tmp_path: Path) -> None:
    """h5py opens by path ("w" truncates the empty file we made); a planted NAME.tmp link is unused."""
    victim = tmp_path / "victim"
    victim.write_text("p8")
    out = tmp_path / "s.h5"
    _plant(out, victim)
    with atomic_path(out) as tmp:
        with h5py.File(tmp, "w") as f:
            f["x"] = np.arange(3)
    assert victim.read_text() == "p8" and not out.is_symlink()
    with h5py.File(out, "r") as f:
        assert f["x"][()].tolist() == [0, 1, 2]


def test_build_ajd_with_a_planted_tmp_link(tmp_path: Path) -> None:
    """The verifier's repro: `gkdata build-ajd j.h5 -o ajd8.h5` beside ajd8.h5.tmp -> victim."""
    write_jacquard(tmp_path / "src", 1, 2, size=32, seed=3)
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "j.h5")))
    victim = tmp_path / "p8"
    victim.write_text("p8\n")
    (tmp_path / "ajd8.h5.tmp").symlink_to(victim)
    r = CliRunner().invoke(
        cli, ["build-ajd", str(tmp_path / "j.h5"), "-o", str(tmp_path / "ajd8.h5"), "--size", "64"]
    )
    assert r.exit_code == 0, r.output
    assert victim.read_text() == "p8\n" and not (tmp_path / "ajd8.h5").is_symlink()
    with h5py.File(tmp_path / "ajd8.h5", "r") as f:
        assert f.attrs["format"] in ("gkdata-store", b"gkdata-store")


# -- N2: a folder named OUT.partial that is not our stage -------------------------------------------


@pytest.fixture()
def src(tmp_path: Path) -> Path:
    write_jacquard(tmp_path / "src", 1, 2, size=32, seed=9)
    return tmp_path / "src"


def _ingest_cli(src: Path, out: Path) -> tuple[int, str]:
    r = CliRunner().invoke(cli, ["ingest", "jacquard", str(src), "-o", str(out)])
    return r.exit_code, " ".join(r.output.split())


def test_a_users_folder_named_like_the_stage_is_kept(src: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.h5"
    work = tmp_path / "s.h5.partial"
    (work / "docs").mkdir(parents=True)
    (work / "docs" / "a").write_text("mine")
    code, said = _ingest_cli(src, out)
    assert (
        code == 3 and f"{work}/docs is not a file an ingest writes" in said and "nothing was removed" in said
    )
    assert "Traceback" not in said and said.count("error:") == 1
    assert (work / "docs" / "a").read_text() == "mine" and sorted(os.listdir(work)) == ["docs"]
    assert not out.exists()
    # the same with our names beside it: still kept (one foreign entry is enough)
    (work / "lock").write_text("")
    (work / "shard-000000.shard").write_bytes(b"x")
    assert _ingest_cli(src, out)[0] == 3 and (work / "docs" / "a").read_text() == "mine"


def test_a_garbage_job_record_is_not_another_job(src: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.h5"
    work = tmp_path / "s.h5.partial"
    work.mkdir()
    for garbage in ("{not json", json.dumps(["a", "list"]), json.dumps({"format": "mine"})):
        (work / "job.json").write_text(garbage)
        code, said = _ingest_cli(src, out)
        assert code == 3 and f"{work}/job.json is not an ingest's job record" in said, said
        assert (work / "job.json").read_text() == garbage and not out.exists()
    with pytest.raises(IngestError, match="not an ingest's job record"):
        ingest(IngestOptions("jacquard", str(src), str(out), resume=True))


def test_a_linked_stage_is_refused_and_its_target_untouched(src: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.h5"
    target = tmp_path / "elsewhere"
    target.mkdir()
    (tmp_path / "s.h5.partial").symlink_to(target)
    code, said = _ingest_cli(src, out)
    assert code == 3 and "s.h5.partial is a symbolic link" in said and "Traceback" not in said
    assert os.listdir(target) == [] and not out.exists()  # no lock file made inside the link's target


def test_a_linked_lock_in_our_stage_is_refused(src: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.h5"
    work = tmp_path / "s.h5.partial"
    work.mkdir()
    victim = tmp_path / "victim"
    victim.write_text("v")
    (work / "lock").symlink_to(victim)
    code, said = _ingest_cli(src, out)
    assert code == 3 and f"{work}/lock is not a file an ingest writes" in said
    assert victim.read_text() == "v" and (work / "lock").is_symlink()


def test_our_empty_stage_and_a_finished_runs_trash_are_still_removed(src: Path, tmp_path: Path) -> None:
    """What an ingest itself leaves is still cleaned: an empty stage with only its lock, a
    ``.partial.done-PID`` of ours; a user's ``.partial.done-x`` folder is kept."""
    out = tmp_path / "s.h5"
    work = tmp_path / "s.h5.partial"
    work.mkdir()
    (work / "lock").write_text("")
    done = tmp_path / "s.h5.partial.done-123"
    done.mkdir()
    (done / "shard-000000.shard").write_bytes(b"x")
    users = tmp_path / "s.h5.partial.done-mine"
    users.mkdir()
    (users / "a").write_text("mine")
    rep = ingest(IngestOptions("jacquard", str(src), str(out)))
    assert rep["note"] == f"removed {work}: the empty stage of an interrupted ingest"
    assert not work.exists() and not done.exists() and (users / "a").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5", "s.h5.partial.done-mine", "src"]


# -- N7: a garbage ingest report, a string where an image was ---------------------------------------


@pytest.fixture(scope="module")
def sound(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("damage")
    write_jacquard(root / "src", 1, 2, size=32, seed=5)
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "s.h5")))
    return root / "s.h5"


def _damaged(sound: Path, tmp_path: Path, how: str) -> tuple[Path, str]:
    import shutil

    bad = tmp_path / f"{how}.h5"
    shutil.copy(sound, bad)
    with h5py.File(bad, "r+") as h:
        key = sorted(h["samples"].keys())[0]
        if how == "report":
            h["ingest"].attrs["report"] = "{not json"
        else:
            del h[f"samples/{key}/rgb"]
            h[f"samples/{key}/rgb"] = "not an image"
    return bad, key


@pytest.mark.parametrize("how", ["report", "rgb"])
def test_validate_and_info_name_the_damage_in_one_line(sound: Path, tmp_path: Path, how: str) -> None:
    bad, key = _damaged(sound, tmp_path, how)
    runner = CliRunner()
    r = runner.invoke(cli, ["validate", str(bad)])
    assert r.exit_code == 1 and "Traceback" not in r.output, r.output
    assert isinstance(r.exception, SystemExit), r.exception  # the exit, not an escaped error
    assert f"{bad}: INVALID" in r.output
    if how == "report":
        named = [ln for ln in r.output.splitlines() if "/ingest report cannot be read (JSONDecodeError" in ln]
    else:
        named = [ln for ln in r.output.splitlines() if f"/samples/{key}/rgb: is a string dataset" in ln]
    assert len(named) == 1, r.output
    r = runner.invoke(cli, ["info", str(bad)], env={"COLUMNS": "200"})
    assert r.exit_code == 3 and isinstance(r.exception, SystemExit) and "Traceback" not in r.output
    err = r.stderr.strip()
    assert err.count("\n") == 0 and err.startswith(f"gkdata: error: {bad}: damaged metadata: ")
    if how == "report":
        assert "/ingest: cannot be read" in err and "JSONDecodeError" in err
    else:
        assert f"/samples/{key}/rgb: a string dataset of shape (), not an image" in err
    # the sound store: valid, info exit 0
    assert runner.invoke(cli, ["validate", str(sound)]).exit_code == 0
    assert runner.invoke(cli, ["info", str(sound)]).exit_code == 0


def test_ingest_never_assembles_through_a_link_at_its_temporary_store(tmp_path: Path) -> None:
    """The assembler's ``OUT.tmp-PID`` (a guessable name) planted as a link: refused, the link's
    target untouched, no store written."""
    write_jacquard(tmp_path / "src", 2, 2, size=32, seed=3)
    victim = tmp_path / "victim"
    victim.write_bytes(b"the user's own file")
    out = tmp_path / "s.h5"
    out.with_name(f"{out.name}.tmp-{os.getpid()}").symlink_to(victim)
    with pytest.raises(IngestError, match="not a file an ingest writes"):
        ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(out), shard_size=1))
    assert victim.read_bytes() == b"the user's own file" and not out.exists()
