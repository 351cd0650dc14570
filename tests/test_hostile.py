"""Regression tests of the hostile-input findings (issue "Nothing lost, nothing silently wrong"),
one section per numbered item: outputs over inputs, --overwrite of non-files, store identity on
rewrites, evaluation denominators, float32 limits, damaged chunks and shards, strict JSON, silent
acceptance, size caps, and tracebacks turned into one error line."""

from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import stat
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from factories import write_cornell, write_jacquard

from gkcli.curate_cli import build_ajd, review
from gkcli.gkdata_cli import cli as gkdata
from gkcli.gknet_cli import cli as gknet
from gkcli.pick_cli import pick
from gkdata.ingest import IngestOptions, ingest
from gkdata.inputs import read_capped
from gkdata.outputs import OutputConflictError, atomic_write, check_outputs, dumps
from gkdata.readers.common import parse_decimal
from gkdata.readers.jacquard import parse_jacquard_grasps
from gkdata.store import StoreError, open_store, validate_store
from gknet.checkpoint import save_checkpoint
from gknet.models import build_model


def _strict_json(text: str) -> object:
    def refuse(token: str) -> None:
        raise ValueError(f"non-standard JSON token {token}")

    return json.loads(text, parse_constant=refuse)


def _run(cmd: object, args: list[object]) -> object:
    res = CliRunner().invoke(cmd, [str(a) for a in args])
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert "Traceback" not in res.output
    return res


def _digest(path: Path) -> bytes:
    return path.read_bytes()


@pytest.fixture()
def store(tmp_path: Path) -> Path:
    write_jacquard(tmp_path / "src", 2, 3, size=64, seed=3)
    out = tmp_path / "s.h5"
    ingest(IngestOptions(fmt="jacquard", src=str(tmp_path / "src"), out=str(out)))
    return out


def _checkpoint(path: Path, **over: object) -> Path:
    torch.manual_seed(0)
    model = build_model("dla34-tiny", 36)
    payload = {
        "model": model.state_dict(),
        "arch": {"arch": "dla34-tiny", "num_classes": 36, "width": None, "non_local": True},
        "normalization": {"mean": [0.5, 0.5, 0.5], "std": [0.2, 0.2, 0.2]},
        "input_size": 64,
        "num_classes": 36,
        "stride": 4,
        "preset": "ajd",
        "height": 10.0,
        "config": {},
    }
    payload.update(over)
    return save_checkpoint(path, payload)


# 1. an output is never one of the command's inputs -------------------------------------------


def test_outputs_that_are_inputs_are_refused_before_any_work(store: Path, tmp_path: Path) -> None:
    journal = store.with_name(store.name + ".review.jsonl")
    journal.write_text('{"format": "gkdata-review-journal", "format_version": "1.0", "store": "s.h5"}\n')
    kept = {p: _digest(p) for p in (store, journal)}
    ajd = tmp_path / "a.h5"
    for report in (store, journal, ajd):
        res = _run(build_ajd, [store, "-o", ajd, "--size", "32", "--report", report])
        assert res.exit_code == 2 and "would be overwritten" in res.stderr, res.output
    os.link(store, tmp_path / "hard.csv")  # the same file under another name: caught by its inode
    res = _run(build_ajd, [store, "-o", ajd, "--size", "32", "--report", tmp_path / "hard.csv"])
    assert res.exit_code == 2 and "is the source store" in res.stderr
    os.unlink(tmp_path / "hard.csv")
    res = _run(gkdata, ["show", store, "--save", store])
    assert res.exit_code == 2 and "--save" in res.stderr
    claims = store.with_name(store.name + ".review.claims")  # the reviewers' claims folder
    res = _run(gkdata, ["show", store, "--save", claims])
    assert res.exit_code == 2 and "would be overwritten" in res.stderr and not claims.exists(), res.output
    ck = _checkpoint(tmp_path / "m.pt")
    res = _run(
        gknet, ["eval", "--checkpoint", ck, "--store", store, "--per-sample", store, "--speed-runs", "0"]
    )
    assert res.exit_code == 2 and "--per-sample" in res.stderr
    rgb = tmp_path / "rgb.png"
    import cv2

    cv2.imwrite(str(rgb), np.zeros((64, 64, 3), np.uint8))
    np.save(tmp_path / "d.npy", np.ones((64, 64), np.float32))
    res = _run(gknet, ["predict", "--checkpoint", ck, rgb, "--save", ck])
    assert res.exit_code == 2 and "the checkpoint" in res.stderr
    (tmp_path / "c.json").write_text("[[32, 32, 20, 8, 0.0]]")
    res = _run(
        pick,
        ["--candidates", tmp_path / "c.json", "--depth", tmp_path / "d.npy", "--save", tmp_path / "d.npy"],
    )
    assert res.exit_code == 2 and "the depth" in res.stderr
    assert all(_digest(p) == b for p, b in kept.items()) and not ajd.exists()
    assert np.load(tmp_path / "d.npy").shape == (64, 64)


def test_check_outputs_compares_resolved_paths_and_outputs_with_each_other(tmp_path: Path) -> None:
    (tmp_path / "a").write_text("x")
    (tmp_path / "sub").mkdir()
    with pytest.raises(OutputConflictError, match="the input"):
        check_outputs([("-o", tmp_path / "sub" / ".." / "a")], [("the input", tmp_path / "a")])
    with pytest.raises(OutputConflictError, match="the path of -o too"):
        check_outputs([("-o", tmp_path / "b"), ("--report", tmp_path / "sub/../b")], [])
    check_outputs([("-o", tmp_path / "b")], [("the input", tmp_path / "a")])  # different files: fine


# 2. --overwrite replaces regular files only ----------------------------------------------------


def test_overwrite_refuses_what_is_not_a_regular_file(tmp_path: Path) -> None:
    write_jacquard(tmp_path / "src", 1, 2, size=64, seed=1)
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    folder = tmp_path / "folder.h5"
    folder.mkdir()
    for target in (fifo, folder, Path("/dev/null")):
        res = _run(gkdata, ["ingest", "jacquard", tmp_path / "src", "-o", target, "--overwrite"])
        assert res.exit_code == 2 and (
            "not a regular file" in res.stderr or "is a directory" in res.stderr
        ), res.output
    assert (
        stat.S_ISFIFO(os.stat(fifo).st_mode)
        and folder.is_dir()
        and stat.S_ISCHR(os.stat("/dev/null").st_mode)
    )
    # an output inside the source folder that exists (a source file) is refused too
    victim = next((tmp_path / "src").rglob("*_grasps.txt"))
    before = victim.read_bytes()
    res = _run(gkdata, ["ingest", "jacquard", tmp_path / "src", "-o", victim, "--overwrite"])
    assert res.exit_code == 2 and "inside the source folder" in res.stderr and victim.read_bytes() == before


# 3. derived data keeps the store's identity -----------------------------------------------------


def test_rewrites_keep_mode_and_follow_symlinks(store: Path, tmp_path: Path) -> None:
    os.chmod(store, 0o600)
    link = tmp_path / "link.h5"
    link.symlink_to(store)
    res = _run(gkdata, ["render-gt", link, "--input-size", "64", "--json"])
    assert res.exit_code == 0, res.output
    assert link.is_symlink() and os.readlink(link) == str(store)
    assert stat.S_IMODE(os.stat(store).st_mode) == 0o600
    with h5py.File(store, "r") as h:
        assert "targets" in h["derived"]  # the link's target got the data
    res = _run(
        build_ajd, [link, "-o", tmp_path / "a.h5", "--size", "32", "--json"]
    )  # caches the ratios in place
    assert res.exit_code == 0 and link.is_symlink() and stat.S_IMODE(os.stat(store).st_mode) == 0o600
    with h5py.File(store, "r") as h:
        assert {"targets", "curation_ratios"} <= set(h["derived"])
    os.link(store, tmp_path / "second-name.h5")  # a rewrite would leave the other name with the old data
    before = _digest(store)
    res = _run(gkdata, ["render-gt", store, "--input-size", "32"])
    assert res.exit_code == 3 and "2 hard links" in res.stderr and _digest(store) == before


def test_atomic_write_keeps_mode_and_refuses_hard_links(tmp_path: Path) -> None:
    p = tmp_path / "r.csv"
    p.write_text("old")
    os.chmod(p, 0o640)
    atomic_write(p, "new")
    assert p.read_text() == "new" and stat.S_IMODE(os.stat(p).st_mode) == 0o640
    os.link(p, tmp_path / "other")
    with pytest.raises(OutputConflictError, match="2 hard links"):
        atomic_write(p, "newer")
    assert (tmp_path / "other").read_text() == "new"


# 4. every selected image is evaluated exactly once -----------------------------------------------


def test_eval_lists_unusable_images_instead_of_replacing_them(store: Path, tmp_path: Path) -> None:
    s = open_store(store)
    keys = list(s.keys)
    s.close()
    with h5py.File(store, "r+") as h:
        for k in keys[:2]:
            del h["samples"][k]["depth"]
    ck = _checkpoint(tmp_path / "m.pt")
    per = tmp_path / "rows.jsonl"
    res = _run(
        gknet,
        [
            "eval",
            "--checkpoint",
            ck,
            "--store",
            store,
            "--split",
            "all",
            "--speed-runs",
            "0",
            "--per-sample",
            per,
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    rep = _strict_json(res.stdout)
    rows = [json.loads(line) for line in per.read_text().splitlines()]
    assert sorted(r["key"] for r in rows) == sorted(keys[2:])  # each usable image once, no stand-ins
    assert rep["samples"] == len(keys) - 2 and rep["selected"] == len(keys)
    assert (
        sorted(u["key"] for u in rep["unusable"]) == sorted(keys[:2])
        and "depth" in rep["unusable"][0]["reason"]
    )
    res = _run(
        gknet,
        [
            "eval",
            "--checkpoint",
            ck,
            "--store",
            store,
            "--split",
            "all",
            "--speed-runs",
            "0",
            "--per-sample",
            per,
        ],
    )
    assert "could not be evaluated" in res.stdout and keys[0] in res.stdout


@pytest.mark.usefixtures("samples")
def test_eval_on_the_real_cornell_frames_uses_each_once(samples: Path, tmp_path: Path) -> None:
    out = tmp_path / "c.h5"
    ingest(IngestOptions(fmt="cornell", src=str(samples / "cornell"), out=str(out)))
    s = open_store(out)
    keys = list(s.keys)
    no_depth = [k for k in keys if s.read(k, "depth")["depth"] is None]
    s.close()
    ck = _checkpoint(tmp_path / "m.pt", preset="cornell", config={"image_wise_split": True})
    per = tmp_path / "rows.jsonl"
    res = _run(
        gknet,
        [
            "eval",
            "--checkpoint",
            ck,
            "--store",
            out,
            "--split",
            "all",
            "--speed-runs",
            "0",
            "--per-sample",
            per,
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    rep = _strict_json(res.stdout)
    rows = [json.loads(line)["key"] for line in per.read_text().splitlines()]
    assert len(rows) == len(set(rows)) == len(keys) - len(no_depth) and set(rows).isdisjoint(no_depth)
    assert rep["selected"] == len(keys) and sorted(u["key"] for u in rep["unusable"]) == sorted(no_depth)


# 5. numbers are checked as stored (float32) and must be plain decimals ---------------------------


def test_grasp_numbers_beyond_float32_or_not_plain_decimals_are_problems() -> None:
    text = "10;10;0;1e39;5\n10;10;0;20;1e-320\n1_000;10;0;20;5\n0x10;10;0;20;5\n10;10;0;20;5\n"
    g, problems = parse_jacquard_grasps(text, file="x_grasps.txt")
    assert len(g) == 1 and np.isfinite(g).all()
    got = [(p.kind, p.line) for p in problems]
    assert got == [("out_of_range", 1), ("out_of_range", 2), ("malformed_line", 3), ("malformed_line", 4)]
    assert parse_decimal(" -1.5e3 ") == -1500.0 and np.isnan(parse_decimal("NaN"))
    with pytest.raises(ValueError, match="plain decimal"):
        parse_decimal("1_000")


def test_float32_overflow_in_a_grasp_file_is_counted_and_the_store_stays_valid(tmp_path: Path) -> None:
    write_jacquard(tmp_path / "src", 1, 2, size=64, seed=2)
    gfile = sorted((tmp_path / "src").rglob("*_grasps.txt"))[0]
    gfile.write_text(gfile.read_text() + "10;10;0;1e39;5\n10;10;0;20;1e-320\n")
    res = _run(gkdata, ["ingest", "jacquard", tmp_path / "src", "-o", tmp_path / "s.h5", "--json"])
    rep = json.loads(res.stdout)
    assert res.exit_code == 0 and rep["problems_by_kind"]["out_of_range"] == 2 and rep["dropped_grasps"] >= 2
    assert validate_store(tmp_path / "s.h5") == []
    res = _run(gkdata, ["ingest", "jacquard", tmp_path / "src", "-o", tmp_path / "t.h5", "--strict"])
    assert res.exit_code == 1 and "out_of_range" in res.stderr and not (tmp_path / "t.h5").exists()
    res = _run(build_ajd, [tmp_path / "s.h5", "-o", tmp_path / "a.h5", "--size", "32"])
    assert res.exit_code == 0


def test_cornell_corner_beyond_float32_is_counted(tmp_path: Path) -> None:
    write_cornell(tmp_path / "src", 1, seed=4, pcd=False)
    cpos = next((tmp_path / "src").rglob("*cpos.txt"))
    cpos.write_text(cpos.read_text() + "1e39 5\n10 5\n10 10\n5 10\n")
    res = _run(gkdata, ["ingest", "cornell", tmp_path / "src", "-o", tmp_path / "c.h5", "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["problems_by_kind"]["out_of_range"] == 1


# 6. a corrupt chunk is named; a damaged shard is redone --------------------------------------------


def _corrupt_rgb(store: Path) -> str:
    with h5py.File(store, "r") as h:
        key = list(h["samples"])[1]
        info = h["samples"][key]["rgb"].id.get_chunk_info(0)
        offset, size = info.byte_offset, info.size
    with open(store, "r+b") as f:
        f.seek(offset + size // 3)
        f.write(b"\xa5" * min(4096, size // 3))
    return key


def test_validate_names_a_corrupt_chunk_and_readers_raise_the_store_error(
    store: Path, tmp_path: Path
) -> None:
    key = _corrupt_rgb(store)
    errors = validate_store(store)
    assert len(errors) == 1 and key in errors[0] and "'rgb'" in errors[0]
    res = _run(gkdata, ["validate", store])
    assert res.exit_code == 1 and "INVALID" in res.stdout
    with pytest.raises(StoreError, match=key):
        open_store(store)[key]
    before = _digest(store)
    for cmd, args in [
        (build_ajd, [store, "-o", tmp_path / "a.h5", "--size", "32"]),
        (gkdata, ["render-gt", store, "--input-size", "64"]),
        (gkdata, ["show", store, "--key", key, "--save", tmp_path / "x.rrd"]),
    ]:
        res = _run(cmd, args)
        assert res.exit_code == 3 and key in res.stderr, res.output
    assert _digest(store) == before and not (tmp_path / "a.h5").exists() and not (tmp_path / "x.rrd").exists()


def test_resume_redoes_a_shard_whose_bytes_changed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from gkdata import store as store_module
    from gkdata.ingest import driver as ingest_module

    write_jacquard(tmp_path / "src", 2, 3, size=64, seed=6)
    out = tmp_path / "s.h5"
    opts = IngestOptions(fmt="jacquard", src=str(tmp_path / "src"), out=str(out), shard_size=2)

    def interrupt(*_: object, **__: object) -> None:
        raise KeyboardInterrupt

    with monkeypatch.context() as m:  # killed after every shard was committed, before the store was built
        m.setattr(store_module, "merge_shards", interrupt)
        m.setattr(ingest_module._AheadAssembler, "finish", interrupt)
        with pytest.raises(KeyboardInterrupt):
            ingest(opts)
    shards = sorted((tmp_path / "s.h5.partial").glob("shard-*.shard"))
    assert len(shards) == 3
    data = bytearray(shards[1].read_bytes())
    data[len(data) // 2] ^= 0xFF  # random damage in the middle: the trailer still looks right
    shards[1].write_bytes(bytes(data))
    rep = ingest(
        IngestOptions(fmt="jacquard", src=str(tmp_path / "src"), out=str(out), shard_size=2, resume=True)
    )
    assert (
        len(rep["damaged_shards"]) == 1
        and "CRC-32" in rep["damaged_shards"][0]
        and rep["resumed_shards"] == 2
    )
    assert rep["samples"] == 6 and validate_store(out) == []


# 7. strict JSON -------------------------------------------------------------------------------------


def test_every_json_is_strict() -> None:
    assert (
        dumps({"a": float("inf"), "b": [float("nan"), 1.5], "c": np.float32("inf")})
        == '{"a": null, "b": [null, 1.5], "c": null}'
    )


def test_pick_json_with_a_huge_width_is_strict_json(tmp_path: Path) -> None:
    np.save(tmp_path / "d.npy", np.ones((64, 64), np.float32))
    (tmp_path / "c.json").write_text("[[32, 32, 1e300, 8, 0.0], [32, 32, 20, 8, 0.0]]")
    res = _run(pick, ["--candidates", tmp_path / "c.json", "--depth", tmp_path / "d.npy", "--json"])
    assert res.exit_code == 0, res.output
    assert "Infinity" not in res.stdout and isinstance(_strict_json(res.stdout), dict)


# 8. nothing taken silently ---------------------------------------------------------------------------


def test_build_ajd_refuses_a_cornell_store(tmp_path: Path) -> None:
    write_cornell(tmp_path / "src", 2, seed=1, pcd=False)
    ingest(IngestOptions(fmt="cornell", src=str(tmp_path / "src"), out=str(tmp_path / "c.h5")))
    res = _run(build_ajd, [tmp_path / "c.h5", "-o", tmp_path / "a.h5"])
    assert res.exit_code == 3 and "a cornell store" in res.stderr and not (tmp_path / "a.h5").exists()


def test_apply_csv_with_two_rows_for_one_key_records_neither(store: Path, tmp_path: Path) -> None:
    keys = open_store(store).keys
    csv = tmp_path / "d.csv"
    csv.write_text(
        f"key,decision,reason,reviewer\n{keys[0]},keep,,ann\n{keys[1]},keep,,ann\n{keys[0]},reject,sparse,ann\n"
    )
    res = _run(review, [store, "--apply", csv, "--json"])
    assert res.exit_code == 1 and "has 2 rows (lines 2, 4)" in res.stderr
    out = json.loads(res.stdout)
    assert out["recorded"] == 1
    journal = store.with_name(store.name + ".review.jsonl").read_text()
    assert keys[1] in journal and keys[0] not in journal


def test_a_journal_written_for_another_store_is_refused(store: Path, tmp_path: Path) -> None:
    store.with_name(store.name + ".review.jsonl").write_text(
        '{"format": "gkdata-review-journal", "format_version": "1.0", "store": "other.h5"}\n'
    )
    for cmd, args in [
        (build_ajd, [store, "-o", tmp_path / "a.h5", "--size", "32"]),
        (review, [store, "--list"]),
    ]:
        res = _run(cmd, args)
        assert res.exit_code == 3 and "'other.h5'" in res.stderr and "another store" in res.stderr


@pytest.mark.parametrize("obj", ["mug-01", "Mug_Blue", "obj é"])
def test_jacquard_files_with_other_object_ids_are_counted(tmp_path: Path, obj: str) -> None:
    write_jacquard(tmp_path / "src", 1, 1, size=64, seed=8)
    folder = next(p for p in (tmp_path / "src").iterdir() if p.is_dir())
    renamed = tmp_path / "src" / obj
    renamed.mkdir()
    for f in folder.iterdir():
        n, _, rest = f.name.split("_", 2)
        f.rename(renamed / f"{n}_{obj}_{rest}")
    folder.rmdir()
    write_jacquard(tmp_path / "src", 1, 1, size=64, seed=9)  # one good sample, so the ingest has work
    res = _run(gkdata, ["ingest", "jacquard", tmp_path / "src", "-o", tmp_path / "s.h5", "--json"])
    rep = json.loads(res.stdout)
    assert res.exit_code == 0 and rep["problems_by_kind"]["bad_object_id"] == 5 and rep["samples"] == 1


def test_train_on_a_store_without_object_ids_offers_image_wise_splits(tmp_path: Path) -> None:
    write_cornell(tmp_path / "src", 3, seed=5, pcd=True)
    ingest(IngestOptions(fmt="cornell", src=str(tmp_path / "src"), out=str(tmp_path / "c.h5")))
    base = [
        "train",
        "--store",
        tmp_path / "c.h5",
        "--arch",
        "dla34-tiny",
        "--epochs",
        "1",
        "--input-size",
        "64",
        "--batch-size",
        "3",
    ]
    res = _run(gknet, base + ["--out", tmp_path / "r1"])
    assert (
        res.exit_code == 3
        and "--split-mode image" in res.stderr
        and "image_wise_split=True" not in res.stderr.split("(")[0]
    )
    res = _run(gknet, base + ["--out", tmp_path / "r2", "--split-mode", "image", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["train_samples"] >= 1


# 9. size caps on text inputs -----------------------------------------------------------------------------


def test_a_zipped_grasp_file_of_newlines_is_refused_with_bounded_memory(tmp_path: Path) -> None:
    import tracemalloc

    write_jacquard(tmp_path / "src", 1, 2, size=64, seed=10)
    bomb = sorted((tmp_path / "src").rglob("*_grasps.txt"))[0]
    rel = bomb.relative_to(tmp_path / "src").as_posix()
    with zipfile.ZipFile(tmp_path / "j.zip", "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted((tmp_path / "src").rglob("*")):
            if f.is_file() and f != bomb:
                z.write(f, f.relative_to(tmp_path / "src").as_posix())
        with z.open(rel, "w") as m:
            block = b"\n" * (1 << 20)
            for _ in range(40):  # 40 MB of newlines, over the 16 MB cap
                m.write(block)
    tracemalloc.start()
    rep = ingest(IngestOptions(fmt="jacquard", src=str(tmp_path / "j.zip"), out=str(tmp_path / "s.h5")))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert rep["problems_by_kind"]["too_large"] == 1 and rep["samples"] == 1
    assert peak < 40 * 2**20  # at most cap + 1 bytes of the member were held
    with pytest.raises(ValueError, match="cap"):
        read_capped(tmp_path / "j.zip", 10)


def test_candidates_and_csv_over_their_caps_are_refused(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from gkdata import inputs

    monkeypatch.setitem(inputs.TEXT_CAPS, "json", 100)
    monkeypatch.setitem(inputs.TEXT_CAPS, "csv", 100)
    np.save(tmp_path / "d.npy", np.ones((64, 64), np.float32))
    (tmp_path / "c.json").write_text(json.dumps([[32, 32, 20, 8, 0.0]] * 20))
    res = _run(pick, ["--candidates", tmp_path / "c.json", "--depth", tmp_path / "d.npy"])
    assert res.exit_code == 3 and "cap" in res.stderr
    (tmp_path / "d.csv").write_text("key,decision,reason,reviewer\n" + "x,keep,,ann\n" * 20)
    res = _run(review, [store, "--apply", tmp_path / "d.csv"])
    assert res.exit_code == 3 and "cap" in res.stderr


# 10. one error line, never a traceback ------------------------------------------------------------------


def test_stores_without_samples_or_a_sample_group_give_one_error_line(store: Path, tmp_path: Path) -> None:
    broken = tmp_path / "nosamples.h5"
    shutil.copy(store, broken)
    with h5py.File(broken, "r+") as h:
        del h["samples"]
    res = _run(gkdata, ["info", broken])
    assert res.exit_code == 3 and "no /samples" in res.stderr
    with h5py.File(store, "r+") as h:
        key = list(h["samples"])[0]
        del h["samples"][key]
    for cmd, args in [
        (gkdata, ["info", store]),
        (build_ajd, [store, "-o", tmp_path / "a.h5", "--size", "32"]),
        (gkdata, ["render-gt", store, "--input-size", "64"]),
        (review, [store, "--list"]),
        (gknet, ["eval", "--oracle", "--store", store, "--input-size", "64"]),
    ]:
        res = _run(cmd, args)
        assert res.exit_code == 3 and key in res.stderr, (args, res.output)


def test_a_full_disk_is_one_error_line_and_the_store_stays(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from gkdata import outputs

    before = _digest(store)

    def full(*_: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(outputs.os, "replace", full)
    for cmd, args in [
        (gkdata, ["render-gt", store, "--input-size", "64"]),
        (build_ajd, [store, "-o", tmp_path / "a.h5", "--size", "32"]),
    ]:
        res = _run(cmd, args)
        assert res.exit_code == 3 and "No space left" in res.stderr, res.output
    assert _digest(store) == before and not list(tmp_path.glob("*.tmp"))
    write_jacquard(tmp_path / "src", 1, 2, size=64, seed=12)
    from gkdata.store import shard

    monkeypatch.setattr(shard.ShardWriter, "publish", lambda self: full())
    res = _run(gkdata, ["ingest", "jacquard", tmp_path / "src", "-o", tmp_path / "n.h5"])
    assert res.exit_code == 3 and "No space left" in res.stderr and not (tmp_path / "n.h5").exists()


def test_show_save_into_a_missing_folder_and_a_taken_grpc_port(store: Path, tmp_path: Path) -> None:
    res = _run(gkdata, ["show", store, "--save", tmp_path / "nope" / "x.rrd"])
    assert res.exit_code == 3 and "does not exist" in res.stderr
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        res = _run(gkdata, ["show", store, "--web", "--grpc-port", port])
    assert res.exit_code == 3 and "choose another port" in res.stderr and f"{port}" in res.stderr


def test_deeply_nested_candidates_and_a_random_init_file(store: Path, tmp_path: Path) -> None:
    np.save(tmp_path / "d.npy", np.ones((64, 64), np.float32))
    (tmp_path / "c.json").write_text("[" * 100_000 + "]" * 100_000)
    res = _run(pick, ["--candidates", tmp_path / "c.json", "--depth", tmp_path / "d.npy"])
    assert res.exit_code == 3 and "nested too deeply" in res.stderr
    (tmp_path / "junk.pt").write_bytes(os.urandom(4000))
    res = _run(
        gknet,
        [
            "train",
            "--store",
            store,
            "--arch",
            "dla34-tiny",
            "--epochs",
            "1",
            "--input-size",
            "32",
            "--init",
            tmp_path / "junk.pt",
            "--out",
            tmp_path / "run",
        ],
    )
    assert res.exit_code == 3 and "without running code" in res.stderr and "weights_only" not in res.stderr


@pytest.mark.parametrize(
    "forged, message",
    [
        ({"num_classes": 18}, "disagrees"),
        ({"input_size": 63}, "multiple of 32"),
        ({"height": float("nan")}, "height"),
        ({"normalization": {"mean": [0, 0], "std": [1, 1, 1]}}, "normalization"),
        ({"nan_weights": True}, "NaN"),
        (
            {
                "arch": {"arch": "dla34-tiny", "num_classes": 18, "width": None, "non_local": True},
                "num_classes": 18,
            },
            "do not fit",
        ),
    ],
)
def test_eval_refuses_forged_checkpoints(store: Path, tmp_path: Path, forged: dict, message: str) -> None:
    over = dict(forged)
    if over.pop("nan_weights", False):
        sd = build_model("dla34-tiny", 36).state_dict()
        over["model"] = {k: v * float("nan") if v.is_floating_point() else v for k, v in sd.items()}
    ck = _checkpoint(tmp_path / "f.pt", **over)
    res = _run(gknet, ["eval", "--checkpoint", ck, "--store", store, "--split", "all", "--speed-runs", "0"])
    assert res.exit_code == 3 and message in res.stderr and "f.pt" in res.stderr, res.output
