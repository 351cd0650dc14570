"""The package works installed from its wheel, not only editable: the wheel is built, installed
into a folder of its own, and ``gkdata validate`` and ``gknet eval --oracle`` run from it with
the repository off the path (the dependencies come from this environment's site-packages)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from factories import write_jacquard

from gkdata.ingest import IngestOptions, ingest

REPO = Path(__file__).resolve().parent.parent

_RUN = """
import sys
sys.path[:0] = [{target!r}, {site!r}]
import gkdata, gknet
assert gkdata.__file__.startswith({target!r}), gkdata.__file__
assert gknet.__file__.startswith({target!r}), gknet.__file__
sys.argv = {argv!r}
from gkcli.{module} import main
main()
"""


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
    target = tmp_path / "installed"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        check=True,
        capture_output=True,
        cwd=tmp_path,
    )
    write_jacquard(tmp_path / "src", 2, 2, size=64, seed=4)
    store = tmp_path / "s.h5"
    ingest(IngestOptions(fmt="jacquard", src=str(tmp_path / "src"), out=str(store)))
    site = sysconfig.get_paths()["purelib"]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}

    def run(module: str, argv: list[str]) -> subprocess.CompletedProcess[str]:
        code = _RUN.format(target=str(target), site=site, argv=argv, module=module)
        # -S: no site-packages processing, so the editable install's finder never sees the imports
        return subprocess.run(
            [sys.executable, "-S", "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env
        )

    res = run("gkdata_cli", ["gkdata", "validate", str(store), "--json"])
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["valid"] is True
    res = run(
        "gknet_cli", ["gknet", "eval", "--oracle", "--store", str(store), "--input-size", "64", "--json"]
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["top1_accuracy"] > 0.5
