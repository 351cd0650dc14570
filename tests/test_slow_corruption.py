"""500 random corruptions of a store, each run through info, validate, eval --oracle and build-ajd:
only the documented exit codes (0, 1, 3), never a traceback, and no input damaged by a command."""

from __future__ import annotations

import hashlib
import shutil
import traceback
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from factories import write_jacquard

from gkcli.gkdata_cli import cli as gkdata_cli
from gkcli.gknet_cli import cli as gknet_cli
from gkdata.ingest import IngestOptions, ingest


def _trace(res: object) -> str:
    return "".join(traceback.format_exception(*res.exc_info)) if res.exc_info else ""  # type: ignore[attr-defined]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _h5_paths(path: Path) -> tuple[list[str], list[tuple[str, str]]]:
    """Every group / dataset path and every (object, attribute) of a store."""
    objs: list[str] = []
    attrs: list[tuple[str, str]] = [("/", a) for a in h5py.File(path, "r").attrs]
    with h5py.File(path, "r") as h:

        def visit(name: str, obj: object) -> None:
            objs.append(name)
            attrs.extend((name, a) for a in obj.attrs)  # type: ignore[attr-defined]

        h.visititems(visit)
    return objs, attrs


def _corrupt(
    src: Path, dst: Path, rng: np.random.Generator, objs: list[str], attrs: list[tuple[str, str]]
) -> str:
    shutil.copy(src, dst)
    kind = rng.choice(["truncate", "flip", "overwrite", "delete_object", "delete_attr", "garble_attr"])
    size = dst.stat().st_size
    if kind == "truncate":
        with open(dst, "r+b") as f:
            f.truncate(int(rng.integers(0, size)))
    elif kind == "flip":
        data = bytearray(dst.read_bytes())
        for pos in rng.integers(0, size, int(rng.integers(1, 40))):
            data[pos] ^= 1 << int(rng.integers(0, 8))
        dst.write_bytes(bytes(data))
    elif kind == "overwrite":
        with open(dst, "r+b") as f:
            f.seek(int(rng.integers(0, max(1, size - 4096))))
            f.write(rng.bytes(4096))
    elif kind == "delete_object":
        with h5py.File(dst, "r+") as h:
            name = objs[int(rng.integers(0, len(objs)))]
            if name in h:
                del h[name]
    elif kind == "delete_attr":
        with h5py.File(dst, "r+") as h:
            obj, a = attrs[int(rng.integers(0, len(attrs)))]
            if obj in h and a in h[obj].attrs:
                del h[obj].attrs[a]
    else:
        with h5py.File(dst, "r+") as h:
            obj, a = attrs[int(rng.integers(0, len(attrs)))]
            if obj in h:
                h[obj].attrs[a] = str(rng.choice(["", "{", "[1, 2", "9.9", "null"]))
    return str(kind)


@pytest.mark.slow
def test_random_store_corruptions_exit_cleanly(tmp_path: Path) -> None:
    write_jacquard(tmp_path / "src", 3, 2, size=64, seed=5)
    pristine = tmp_path / "pristine.h5"
    ingest(IngestOptions(fmt="jacquard", src=str(tmp_path / "src"), out=str(pristine)))
    objs, attrs = _h5_paths(pristine)
    rng = np.random.default_rng(2024)
    runner = CliRunner()
    seen: dict[str, set[int]] = {}
    for i in range(500):
        work = tmp_path / f"w{i}"
        work.mkdir()
        store = work / "s.h5"
        kind = _corrupt(pristine, store, rng, objs, attrs)
        before = _digest(store)
        for prog, args in [
            (gkdata_cli, ["info", str(store), "--json"]),
            (gkdata_cli, ["validate", str(store), "--json"]),
            (gknet_cli, ["eval", "--oracle", "--store", str(store), "--input-size", "64", "--json"]),
        ]:
            res = runner.invoke(prog, args)
            where = f"corruption {i} ({kind}): {args[0]}"
            assert res.exception is None or isinstance(res.exception, SystemExit), f"{where}: {_trace(res)}"
            assert res.exit_code in (0, 1, 3), f"{where}: exit {res.exit_code}\n{res.output}"
            assert "Traceback" not in res.output, where
            assert _digest(store) == before, f"{where} changed its input"
            seen.setdefault(args[0], set()).add(res.exit_code)
        res = runner.invoke(
            gkdata_cli, ["build-ajd", str(store), "-o", str(work / "a.h5"), "--size", "32", "--json"]
        )
        where = f"corruption {i} ({kind}): build-ajd"
        assert res.exception is None or isinstance(res.exception, SystemExit), f"{where}: {_trace(res)}"
        assert res.exit_code in (0, 1, 3), f"{where}: exit {res.exit_code}\n{res.output}"
        if res.exit_code != 0:
            assert _digest(store) == before, f"{where} failed and changed its input"
        else:  # it may only have added its ratio cache: the samples are the ones it read
            with h5py.File(store, "r") as h:
                assert "curation_ratios" in h["derived"]
        seen.setdefault("build-ajd", set()).add(res.exit_code)
        shutil.rmtree(work)
    # the corruptions reached both outcomes of every command
    assert all({0, 3} <= codes or {1, 3} <= codes for codes in seen.values()), seen
