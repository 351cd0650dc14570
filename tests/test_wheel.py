"""The package works installed from its wheel, not only editable: the wheel is built, installed
into a fresh venv of its own, and its console scripts ``gkdata validate`` and ``gknet eval --oracle``
run from there, with the repository off the path. The venv borrows the third-party dependencies
(torch, h5py, ...) from this environment through a ``.pth`` line (so nothing is downloaded), which
does not run this environment's editable-install hook: gkdata, gknet and gkcli can only come from
the wheel."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest
from factories import write_jacquard

from gkdata.ingest import IngestOptions, ingest

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_the_wheel_installs_and_validates(tmp_path: Path) -> None:
    dist = tmp_path / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(REPO)],
        check=True,
        capture_output=True,
        cwd=tmp_path,
    )
    wheel = next(dist.glob("*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    shipped = sorted(n.rsplit("/", 1)[1] for n in names if n.startswith("gkdata/schema_files/"))
    assert shipped == sorted(p.name for p in (REPO / "schemas").glob("*.schema.json"))
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"gkdata", "gknet", "gkcli"}  # no generic top-level "cli"
    fresh = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(fresh)
    py = fresh / "bin" / "python"
    fresh_site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    (Path(fresh_site) / "borrowed_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run(
        [str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)],
        check=True,
        capture_output=True,
        cwd=tmp_path,
    )
    write_jacquard(tmp_path / "src", 2, 2, size=64, seed=4)
    store = tmp_path / "s.h5"
    ingest(IngestOptions(fmt="jacquard", src=str(tmp_path / "src"), out=str(store)))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}

    def run(*argv: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(list(argv), capture_output=True, text=True, cwd=tmp_path, env=env)

    where = run(
        str(py), "-c", "import gkdata, gknet, gkcli; print(gkdata.__file__, gknet.__file__, gkcli.__file__)"
    )
    assert where.returncode == 0, where.stderr
    assert all(f.startswith(fresh_site) for f in where.stdout.split()), where.stdout
    assert run(str(py), "-c", "import cli").returncode != 0
    res = run(str(fresh / "bin" / "gkdata"), "validate", str(store), "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["valid"] is True
    res = run(
        str(fresh / "bin" / "gknet"),
        "eval",
        "--oracle",
        "--store",
        str(store),
        "--input-size",
        "64",
        "--json",
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["top1_accuracy"] > 0.5
