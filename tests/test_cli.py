"""The gkdata command through click's CliRunner, in isolated folders."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

from click.testing import CliRunner
from factories import write_cornell, write_jacquard

from gkcli.gkdata_cli import cli
from gkdata.schemas import load_schema, validate


@contextlib.contextmanager
def _inside(folder: Path):
    old = os.getcwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(old)


def test_ingest_info_validate_json(tmp_path: Path) -> None:
    write_jacquard(tmp_path / "src", 2, 2, seed=21)
    runner = CliRunner()
    with _inside(tmp_path):
        res = runner.invoke(cli, ["ingest", "jacquard", str(tmp_path / "src"), "-o", "j.h5", "--json"])
        assert res.exit_code == 0, res.output
        rep = json.loads(res.stdout)
        assert rep["samples"] == 4 and validate(rep, load_schema("ingest-report")) == []
        res = runner.invoke(cli, ["info", "j.h5", "--json"])
        assert res.exit_code == 0
        info = json.loads(res.stdout)
        assert (
            info["samples"] == 4
            and info["objects"] == 2
            and info["image_sizes"] == [{"height": 128, "width": 128}]
        )
        assert info["grasps"] == rep["grasps"]
        res = runner.invoke(cli, ["validate", "j.h5", "--json"])
        assert res.exit_code == 0 and json.loads(res.stdout) == {"store": "j.h5", "valid": True, "errors": []}
        res = runner.invoke(cli, ["info", "j.h5"])
        assert res.exit_code == 0 and "grasps per sample" in res.stdout


def test_ingest_table_and_exit_codes(tmp_path: Path) -> None:
    write_cornell(tmp_path / "src", 2, seed=22, pcd=False)
    (tmp_path / "src/01/pcd0100cpos.txt").write_text("1 1\nNaN 2\n3 3\n1 3\n")
    runner = CliRunner()
    with _inside(tmp_path):
        res = runner.invoke(cli, ["ingest", "cornell", str(tmp_path / "src"), "-o", "c.h5"])
        assert res.exit_code == 0, res.output
        assert "dropped rectangles / lines" in res.stdout and "nan_corner" in res.stdout
        # the output exists: refused with a clear one-line message, exit 3, no traceback
        res = runner.invoke(cli, ["ingest", "cornell", str(tmp_path / "src"), "-o", "c.h5"])
        assert res.exit_code == 3 and "already exists" in res.stderr and "Traceback" not in res.output
        # --strict: the NaN rectangle is fatal, exit 1, nothing written
        res = runner.invoke(cli, ["ingest", "cornell", str(tmp_path / "src"), "-o", "s.h5", "--strict"])
        assert res.exit_code == 1 and "nan_corner" in res.stderr and not Path("s.h5").exists()
        # usage error: exit 2
        res = runner.invoke(cli, ["ingest", "coco", str(tmp_path / "src"), "-o", "x.h5"])
        assert res.exit_code == 2
        Path("bad.h5").write_bytes(b"\x00" * 10)
        res = runner.invoke(cli, ["info", "bad.h5"])
        assert res.exit_code == 3 and "not a readable HDF5 file" in res.stderr


def test_validate_reports_invalid(tmp_path: Path) -> None:
    import h5py

    write_jacquard(tmp_path / "src", 1, 1, seed=23)
    runner = CliRunner()
    with _inside(tmp_path):
        assert runner.invoke(cli, ["ingest", "jacquard", str(tmp_path / "src"), "-o", "j.h5"]).exit_code == 0
        with h5py.File("j.h5", "a") as h:
            h.attrs["codec"] = "bzip9"
        res = runner.invoke(cli, ["validate", "j.h5"])
        assert res.exit_code == 1 and "INVALID" in res.stdout and "bzip9" in res.stdout


def test_help_lists_every_option_with_defaults() -> None:
    res = CliRunner().invoke(cli, ["ingest", "--help"])
    assert res.exit_code == 0
    for opt in (
        "--out",
        "--workers",
        "--resume",
        "--strict",
        "--overwrite",
        "--codec",
        "--object-map",
        "--shard-size",
        "--json",
    ):
        assert opt in res.output
    assert "default: 1" in res.output and "default: gzip" in res.output
    top = CliRunner().invoke(cli, ["--help"])
    assert "Exit codes" in top.output and all(c in top.output for c in ("ingest", "info", "validate", "show"))


def test_show_save_writes_recording(tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    truth = write_jacquard(tmp_path / "src", 1, 2, seed=24)
    runner = CliRunner()
    with _inside(tmp_path):
        assert runner.invoke(cli, ["ingest", "jacquard", str(tmp_path / "src"), "-o", "j.h5"]).exit_code == 0
        key = truth.keys[1]
        res = runner.invoke(cli, ["show", "j.h5", "--key", key, "--save", "one.rrd"])
        assert res.exit_code == 0, res.output
        paths = {str(c.entity_path) for c in RrdReader("one.rrd").stream()}
        assert any(p.endswith(f"{key}/grasps") for p in paths) and any(
            p.endswith(f"{key}/keypoints/lm") for p in paths
        )
        res = runner.invoke(cli, ["show", "j.h5", "--index", "7"])
        assert res.exit_code == 3 and "out of range" in res.stderr
        res = runner.invoke(cli, ["show", "j.h5", "--web", "--spawn"])
        assert res.exit_code == 2
