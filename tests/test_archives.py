"""Tar archives (.tar, .tar.gz, .tgz) read like zips, with the same guards; Cornell's z.txt object ids."""

from __future__ import annotations

import gzip
import io
import json
import random
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from factories import write_cornell, write_jacquard

import gkdata
from gkdata.ingest import IngestOptions, ingest
from gkdata.inputs import TEXT_CAPS, InputTooLargeError
from gkdata.readers import archive
from gkdata.readers.archive import _Inflater
from gkdata.readers.common import SourceTree, basename
from gkdata.readers.cornell import CornellReader
from gkdata.readers.jacquard import JacquardReader
from gkdata.schemas import load_schema, validate


def _content(path: Path) -> dict:
    """What a store holds, without the source paths (which name the archive): for folder == archive."""
    s = gkdata.open_store(path)
    out: dict = {"keys": s.keys, "backgrounds": {n: s.background(n).tobytes() for n in s.background_names}}
    for smp in s:
        arrays = {
            n: None if getattr(smp, n) is None else np.nan_to_num(getattr(smp, n), nan=-7).tobytes()
            for n in ("rgb", "depth", "stereo_depth", "mask", "grasps", "neg_grasps")
        }
        files = [(f.role, basename(f.path), f.sha256, f.bytes) for f in smp.files]
        probs = [(p.kind, p.key, p.line, p.value, basename(p.file)) for p in smp.problems]
        out[smp.key] = (arrays, smp.object_id, smp.background, files, probs)
    s.close()
    return out


def _tar(src: Path, dest: Path, mode: str, *, prefix: str = "") -> Path:
    with tarfile.open(dest, mode) as t:
        for f in sorted(p for p in src.rglob("*") if p.is_file()):
            t.add(f, prefix + f.relative_to(src).as_posix())
    return dest


@pytest.mark.parametrize("suffix,mode", [(".tar", "w"), (".tar.gz", "w:gz"), (".tgz", "w:gz")])
@pytest.mark.parametrize("fmt", ["cornell", "jacquard"])
def test_tar_ingests_to_the_same_samples_as_the_folder(
    tmp_path: Path, fmt: str, suffix: str, mode: str
) -> None:
    src = tmp_path / "src"
    if fmt == "cornell":
        write_cornell(src, 3, seed=3)
        (src / "z.txt").write_text("0100 4 mug b\n0101 4 mug b\n0102 5 cup b\n")
    else:
        write_jacquard(src, 2, 2, seed=4)
    arch = _tar(src, tmp_path / f"data{suffix}", mode, prefix="./")  # names as `tar czf x.tgz .` writes them
    a, b = tmp_path / "folder.h5", tmp_path / "tar.h5"
    ra = ingest(IngestOptions(fmt, str(src), str(a), shard_size=2))
    rb = ingest(IngestOptions(fmt, str(arch), str(b), shard_size=2))
    assert (
        rb["samples"] == ra["samples"] == {"cornell": 3, "jacquard": 4}[fmt]
        and rb["problems"] == ra["problems"]
    )
    assert _content(a) == _content(b)
    assert all(f.path.startswith(f"data{suffix}!") for f in gkdata.open_store(b)[0].files)
    if fmt == "cornell":  # z.txt found inside the archive
        assert rb["object_ids"]["source"] == "z.txt" and rb["object_ids"]["files"] == [f"data{suffix}!z.txt"]
    assert validate(rb, load_schema("ingest-report")) == []


def test_folder_of_tgz_parts_and_a_real_tar(tmp_path: Path) -> None:
    # Cornell as several parts (01 in one archive, 02 in another, z.txt beside them)
    src = tmp_path / "src"
    write_cornell(src, 2, seed=6, pcd=False)
    write_cornell(tmp_path / "src2", 2, seed=7, pcd=False, start=200)
    (tmp_path / "src2" / "01").rename(tmp_path / "src2" / "02")
    parts = tmp_path / "parts"
    parts.mkdir()
    _tar(src, parts / "cornell_part1.tar.gz", "w:gz")
    _tar(tmp_path / "src2", parts / "cornell_part2.TGZ", "w:gz")
    (parts / "z.txt").write_text("100 1 a b\n101 1 a b\n200 2 c d\n")
    r = CornellReader(str(parts))
    refs, problems = r.discover()
    assert [x.key for x in refs] == ["pcd0100", "pcd0101", "pcd0200", "pcd0201"]
    assert [(p.kind, p.key) for p in problems if p.kind == "missing_object_id"] == [
        ("missing_object_id", "pcd0201")
    ]
    assert r.object_ids == {"source": "z.txt", "files": ["z.txt"], "objects": 2, "frames": 3, "missing": 1}
    s = r.read(refs[2])
    assert s.rgb.shape == (480, 640, 3) and refs[2].files["rgb"] == "cornell_part2.TGZ!02/pcd0200r.png"


def _member(t: tarfile.TarFile, name: str, data: bytes = b"x", **kw) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data) if kw.get("type", tarfile.REGTYPE) == tarfile.REGTYPE else 0
    for k, v in kw.items():
        setattr(info, k, v)
    t.addfile(info, io.BytesIO(data) if info.size else None)


@pytest.mark.parametrize("mode", ["w", "w:gz"])
def test_unsafe_tar_members_are_refused_as_problems(tmp_path: Path, mode: str) -> None:
    src = tmp_path / "src"
    truth = write_jacquard(src, 1, 1, seed=5)
    key = truth.keys[0]
    obj = truth.object_id[key]
    dest = tmp_path / ("data.tar" if mode == "w" else "data.tgz")
    with tarfile.open(dest, mode) as t:
        for f in sorted((src / obj).iterdir()):
            t.add(f, f"J/{obj}/{f.name}")
        _member(t, "../evil/1_x_RGB.png")
        _member(t, "/abs/2_y_RGB.png")
        _member(t, "J/a/b/../../../3_z_RGB.png")
        _member(t, f"J/{obj}/4_{obj}_RGB.png", type=tarfile.SYMTYPE, linkname="/etc/passwd")
        _member(t, f"J/{obj}/5_{obj}_RGB.png", type=tarfile.LNKTYPE, linkname=f"J/{obj}/{key}_RGB.png")
        _member(t, f"J/{obj}/6_{obj}_RGB.png", type=tarfile.CHRTYPE, devmajor=1, devminor=3)
        _member(t, f"J/{obj}/7_{obj}_RGB.png", type=tarfile.FIFOTYPE)
        _member(t, f"J/{obj}/{key}_RGB.png", b"a second copy")
    r = JacquardReader(str(dest))
    refs, problems = r.discover()
    assert [x.key for x in refs] == [key]  # nothing refused became a sample
    unsafe = sorted((p.value, p.message.split(";")[0]) for p in problems if p.kind == "unsafe_member")
    assert [v for v, _ in unsafe] == sorted(
        [
            "../evil/1_x_RGB.png",
            "/abs/2_y_RGB.png",
            "J/a/b/../../../3_z_RGB.png",
            f"J/{obj}/4_{obj}_RGB.png",
            f"J/{obj}/5_{obj}_RGB.png",
            f"J/{obj}/6_{obj}_RGB.png",
            f"J/{obj}/7_{obj}_RGB.png",
        ]
    )
    msgs = dict(unsafe)
    assert (
        "symbolic link" in msgs[f"J/{obj}/4_{obj}_RGB.png"]
        and "hard link" in msgs[f"J/{obj}/5_{obj}_RGB.png"]
    )
    assert (
        "device" in msgs[f"J/{obj}/6_{obj}_RGB.png"] and "device or FIFO" in msgs[f"J/{obj}/7_{obj}_RGB.png"]
    )
    assert all(p.severity == "error" and p.file == dest.name for p in problems if p.kind == "unsafe_member")
    dup = [p for p in problems if p.kind == "duplicate_member"]
    assert [(p.value, p.severity) for p in dup] == [(f"J/{obj}/{key}_RGB.png", "warning")]
    assert np.array_equal(r.read(refs[0]).rgb, truth.rgb[key])  # the first copy is the one read


def test_oversized_tar_member_is_a_counted_too_large_problem(tmp_path: Path, monkeypatch) -> None:
    src = tmp_path / "src"
    truth = write_jacquard(src, 2, 1, seed=8)
    big = truth.keys[1]
    gfile = src / truth.object_id[big] / f"{big}_grasps.txt"
    gfile.write_bytes(gfile.read_bytes() + b"\r\n" * 5000)  # ~10 kB of blank lines
    arch = _tar(src, tmp_path / "j.tgz", "w:gz")
    monkeypatch.setitem(TEXT_CAPS, "grasps", 4000)
    tree = SourceTree(arch)
    path = next(p for p in tree.paths() if p.endswith(f"{big}_grasps.txt"))
    asked: list[int] = []
    real = archive.TarIndex.read_at
    monkeypatch.setattr(
        archive.TarIndex, "read_at", lambda self, off, n: asked.append(n) or real(self, off, n)
    )
    with pytest.raises(InputTooLargeError, match="larger than"):
        tree.read_bytes(path)
    assert sum(asked) == 4001  # cap + 1 bytes read, not the member's ~10 kB
    rep = ingest(IngestOptions("jacquard", str(arch), str(tmp_path / "j.h5")))
    assert rep["samples"] == 1 and rep["skipped"] == 1 and rep["problems_by_kind"] == {"too_large": 1}
    (p,) = gkdata.open_store(tmp_path / "j.h5").problems
    assert p.kind == "too_large" and p.key == big and p.file == path and p.severity == "error"


def test_truncated_tgz_keeps_the_members_before_the_damage(tmp_path: Path) -> None:
    src = tmp_path / "src"
    write_jacquard(src, 2, 2, seed=9)
    full = _tar(src, tmp_path / "full.tgz", "w:gz").read_bytes()
    cut = tmp_path / "cut.tgz"
    cut.write_bytes(full[: int(len(full) * 0.6)])
    tree = SourceTree(cut)
    paths = tree.paths()
    assert 0 < len(paths) < 20  # 20 files in all
    (p,) = [p for p in tree.problems if p.kind == "unreadable_archive"]
    assert "damaged after" in p.message and "truncated" in p.message and p.file == "cut.tgz"
    assert tree.read_bytes(paths[0]) == (src / paths[0].split("!")[1]).read_bytes()
    junk = tmp_path / "junk.tar.gz"
    junk.write_bytes(b"\x1f\x8b not gzip at all")
    t2 = SourceTree(tmp_path)
    t2.paths()
    assert any(p.kind == "unreadable_archive" and p.file == "junk.tar.gz" for p in t2.problems)


def test_inflater_random_access_matches_the_data(tmp_path: Path) -> None:
    rng = random.Random(3)
    raw = b"".join(
        rng.randbytes(rng.randint(1, 40_000))
        if rng.random() < 0.5
        else bytes([rng.randint(0, 3)]) * rng.randint(1, 200_000)
        for _ in range(40)
    )
    half = len(raw) // 2  # two gzip members with zero padding between them, as concatenated .gz files are
    (tmp_path / "x.gz").write_bytes(gzip.compress(raw[:half]) + b"\0" * 100 + gzip.compress(raw[half:]))
    inf = _Inflater(str(tmp_path / "x.gz"), 1 << 16)
    assert inf.read() == raw and len(inf._checkpoints) > 10
    for _ in range(200):
        off, n = rng.randint(0, len(raw)), rng.randint(0, 300_000)
        assert (
            inf.seek(off) == off
            and inf.read(n) == raw[off : off + n]
            and inf.tell() == min(len(raw), off + n)
        )
    inf.close()


def test_real_samples_from_tgz_equal_the_folder(samples: Path, tmp_path: Path) -> None:
    for fmt in ("cornell", "jacquard"):
        arch = _tar(samples / fmt, tmp_path / f"{fmt}.tgz", "w:gz")
        a, b = tmp_path / f"{fmt}-folder.h5", tmp_path / f"{fmt}-tgz.h5"
        ra = ingest(IngestOptions(fmt, str(samples / fmt), str(a)))
        rb = ingest(IngestOptions(fmt, str(arch), str(b)))
        assert (
            (rb["samples"], rb["grasps"])
            == (ra["samples"], ra["grasps"])
            == {"cornell": (15, 76), "jacquard": (10, 941)}[fmt]
        )
        assert _content(a) == _content(b)


# --------------------------------------------------------------------------------------------
# Cornell object ids from z.txt
# --------------------------------------------------------------------------------------------


def test_z_txt_gives_object_ids_and_object_map_overrides(tmp_path: Path) -> None:
    from gkcli.gkdata_cli import cli

    src = tmp_path / "src"
    write_cornell(src, 4, seed=2, pcd=False)
    # one line per rectangle, as in the download: an image repeats on each of its rectangles' lines
    (src / "z.txt").write_text(
        "0100 12 mug 2\n0100 12 mug 2\n0101 12 mug 2\n0102 40 shoe 3\n0102 40 shoe 3\n"
    )
    rep = ingest(IngestOptions("cornell", str(src), str(tmp_path / "c.h5")))
    assert rep["object_ids"] == {
        "source": "z.txt",
        "files": ["z.txt"],
        "objects": 2,
        "frames": 3,
        "missing": 1,
    }
    assert (
        rep["problems_by_kind"]["missing_object_id"] == 1
        and validate(rep, load_schema("ingest-report")) == []
    )
    s = gkdata.open_store(tmp_path / "c.h5")
    assert {k: s[k].object_id for k in s.keys} == {
        "pcd0100": "12",
        "pcd0101": "12",
        "pcd0102": "40",
        "pcd0103": None,
    }
    (miss,) = [p for p in s.problems if p.kind == "missing_object_id"]
    assert (miss.key, miss.severity, miss.file) == ("pcd0103", "warning", "z.txt")
    s.close()
    # --object-map overrides z.txt
    omap = tmp_path / "map.txt"
    omap.write_text("pcd0100 A\npcd0101 B\npcd0102 B\npcd0103 C\n")
    rep = ingest(IngestOptions("cornell", str(src), str(tmp_path / "m.h5"), object_map=str(omap)))
    assert rep["object_ids"] == {
        "source": "object map",
        "files": [str(omap)],
        "objects": 3,
        "frames": 4,
        "missing": 0,
    }
    assert "missing_object_id" not in rep["problems_by_kind"]
    assert gkdata.open_store(tmp_path / "m.h5")["pcd0100"].object_id == "A"
    # the table says where the ids came from
    res = CliRunner().invoke(cli, ["ingest", "cornell", str(src), "-o", str(tmp_path / "t.h5")])
    assert res.exit_code == 0, res.output
    assert "from z.txt: 2 objects; 1 frame not in it" in " ".join(res.output.split())
    # without z.txt: none, and no warning per frame
    (src / "z.txt").unlink()
    rep = ingest(IngestOptions("cornell", str(src), str(tmp_path / "n.h5")))
    assert rep["object_ids"] == {"source": None, "files": [], "objects": 0, "frames": 0, "missing": 4}
    assert "missing_object_id" not in rep["problems_by_kind"]


def test_z_txt_in_a_zip_and_contradictions(tmp_path: Path) -> None:
    src = tmp_path / "src"
    write_cornell(src, 2, seed=12, pcd=False)
    with zipfile.ZipFile(tmp_path / "cornell.zip", "w") as z:
        for f in sorted(p for p in src.rglob("*") if p.is_file()):
            z.write(f, f"cornell/{f.relative_to(src).as_posix()}")
        z.writestr("cornell/z.txt", "100 3 bowl x\n101 3 bowl x\n101 5 bowl x\nnot a line\n")
    r = CornellReader(str(tmp_path / "cornell.zip"))
    refs, problems = r.discover()
    assert {x.key: x.extra.get("object_id") for x in refs} == {"pcd0100": "3", "pcd0101": "3"}
    kinds = sorted((p.kind, p.line) for p in problems if p.file == "cornell.zip!cornell/z.txt")
    assert kinds == [("duplicate_key", 3), ("malformed_line", 4)]
    assert r.object_ids["files"] == ["cornell.zip!cornell/z.txt"] and r.object_ids["objects"] == 1


def test_z_txt_over_its_cap_is_a_problem_not_a_crash(tmp_path: Path, monkeypatch) -> None:
    src = tmp_path / "src"
    write_cornell(src, 1, seed=13, pcd=False)
    (src / "z.txt").write_text("0100 1 a b\n" * 200)
    monkeypatch.setitem(TEXT_CAPS, "object_map", 1000)
    r = CornellReader(str(src))
    refs, problems = r.discover()
    assert [(p.kind, p.severity, p.file) for p in problems if p.kind == "too_large"] == [
        ("too_large", "error", "z.txt")
    ]
    assert refs[0].extra.get("object_id") is None and r.object_ids["missing"] == 1
    assert json.dumps(r.object_ids)  # plain data for the report
