"""gkdata export under hostile input (issue 25): --overwrite replaces only a folder that is provably
an earlier export, --keys is read under its cap, a killed export's stage is removed by the next run,
a full disk is one line of ours (no libpng text), an upscale keeps its last row and column, and the
gknet-coco annotations list distinct grasp positions first under the release loader's 128 cap."""

from __future__ import annotations

import json
import os
import resource
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from gkcli.gkdata_cli import cli
from gkdata.export import REPORT_FILE, ExportError, ExportOptions, export
from gkdata.export.writer import STAGE_MARK
from gkdata.ingest import IngestOptions, ingest
from gkdata.inputs import TEXT_CAPS

OBJ = "0123456789abcdef0123456789abcdef"


def _jacquard_folder(
    root: Path, size: int, grasp_lines: list[str], *, value: int = 180, depth: float = 1.5
) -> Path:
    """One Jacquard image ``0_<OBJ>`` of constant colour ``value`` and constant depth (metres)."""
    folder = root / OBJ
    folder.mkdir(parents=True)
    p = folder / f"0_{OBJ}"
    cv2.imwrite(f"{p}_RGB.png", np.full((size, size, 3), value, np.uint8))
    cv2.imwrite(f"{p}_mask.png", np.full((size, size), 255, np.uint8))
    cv2.imwrite(f"{p}_perfect_depth.tiff", np.full((size, size), depth, np.float32))
    cv2.imwrite(f"{p}_stereo_depth.tiff", np.full((size, size), depth, np.float32))
    Path(f"{p}_grasps.txt").write_bytes(("\r\n".join(grasp_lines) + "\r\n").encode())
    return root


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("hostile")
    _jacquard_folder(root / "src", 64, ["32;32;0;20;10", "30;31;45;16;8"])
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "s.h5")))
    return root / "s.h5"


def _run(*args: str) -> object:
    return CliRunner().invoke(cli, list(args))


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# -- point 1: --overwrite replaces only a provable earlier export ---------------------------------


def test_overwrite_keeps_a_folder_whose_report_is_garbage(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "H"
    (out / "docs").mkdir(parents=True)
    (out / "docs" / "thesis.tex").write_text("years of work")
    (out / REPORT_FILE).write_text("{garbage")
    before = _tree(out)
    r = _run("export", str(store), "-o", str(out), "--format", "jacquard", "--overwrite")
    assert r.exit_code == 3 and r.output.count("\n") == 1, r.output
    assert f"{out / REPORT_FILE}:1:2" in r.output and "not valid JSON" in r.output
    assert _tree(out) == before
    # a report that parses but is not an export report: refused too, naming what is wrong
    (out / REPORT_FILE).write_text(json.dumps({"format": "gkdata-export-report"}))
    r = _run("export", str(store), "-o", str(out), "--format", "jacquard", "--overwrite")
    assert r.exit_code == 3 and "is not a gkdata export report" in r.output and "required" in r.output
    assert (out / "docs" / "thesis.tex").read_text() == "years of work"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["H"]  # no stage left either


def test_overwrite_keeps_a_file_the_user_added_to_an_earlier_export(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "H"
    export(ExportOptions(str(store), str(out), "jacquard"))
    report = json.loads((out / REPORT_FILE).read_text())
    on_disk = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert report["written"] == [p for p in on_disk if p != REPORT_FILE]  # every file it wrote, listed
    assert report["files"] == len(on_disk)
    (out / "notes.txt").write_text("my notes")
    r = _run("export", str(store), "-o", str(out), "--format", "jacquard", "--overwrite")
    assert r.exit_code == 3 and f"{out / 'notes.txt'} was not written by it" in r.output, r.output
    assert (out / "notes.txt").read_text() == "my notes"
    (out / "notes.txt").unlink()
    # an empty folder of the user's, a link in place of an exported file: refused, kept
    (out / "mine").mkdir()
    with pytest.raises(ExportError, match=r"H/mine/ was not written by it") as exc:
        export(ExportOptions(str(store), str(out), "jacquard", overwrite=True))
    assert exc.value.io and (out / "mine").is_dir()
    (out / "mine").rmdir()
    png = out / OBJ / f"0_{OBJ}_RGB.png"
    keep = tmp_path / "keep.png"
    png.rename(keep)
    png.symlink_to(keep)
    with pytest.raises(ExportError, match=r"_RGB.png was not written by it"):
        export(ExportOptions(str(store), str(out), "jacquard", overwrite=True))
    png.unlink()
    keep.rename(png)
    # the earlier export as it was written: replaced
    r = _run("export", str(store), "-o", str(out), "--format", "jacquard", "--overwrite")
    assert r.exit_code == 0, r.output
    # a report of format 1.0 (no list of files) cannot prove the folder holds nothing else
    old = json.loads((out / REPORT_FILE).read_text())
    del old["written"]
    old["format_version"] = "1.0"
    (out / REPORT_FILE).write_text(json.dumps(old))
    with pytest.raises(ExportError, match="'written' is a required property"):
        export(ExportOptions(str(store), str(out), "jacquard", overwrite=True))


def test_a_file_added_while_the_export_runs_is_not_deleted(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The folder is checked again once moved aside: a file added after the first check puts it
    back and fails the export, the new files are not published."""
    from gkdata.export import jacquard

    out = tmp_path / "H"
    export(ExportOptions(str(store), str(out), "jacquard"))
    real = jacquard.JacquardWriter.write

    def add_meanwhile(self, sample, split, where):  # noqa: ANN001
        (out / "late.txt").write_text("added during the export")
        return real(self, sample, split, where)

    monkeypatch.setattr(jacquard.JacquardWriter, "write", add_meanwhile)
    with pytest.raises(ExportError, match="late.txt was not written by it"):
        export(ExportOptions(str(store), str(out), "jacquard", overwrite=True, workers=1))
    assert (out / "late.txt").read_text() == "added during the export" and (out / REPORT_FILE).is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["H"]


# -- point 3: --keys under its cap ---------------------------------------------------------------


def test_keys_from_dev_zero_is_refused_at_once(store: Path, tmp_path: Path) -> None:
    t0 = time.perf_counter()
    r = _run("export", str(store), "-o", str(tmp_path / "x"), "--format", "jacquard", "--keys", "/dev/zero")
    assert time.perf_counter() - t0 < 10
    assert r.exit_code == 2 and r.output.count("\n") == 1, r.output
    assert "/dev/zero" in r.output and "not a regular file" in r.output
    big = tmp_path / "big.txt"
    with open(big, "wb") as f:
        f.truncate(TEXT_CAPS["keys"] + 1)  # sparse: a byte over the cap
    r = _run("export", str(store), "-o", str(tmp_path / "x"), "--format", "jacquard", "--keys", str(big))
    assert r.exit_code == 2 and f"larger than the {TEXT_CAPS['keys'] // 2**20} MB cap" in r.output
    help_text = " ".join(_run("export", "--help").output.split())
    assert f"at most {TEXT_CAPS['keys'] // 2**20} MB" in help_text
    assert not (tmp_path / "x").exists()


# -- point 11: a killed export's stage --------------------------------------------------------------


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_the_next_export_removes_a_killed_exports_stage(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "E"
    host = socket.gethostname()
    dead = _dead_pid()
    stale = [tmp_path / f".E.partial-{host}-{dead}-0badc0de", tmp_path / f".E.partial-{host}-{dead}-0badc0df"]
    for s in stale:  # what a killed export leaves: its mark, half its files
        (s / OBJ).mkdir(parents=True)
        (s / STAGE_MARK).write_bytes(b"")
        (s / OBJ / "half.png").write_bytes(b"\x89PNG")
    # named like stages of a dead process but not provably ours: a user's folder, an older
    # gkdata's stage (no host, no mark), one whose mark is a link: all left with a note
    users = tmp_path / f".E.partial-{host}-{dead}-00000001"
    hostless = tmp_path / f".E.partial-{dead}-deadbeef"
    linked = tmp_path / f".E.partial-{host}-{dead}-00000002"
    for s in (users, hostless, linked):
        (s / "docs").mkdir(parents=True)
        (s / "docs" / "a").write_text("mine")
    (linked / STAGE_MARK).symlink_to(tmp_path / "nowhere")
    live_proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live = tmp_path / f".E.partial-{host}-{live_proc.pid}-0123abcd"
        elsewhere = tmp_path / f".E.partial-other-host-{dead}-4567abcd"
        other_dir = tmp_path / f".F.partial-{host}-{dead}-89abcdef"  # another output's
        for s in (live, elsewhere, other_dir):
            s.mkdir()
        r = _run("export", str(store), "-o", str(out), "--format", "jacquard")
        assert r.exit_code == 0, r.output
        notes = [ln for ln in r.output.splitlines() if ln.startswith("note: removed")]
        assert len(notes) == 2 and all(f"killed export (process {dead})" in n for n in notes)
        left = [ln for ln in r.output.splitlines() if ln.startswith("note: left")]
        assert sorted(ln.split()[2] for ln in left) == sorted(str(p) for p in (users, hostless, linked))
        assert all("not provably one" in ln for ln in left)
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            ["E", live.name, elsewhere.name, other_dir.name, users.name, hostless.name, linked.name]
        )
        for s in (users, hostless, linked):
            assert (s / "docs" / "a").read_text() == "mine"
        assert not (out / STAGE_MARK).exists()  # removed before publishing
    finally:
        live_proc.kill()
        live_proc.wait()


# -- point 13: a full disk is one line of ours -------------------------------------------------------


def _fsize_limit() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))


@pytest.mark.parametrize("fmt", ["jacquard", "gknet-coco"])
def test_a_write_failure_prints_no_libpng_text(fmt: str, tmp_path: Path) -> None:
    """A file size limit makes the first PNG write fail (EFBIG), as a full disk would (ENOSPC):
    cv2.imwrite let libpng print ``libpng error: Write Error`` on fd 2 before our line."""
    _jacquard_folder(tmp_path / "src", 128, ["32;32;0;20;10"])
    rng = np.random.default_rng(0)  # noise: a PNG over the 20 kB limit
    png = tmp_path / "src" / OBJ / f"0_{OBJ}_RGB.png"
    cv2.imwrite(str(png), rng.integers(0, 256, (128, 128, 3), np.uint8))
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "s.h5")))
    r = subprocess.run(
        [sys.executable, "-m", "gkcli.gkdata_cli", "export", "s.h5", "-o", "E", "--format", fmt],
        cwd=tmp_path,
        preexec_fn=_fsize_limit,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 3 and "libpng" not in r.stderr and "Write Error" not in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1 and "File too large, writing 0_" in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5", "src"]


def test_write_png_to_a_full_device_raises_with_the_os_reason(tmp_path: Path) -> None:
    code = (
        "import numpy as np, sys\n"
        "from pathlib import Path\n"
        "from gkdata.synth.files import write_png\n"
        "try:\n"
        "    write_png(Path('/dev/full'), np.zeros((64, 64, 3), np.uint8))\n"
        "except OSError as exc:\n"
        "    print(exc.errno, exc.filename)\n"
    )
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full on this system")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stderr == "" and r.stdout.split() == [str(__import__("errno").ENOSPC), "/dev/full"]


# -- point 14: an upscale keeps its last row and column ----------------------------------------------


def test_upscaled_export_keeps_its_edges(tmp_path: Path) -> None:
    """A constant 512 px image exported at --size 1024: every pixel of the files, the last row and
    column included, is the constant (the warp sampled row 511.5 half in a zero border), and every
    depth pixel is valid (the corner was -1)."""
    _jacquard_folder(tmp_path / "src", 512, ["256;256;0;40;20"], value=180, depth=1.5)
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "s.h5")))
    export(ExportOptions(str(tmp_path / "s.h5"), str(tmp_path / "E"), "jacquard", size=1024))
    stem = tmp_path / "E" / OBJ / f"0_{OBJ}"
    rgb = cv2.imread(f"{stem}_RGB.png", cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (1024, 1024, 3)
    interior = rgb[1:-1, 1:-1].mean()
    assert interior == 180.0
    for edge in (rgb[-1], rgb[:, -1], rgb[0], rgb[:, 0]):
        assert edge.mean() == interior
    for name in ("perfect_depth", "stereo_depth"):
        depth = cv2.imread(f"{stem}_{name}.tiff", cv2.IMREAD_UNCHANGED)
        assert depth[-1, -1] == np.float32(1.5) and np.all(depth == np.float32(1.5)), name
    mask = cv2.imread(f"{stem}_mask.png", cv2.IMREAD_UNCHANGED)
    assert np.all(mask == 255)


@pytest.mark.parametrize("factor", [2, 3, 4, 8])
def test_upscaled_export_by_any_factor_keeps_its_edges(tmp_path: Path, factor: int) -> None:
    """A constant 32 px image exported at 2x, 3x, 4x, 8x: every pixel of the written files (last
    floor((factor - 1) / 2) rows and columns included: they were black and depth -1 from 3x on) is
    the constant, every depth pixel valid, the mask whole."""
    _jacquard_folder(tmp_path / "src", 32, ["16;16;0;10;5"], value=180, depth=1.5)
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "s.h5")))
    size = 32 * factor
    export(ExportOptions(str(tmp_path / "s.h5"), str(tmp_path / "E"), "jacquard", size=size))
    stem = tmp_path / "E" / OBJ / f"0_{OBJ}"
    rgb = cv2.imread(f"{stem}_RGB.png", cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (size, size, 3)
    assert rgb[size // 4 : -size // 4, size // 4 : -size // 4].min() == 180  # the interior
    for edge in (rgb[-1], rgb[:, -1], rgb[0], rgb[:, 0]):
        assert edge.min() == 180 and edge.max() == 180
    for name in ("perfect_depth", "stereo_depth"):
        depth = cv2.imread(f"{stem}_{name}.tiff", cv2.IMREAD_UNCHANGED)
        assert depth.shape == (size, size) and np.all(depth == np.float32(1.5)), name
    assert np.all(cv2.imread(f"{stem}_mask.png", cv2.IMREAD_UNCHANGED) == 255)


def test_letterbox_padding_of_a_3x_upscale() -> None:
    from gkdata.curation.resize import warp_depth, warp_image
    from gkdata.geometry import letterbox_matrix

    # 48x32 upscaled 3x into 144x144 (hand count): offset (144 - 96) / 2 = 24, so the letterbox's
    # block is rows 24 .. 119 (96 rows); a row y' shows the image when (y' - 24) / 3 lies in the
    # source's pixel area [-0.5, 31.5] (rows 23 .. 118) or the block: rows 23 .. 119.
    m = letterbox_matrix((48, 32), (144, 144))
    img = warp_image(np.full((32, 48), 200, np.uint8), m, (144, 144))
    assert np.all(img[23:120] == 200) and img[:23].max() == 0 and img[120:].max() == 0
    d = warp_depth(np.full((32, 48), 2.0, np.float32), m, (144, 144))
    assert np.all(d[23:120] == 2.0) and np.isnan(d[:23]).all() and np.isnan(d[120:]).all()


def test_letterbox_padding_stays_zero_outside_the_image(tmp_path: Path) -> None:
    from gkdata.curation.resize import warp_depth, warp_image
    from gkdata.geometry import letterbox_matrix

    # 64x48 upscaled 2x into 128x128: rows 15 .. 111 are the image, the rest padding (hand count:
    # scale 2, offset (128 - 96) / 2 = 16; a row y' is inside when (y' - 16) / 2 is in [-0.5, 47.5])
    m = letterbox_matrix((64, 48), (128, 128))
    img = warp_image(np.full((48, 64), 200, np.uint8), m, (128, 128))
    rows = np.flatnonzero(img[:, 64] > 0)
    assert rows[0] == 15 and rows[-1] == 111 and np.all(img[15:112] == 200)
    assert img[:15].max() == 0 and img[112:].max() == 0
    d = warp_depth(np.full((48, 64), 2.0, np.float32), m, (128, 128))
    assert np.all(d[15:112] == 2.0) and np.isnan(d[:15]).all() and np.isnan(d[112:]).all()


# -- point 15: distinct positions first under the 128 cap --------------------------------------------


def test_gknet_coco_lists_distinct_positions_first(tmp_path: Path) -> None:
    """60 positions with 3 jaw sizes each, listed as Jacquard does (one position's variants one
    after another): 180 annotations; the release's loader takes the first 128, which now hold all
    60 positions (stored order gave 43: 128 // 3 rounded up)."""
    lines = []
    for i in range(60):
        x, y, theta = 100 + 5 * (i % 10), 100 + 7 * (i // 10), -80 + 3 * i
        lines += [f"{x};{y};{theta};30;{jaw}" for jaw in (10, 15, 20)]
    _jacquard_folder(tmp_path / "src", 256, lines)
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "s.h5")))
    rep = export(ExportOptions(str(tmp_path / "s.h5"), str(tmp_path / "C"), "gknet-coco"))
    split = next(s for s, n in rep["splits"].items() if n)
    doc = json.loads((tmp_path / "C" / split / f"instances_grasps_{split}2018_filter.json").read_text())
    boxes = [a["bbox"] for a in doc["annotations"]]
    assert len(boxes) == 180
    position = [(round(b[0] + b[2] / 2, 3), round(b[1] + b[3] / 2, 3), round(b[4], 3)) for b in boxes]
    assert len(set(position[:128])) == 60 and len(set(position[:60])) == 60  # every position seen
    assert [b[3] for b in boxes[:60]] == [10.0] * 60  # the first jaw size of each, then the variants
    assert [b[3] for b in boxes[60:]] == [15.0, 20.0] * 60
    assert any(
        n.startswith("1 images have more than 128 grasps")
        and "60 of the 60 distinct positions in those images fit" in n
        for n in rep["notes"]
    ), rep["notes"]


def test_read_gknet_coco_reads_its_annotations_under_a_cap(store: Path, tmp_path: Path) -> None:
    from gkdata.export import read_gknet_coco

    out = tmp_path / "C"
    rep = export(ExportOptions(str(store), str(out), "gknet-coco"))
    split = next(s for s, n in rep["splits"].items() if n)
    ann = out / split / f"instances_grasps_{split}2018_filter.json"
    assert [i.key for i in read_gknet_coco(out)] == [f"0_{OBJ}"]
    ann.unlink()
    ann.symlink_to("/dev/zero")
    with pytest.raises(ExportError, match="is a device or socket, not a regular file"):
        list(read_gknet_coco(out))
    ann.unlink()
    ann.write_text('{"annotations": 5}')
    with pytest.raises(ExportError, match="not a gknet-coco annotation file"):
        list(read_gknet_coco(out))


def test_a_folder_that_appears_while_the_export_runs_is_kept(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without --overwrite, a folder made at -o meanwhile (by the user, by another export) is never
    replaced, even when it holds an export."""
    from gkdata.export import jacquard

    out = tmp_path / "H"
    real = jacquard.JacquardWriter.write

    def make_out_meanwhile(self, sample, split, where):  # noqa: ANN001
        out.mkdir(exist_ok=True)
        (out / "mine.txt").write_text("mine")
        return real(self, sample, split, where)

    monkeypatch.setattr(jacquard.JacquardWriter, "write", make_out_meanwhile)
    with pytest.raises(ExportError, match="appeared while the export ran") as exc:
        export(ExportOptions(str(store), str(out), "jacquard", workers=1))
    assert exc.value.io and (out / "mine.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["H"]


def test_overwrite_refuses_a_folder_it_cannot_list(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A subfolder that cannot be listed (no read permission; simulated, the tests may run as root)
    cannot be proven to hold only the export: refused, nothing removed."""
    out = tmp_path / "H"
    export(ExportOptions(str(store), str(out), "jacquard"))
    before = _tree(out)
    real = os.scandir

    def no_read(path):  # noqa: ANN001, ANN202
        if Path(path) == out / OBJ:
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)

    monkeypatch.setattr(os, "scandir", no_read)
    with pytest.raises(ExportError, match="cannot be listed \\(Permission denied\\)"):
        export(ExportOptions(str(store), str(out), "jacquard", overwrite=True))
    monkeypatch.undo()
    assert _tree(out) == before
