"""Problems shown where they happen: the ingest table and ``--json`` name every bad file, ``gkdata
info --problems`` lists what a store recorded, and the decoders' own messages (libpng, libtiff via
OpenCV) never reach the terminal but end up in the problem's record."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from factories import write_cornell

from gkcli.gkdata_cli import cli
from gkcli.ingest_cli import PROBLEMS_SHOWN
from gkdata.readers.common import SampleError, decode_image
from gkdata.schemas import load_schema, validate

ROOT = Path(__file__).resolve().parent.parent

#: (file, line, kind, action) of every problem the broken tree below causes, skipped samples first
EXPECTED = [
    ("01/pcd0100r.png", None, "unreadable_image", "sample skipped"),  # truncated PNG
    ("01/pcd0102r.png", None, "wrong_size", "sample skipped"),  # 320x240, not 640x480
    ("01/pcd0103cneg.txt", None, "missing_file", "sample skipped"),  # grasp files without their image
    ("01/pcd0101cpos.txt", 13, "incomplete_rectangle", "grasp dropped"),  # the garbage line
    ("01/pcd0104cpos.txt", 1, "non_utf8", "read as Latin-1"),
    ("01/pcd0104cpos.txt", 1, "malformed_line", "grasp dropped"),  # the corner line the bytes broke
]


def broken_cornell(root: Path) -> Path:
    """Six Cornell frames (no depth), five of them broken in the ways users meet."""
    write_cornell(root, 6, seed=1, pcd=False)
    f = root / "01"
    png = (f / "pcd0100r.png").read_bytes()
    (f / "pcd0100r.png").write_bytes(png[:-20])  # cut inside the last chunk: libpng complains on fd 2
    (f / "pcd0101cpos.txt").write_bytes((f / "pcd0101cpos.txt").read_bytes() + b"garbage here\r\n")
    cv2.imwrite(str(f / "pcd0102r.png"), np.zeros((240, 320, 3), np.uint8))
    (f / "pcd0103r.png").unlink()
    (f / "pcd0104cpos.txt").write_bytes(b"\xff\xfe" + (f / "pcd0104cpos.txt").read_bytes())
    return root


@pytest.fixture(scope="module")
def broken(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    root = tmp_path_factory.mktemp("broken")
    src = broken_cornell(root / "src")
    store = root / "c.h5"
    res = CliRunner().invoke(cli, ["ingest", "cornell", str(src), "-o", str(store), "--json"])
    assert res.exit_code == 0, res.output
    return src, store, json.loads(res.stdout)


def _without_depth_warnings(rows: list[dict]) -> list[tuple]:
    return [
        (r["file"], r["line"], r["kind"], r["action"])
        for r in rows
        if not (r["kind"] == "missing_file" and r["action"] == "sample kept")
    ]


def test_json_report_lists_every_problem_with_what_was_done(broken: tuple[Path, Path, dict]) -> None:
    _, _, rep = broken
    assert validate(rep, load_schema("ingest-report")) == []
    rows = rep["problem_list"]
    assert len(rows) == rep["problems"] == rep["errors"] + rep["warnings"] == 9
    assert _without_depth_warnings(rows) == EXPECTED
    # the three frames without depth are kept, each with its warning
    assert sorted(r["key"] for r in rows if (r["kind"], r["action"]) == ("missing_file", "sample kept")) == [
        "pcd0101",
        "pcd0104",
        "pcd0105",
    ]
    assert {r["key"] for r in rows if r["action"] == "sample skipped"} == {"pcd0100", "pcd0102", "pcd0103"}
    assert rep["skipped"] == 3 and rep["samples"] == 3
    byfile = {(r["file"], r["kind"]): r for r in rows}
    assert byfile[("01/pcd0102r.png", "wrong_size")]["value"] == "320x240"
    assert byfile[("01/pcd0101cpos.txt", "incomplete_rectangle")]["value"] == "garbage here"
    assert byfile[("01/pcd0104cpos.txt", "non_utf8")]["value"].startswith("b'\\xff\\xfe")
    # what libpng printed is in the record
    assert (
        "the decoder said: libpng error: PNG input buffer is incomplete"
        in byfile[("01/pcd0100r.png", "unreadable_image")]["message"]
    )


def test_store_keeps_the_report_without_the_list(broken: tuple[Path, Path, dict]) -> None:
    from gkdata.store import open_store

    _, store, rep = broken
    s = open_store(store)
    kept = s.ingest_report
    assert "problem_list" not in kept and kept["problems"] == len(s.problems) == len(rep["problem_list"])
    assert validate(kept, load_schema("ingest-report")) == []  # reports without the list stay valid
    s.close()


def test_ingest_table_names_the_files(broken: tuple[Path, Path, dict], tmp_path: Path) -> None:
    src, _, _ = broken
    res = CliRunner().invoke(
        cli, ["ingest", "cornell", str(src), "-o", str(tmp_path / "t.h5")], env={"COLUMNS": "200"}
    )
    assert res.exit_code == 0, res.output
    assert "3 samples skipped; 9 problems" in res.output
    lines = res.output.splitlines()
    for file, line, kind, action in EXPECTED:
        where = file + (f":{line}" if line else "")
        assert any(where in ln and kind in ln and action in ln for ln in lines), (where, kind)
    assert "the decoder said: libpng error:" in res.output  # (the rest of the message may wrap)
    assert "more: gkdata info" not in res.output  # 9 problems: all shown


def test_ingest_table_shows_the_first_20_and_points_to_info(tmp_path: Path) -> None:
    src = tmp_path / "src"
    write_cornell(src, 2, seed=2, pcd=False)
    cpos = src / "01" / "pcd0100cpos.txt"
    cpos.write_bytes(cpos.read_bytes() + b"NaN NaN\r\n" * 4 * 30)  # 30 NaN rectangles: 30 nan_corner problems
    store = tmp_path / "c.h5"
    res = CliRunner().invoke(cli, ["ingest", "cornell", str(src), "-o", str(store)], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    rep = json.loads(CliRunner().invoke(cli, ["info", str(store), "--problems", "--json"]).stdout)
    total = rep["problems"]
    assert total > PROBLEMS_SHOWN
    assert f"... and {total - PROBLEMS_SHOWN} more: gkdata info {store} --problems" in res.output
    shown = [
        ln
        for ln in res.output.splitlines()
        if "01/pcd01" in ln and ("grasp dropped" in ln or "sample kept" in ln)
    ]
    assert len(shown) == PROBLEMS_SHOWN


def test_info_problems_lists_the_store_records(broken: tuple[Path, Path, dict]) -> None:
    from gkdata.store import open_store

    _, store, rep = broken
    r = CliRunner()
    res = r.invoke(cli, ["info", str(store), "--problems", "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["problems"] == 9 and d["kinds"] is None and d["problem_list"] == rep["problem_list"]
    s = open_store(store)
    assert sorted(json.dumps(p.to_dict(), sort_keys=True) for p in s.problems) == sorted(
        json.dumps({k: v for k, v in x.items() if k != "action"}, sort_keys=True) for x in d["problem_list"]
    )
    s.close()
    # --kind filters (repeatable); an absent kind gives an empty list, not an error
    d = json.loads(
        r.invoke(
            cli, ["info", str(store), "--problems", "--kind", "wrong_size", "--kind", "non_utf8", "--json"]
        ).stdout
    )
    assert [(x["file"], x["kind"]) for x in d["problem_list"]] == [
        ("01/pcd0102r.png", "wrong_size"),
        ("01/pcd0104cpos.txt", "non_utf8"),
    ]
    assert d["problems"] == 2 and d["kinds"] == ["wrong_size", "non_utf8"]
    res = r.invoke(cli, ["info", str(store), "--problems", "--kind", "too_large"])
    assert (
        res.exit_code == 0
        and "no problems of kind too_large recorded" in res.output
        and "wrong_size" in res.output
    )
    # the table: every file named
    res = r.invoke(cli, ["info", str(store), "--problems"], env={"COLUMNS": "200"})
    assert res.exit_code == 0 and "9 problems; 3 samples skipped" in res.output
    for file, _line, kind, action in EXPECTED:
        assert any(file in ln and kind in ln and action in ln for ln in res.output.splitlines()), (file, kind)
    # --kind without --problems is a usage error
    res = r.invoke(cli, ["info", str(store), "--kind", "wrong_size"])
    assert res.exit_code == 2 and "add --problems" in res.output


def test_info_problems_of_a_clean_store(tmp_path: Path) -> None:
    src = tmp_path / "src"
    write_cornell(src, 2, seed=3)
    store = tmp_path / "c.h5"
    assert CliRunner().invoke(cli, ["ingest", "cornell", str(src), "-o", str(store)]).exit_code == 0
    res = CliRunner().invoke(cli, ["info", str(store), "--problems"])
    assert res.exit_code == 0 and res.output.strip() == f"{store}: no problems recorded at ingest"
    d = json.loads(CliRunner().invoke(cli, ["info", str(store), "--problems", "--json"]).stdout)
    assert d == {"store": str(store), "problems": 0, "kinds": None, "problem_list": []}


def _truncated_png() -> bytes:
    ok, png = cv2.imencode(".png", np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8))
    assert ok
    return png.tobytes()[:-20]


def test_plain_opencv_prints_on_fd2_and_decode_image_catches_it(tmp_path: Path) -> None:
    """The control: OpenCV itself prints libpng's error on the C-level stderr (so the test below
    means something); decode_image keeps fd 2 quiet and puts the words in the problem."""
    (tmp_path / "t.png").write_bytes(_truncated_png())
    plain = subprocess.run(
        [
            sys.executable,
            "-c",
            "import cv2, numpy as np, sys; "
            "print(cv2.imdecode(np.fromfile(sys.argv[1], np.uint8), -1) is None)",
            str(tmp_path / "t.png"),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert plain.stdout.strip() == "True" and "libpng error: PNG input buffer is incomplete" in plain.stderr
    ours = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from gkdata.readers.common import decode_image, SampleError\n"
            "try:\n    decode_image(open(sys.argv[1], 'rb').read(), file='t.png', key='k', mode='rgb')\n"
            "except SampleError as e:\n    print(e.problem.message)",
            str(tmp_path / "t.png"),
        ],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    assert ours.stderr == ""
    assert ours.stdout.strip().endswith("the decoder said: libpng error: PNG input buffer is incomplete")


def test_ingest_subprocess_keeps_the_terminal_clean(tmp_path: Path) -> None:
    src = broken_cornell(tmp_path / "src")
    env = dict(os.environ, COLUMNS="200")
    for workers in ("1", "2"):
        out = tmp_path / f"c{workers}.h5"
        p = subprocess.run(
            [
                sys.executable,
                "-m",
                "gkcli.gkdata_cli",
                "ingest",
                "cornell",
                str(src),
                "-o",
                str(out),
                "--workers",
                workers,
                "--json",
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            env=env,
        )
        assert p.returncode == 0, p.stderr
        assert "libpng" not in p.stderr and "PNG input buffer" not in p.stderr and "WARN" not in p.stderr, (
            p.stderr
        )
        rep = json.loads(p.stdout)
        msg = next(r["message"] for r in rep["problem_list"] if r["file"] == "01/pcd0100r.png")
        assert msg.endswith("the decoder said: libpng error: PNG input buffer is incomplete")


def test_decoder_warning_on_a_good_decode_is_recorded(monkeypatch: pytest.MonkeyPatch) -> None:
    """A decode that succeeds while the decoder prints something: a decoder_warning problem."""
    import gkdata.readers.common as common

    ok, png = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    real = common.cv2.imdecode

    def chatty(buf: np.ndarray, flags: int) -> np.ndarray:
        os.write(2, b"libpng warning: iCCP: known incorrect sRGB profile\n")
        return real(buf, flags)

    monkeypatch.setattr(common.cv2, "imdecode", chatty)
    problems: list = []
    img = decode_image(png.tobytes(), file="a.png", key="k", mode="rgb", problems=problems)
    assert img.shape == (4, 4, 3)
    assert [(p.kind, p.severity, p.file, p.message) for p in problems] == [
        (
            "decoder_warning",
            "warning",
            "a.png",
            "decoded, with a warning: libpng warning: iCCP: known incorrect sRGB profile",
        )
    ]
    # the capture file is emptied: the next decode says nothing
    monkeypatch.setattr(common.cv2, "imdecode", real)
    decode_image(png.tobytes(), file="b.png", key="k", mode="rgb", problems=problems)
    assert len(problems) == 1
    with pytest.raises(SampleError) as exc:
        decode_image(_truncated_png(), file="c.png", key="k", mode="rgb", problems=problems)
    assert exc.value.problem.message.endswith(
        "the decoder said: libpng error: PNG input buffer is incomplete"
    )


def test_opencv_log_prefix_is_removed() -> None:
    from gkdata.readers.common import DECODER_TEXT_CAP, _decoder_text

    raw = (
        b"[ WARN:0@0.132] global grfmt_png.cpp:792 readFromStreamOrBuffer PNG input buffer is incomplete\n"
        b"[ERROR:0@0.191] global grfmt_tiff.cpp:117 TIFF_Error TIFFReadDirectory: Failed to read directory at offset 16392\n"
        b"libpng error: Read Error\n\n"
    )
    assert _decoder_text(raw) == (
        "PNG input buffer is incomplete; TIFFReadDirectory: Failed to read directory at "
        "offset 16392; libpng error: Read Error"
    )
    assert len(_decoder_text(b"x" * 5000)) == DECODER_TEXT_CAP
