"""``gkdata review``: the prompt (driven through CliRunner input), the journal, resume after a kill,
``--apply`` / ``--list``, one reviewer at a time, and the .rrd read back with RrdReader."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr
from click.testing import CliRunner
from factories import write_jacquard

from gkcli.gkdata_cli import cli
from gkdata import curation as curate
from gkdata.curation import (
    CurationParams,
    JournalError,
    JournalLockedError,
    JournalWriter,
    coverage_ratio,
    decide,
    grasp_union_mask,
    journal_path,
    lock_path,
    ratios_for_store,
    read_journal,
    review_queue,
)
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.store import open_store

# keep-above 1 and drop-below 0: no rule decides, every image with a ratio is pending review
ALL_PENDING = ["--keep-above", "1", "--drop-below", "0"]


@pytest.fixture(scope="module")
def gen_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("rev")
    write_jacquard(root / "src", 4, 2, size=96, seed=5, smooth=True)
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "j.h5")))
    return root / "j.h5"


@pytest.fixture()
def store(gen_store: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "j.h5"
    shutil.copy(gen_store, dst)
    return dst


def queue_keys(store: Path, order: str = "ratio") -> list[str]:
    table, _ = ratios_for_store(store)
    state = read_journal(journal_path(store))
    return [
        d.key for d in review_queue(decide(table, CurationParams(1.0, 0.0), state.effective), order=order)
    ]


def invoke(args: list[str], input: str | None = None) -> Any:
    return CliRunner().invoke(cli, args, input=input)


def journal_lines(store: Path) -> list[dict[str, Any]]:
    return [json.loads(ln) for ln in journal_path(store).read_text().splitlines()]


def read_rrd(path: Path) -> dict[str, list[Any]]:
    """``entity path -> [record batch, ...]`` of a saved recording."""
    out: dict[str, list[Any]] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        out.setdefault(chunk.entity_path.lstrip("/"), []).append(chunk.to_record_batch())
    return out


def column(batches: list[Any], suffix: str) -> list[Any]:
    vals: list[Any] = []
    for b in batches:
        names = [n for n in b.schema.names if n.endswith(suffix)]
        assert names, (suffix, b.schema.names)
        vals += b.column(names[0]).to_pylist()
    return vals


# --------------------------------------------------------------------------------------------
# the prompt
# --------------------------------------------------------------------------------------------


def test_prompt_keep_reject_undo_skip_quit_then_resume(store: Path, tmp_path: Path) -> None:
    q = queue_keys(store)
    assert len(q) == 8
    rrd = tmp_path / "r.rrd"
    # keep #1; reject #2 as implausible (menu 2); undo it; reject #2 as sparse (typed); skip #3; quit at #4
    res = invoke(
        ["review", str(store), "--viewer", "save", "--rrd", str(rrd), "--reviewer", "ana", *ALL_PENDING],
        input="k\nr\n2\nu\nr\nsparse\ns\nq\n",
    )
    assert res.exit_code == 0, res.output
    assert (
        f"[1 of 8] {q[0]}" in res.output
        and f"[2 of 8] {q[1]}" in res.output
        and f"[3 of 8] {q[2]}" in res.output
    )
    assert f"[4 of 8] {q[3]}" in res.output and f"undone: {q[1]}" in res.output
    assert "4 decisions and 1 undo recorded" in res.output and "5 of 8 left" in res.output

    lines = journal_lines(store)
    schema = load_schema("review-journal")
    assert all(validate(ln, schema) == [] for ln in lines)
    assert lines[0]["format"] == "gkdata-review-journal" and lines[0]["store"] == "j.h5"
    got = [(ln["key"], ln["decision"], ln["reason"], ln["reviewer"]) for ln in lines[1:]]
    assert got == [
        (q[0], "keep", None, "ana"),
        (q[1], "reject", "implausible", "ana"),
        (q[1], "undo", None, "ana"),
        (q[1], "reject", "sparse", "ana"),
        (q[2], "skip", None, "ana"),
    ]
    eff = read_journal(journal_path(store)).effective
    assert {k: (e.decision, e.reason) for k, e in eff.items()} == {
        q[0]: ("keep", None),
        q[1]: ("reject", "sparse"),
        q[2]: ("skip", None),
    }

    # resume: the never-seen images first, the skipped one last
    left = queue_keys(store)
    assert left == q[3:] + [q[2]]
    res = invoke(
        [
            "review",
            str(store),
            "--viewer",
            "save",
            "--rrd",
            str(tmp_path / "r2.rrd"),
            "--reviewer",
            "ana",
            *ALL_PENDING,
        ],
        input="k\nq\n",
    )
    assert res.exit_code == 0, res.output
    assert f"[1 of 6] {q[3]}" in res.output and f"[2 of 6] {q[4]}" in res.output
    assert read_journal(journal_path(store)).effective[q[3]].decision == "keep"

    # build-ajd applies the reviewer's decisions over the rules, naming the reviewer
    code = invoke(
        [
            "build-ajd",
            str(store),
            "-o",
            str(tmp_path / "ajd.h5"),
            "--size",
            "64",
            *ALL_PENDING,
            "--report",
            str(tmp_path / "rep.csv"),
            "--json",
        ]
    )
    assert code.exit_code == 0, code.output
    rep = json.loads(code.stdout)
    assert (rep["kept"], rep["dropped"], rep["pending"]) == (2, 1, 5) and rep["decided_by"] == {
        "ana": 3,
        "rule": 5,
    }
    rows = {r.split(",")[0]: r.split(",") for r in (tmp_path / "rep.csv").read_text().splitlines()[1:]}
    assert (
        rows[q[0]][3:] == ["keep", "ana"]
        and rows[q[1]][3:] == ["drop", "ana"]
        and rows[q[2]][3:] == ["pending", "rule"]
    )  # a skip leaves the rule in force
    ajd = open_store(tmp_path / "ajd.h5")
    assert sorted(ajd.keys) == sorted([q[0], q[3]])
    assert ajd.extra(q[0])["origin"] == "ana" and ajd.extra(q[0])["decision"] == "keep"
    ajd.close()


def test_undo_across_sessions_puts_the_image_back_in_the_queue(store: Path, tmp_path: Path) -> None:
    q = queue_keys(store)
    assert (
        invoke(
            [
                "review",
                str(store),
                "--viewer",
                "save",
                "--rrd",
                str(tmp_path / "a.rrd"),
                "--reviewer",
                "bo",
                *ALL_PENDING,
            ],
            input="r\n1\nq\n",
        ).exit_code
        == 0
    )
    assert queue_keys(store)[0] == q[1]
    res = invoke(
        [
            "review",
            str(store),
            "--viewer",
            "save",
            "--rrd",
            str(tmp_path / "b.rrd"),
            "--reviewer",
            "bo",
            *ALL_PENDING,
        ],
        input="u\nq\n",
    )
    assert res.exit_code == 0 and f"{q[0]} was decided in an earlier session" in res.output
    assert q[0] not in read_journal(journal_path(store)).effective
    assert queue_keys(store) == q
    # nothing of mine left to undo
    res = invoke(
        [
            "review",
            str(store),
            "--viewer",
            "save",
            "--rrd",
            str(tmp_path / "c.rrd"),
            "--reviewer",
            "bo",
            *ALL_PENDING,
        ],
        input="u\nq\n",
    )
    assert "nothing to undo" in res.output


def test_bad_answers_are_asked_again(store: Path, tmp_path: Path) -> None:
    q = queue_keys(store)
    res = invoke(
        [
            "review",
            str(store),
            "--viewer",
            "save",
            "--rrd",
            str(tmp_path / "a.rrd"),
            "--reviewer",
            "cy",
            *ALL_PENDING,
        ],
        input="maybe\nr\n\nr\nlooks odd\nq\n",
    )
    assert res.exit_code == 0
    assert "'maybe'? type k, r, s, u or q" in res.output and "reject cancelled" in res.output
    e = read_journal(journal_path(store)).effective[q[0]]
    assert (e.decision, e.reason) == ("reject", "looks odd")


@pytest.mark.parametrize(
    ("answers", "lines"),
    [
        # q at the reason prompt: the reject is cancelled, back to the action prompt, k keeps
        ("r\nq\nk\nq\n", [("keep", None)]),
        # Q (any case) and 'quit' too; then a real reject with a menu number
        ("r\nQuit\nr\n2\nq\n", [("reject", "implausible")]),
        # end of input at the reason prompt: the reject is cancelled and (input over) the session quits
        ("r\n", []),
    ],
)
def test_q_or_nothing_at_the_reason_prompt_cancels_the_reject(
    store: Path, tmp_path: Path, answers: str, lines: list[tuple[str, Any]]
) -> None:
    q = queue_keys(store)
    args = ["review", str(store), "--viewer", "save", "--rrd", str(tmp_path / "a.rrd"), *ALL_PENDING]
    res = invoke([*args, "--reviewer", "cy"], input=answers)
    assert res.exit_code == 0, res.output
    assert "q or empty: cancel the reject" in res.output and "reject cancelled" in res.output
    recorded = [(ln["key"], ln["decision"], ln["reason"]) for ln in journal_lines(store)[1:]]
    # what was recorded is exactly the answers after the cancel, on the first image; never reason 'q'
    assert recorded == [(q[0], d, r) for d, r in lines]


def test_end_of_input_quits_cleanly(store: Path, tmp_path: Path) -> None:
    res = invoke(
        [
            "review",
            str(store),
            "--viewer",
            "save",
            "--rrd",
            str(tmp_path / "a.rrd"),
            "--reviewer",
            "cy",
            *ALL_PENDING,
        ],
        input="k\n",
    )
    assert res.exit_code == 0 and "1 decision recorded" in res.output and "7 of 8 left" in res.output


def test_nothing_pending(store: Path) -> None:
    res = invoke(["review", str(store), "--viewer", "save", "--keep-above", "0", "--drop-below", "0"])
    assert res.exit_code == 0 and "nothing pending review" in res.output
    assert not journal_path(store).exists()


# --------------------------------------------------------------------------------------------
# the recording
# --------------------------------------------------------------------------------------------


def test_saved_recording_has_every_part_of_each_item(store: Path, tmp_path: Path) -> None:
    q = queue_keys(store)
    rrd = tmp_path / "r.rrd"
    assert (
        invoke(
            ["review", str(store), "--viewer", "save", "--rrd", str(rrd), "--reviewer", "ana", *ALL_PENDING],
            input="k\ns\nq\n",
        ).exit_code
        == 0
    )
    rows = read_rrd(rrd)
    s = open_store(store)
    for pos, key in enumerate(q[:3], start=1):  # shown: the two decided and the one quit at
        paths = curate.review_paths(key)
        assert set(paths.values()) <= set(rows)
        sample = s[key]
        obj = sample.mask > 0
        union = grasp_union_mask(sample.grasps, obj.shape)
        covered = np.asarray(column(rows[paths["covered"]], "SegmentationImage:buffer")[0][0], np.uint8)
        uncovered = np.asarray(column(rows[paths["uncovered"]], "SegmentationImage:buffer")[0][0], np.uint8)
        assert covered.size == uncovered.size == obj.size
        assert np.count_nonzero(covered) == np.count_nonzero(obj & union)
        assert np.count_nonzero(uncovered) == np.count_nonzero(obj & ~union)
        assert np.count_nonzero(covered) + np.count_nonzero(uncovered) == np.count_nonzero(obj)
        strips = column(rows[paths["grasps"]], "LineStrips2D:strips")[0]
        assert len(strips) == len(sample.grasps) and all(len(st) == 5 for st in strips)
        (text,) = column(rows[paths["info"]], "TextDocument:text")[0]
        ratio = coverage_ratio(sample.grasps, sample.mask)
        assert key in text and f"ratio: {ratio:.3f}" in text and f"grasps: {len(sample.grasps)}" in text
        assert f"queue: {pos} of 8" in text
        assert column(rows[paths["rgb"]], "Image:buffer")
    assert curate.review_paths(q[3])["rgb"] not in rows  # never shown
    assert "review" in rows  # the annotation context
    s.close()


def test_web_viewer_binds_loopback_only(monkeypatch: pytest.MonkeyPatch) -> None:
    from gkdata import viz

    sinks: list[dict[str, Any]] = []
    cmds: list[list[str]] = []
    real_sink = getattr(rr, viz.server_sink_name())

    class FakeProc:
        def __init__(self, cmd: list[str], **kw: Any) -> None:
            cmds.append(cmd)

        def poll(self) -> int:
            return 0

    def spy(*a: Any, **kw: Any) -> Any:
        sinks.append(kw)
        return real_sink(*a, **kw)

    monkeypatch.setattr(rr, viz.server_sink_name(), spy)
    monkeypatch.setattr(subprocess, "Popen", FakeProc)
    import socket

    ports = []
    for _ in range(2):
        with socket.socket() as so:
            so.bind(("127.0.0.1", 0))
            ports.append(so.getsockname()[1])
    v = curate.open_review_viewer("web", web_port=ports[0], grpc_port=ports[1])
    try:
        assert sinks == [{"bind_ip": "127.0.0.1", "port": ports[1]}]
        assert (
            cmds[0][1:5] == ["--serve-web", "--bind", viz.LOCALHOST, "--web-viewer-port"]
            and viz.LOCALHOST == "127.0.0.1"
        )
        assert v.url is not None and v.url.startswith(f"http://127.0.0.1:{ports[0]}/")
    finally:
        v.close()


# --------------------------------------------------------------------------------------------
# --apply and --list
# --------------------------------------------------------------------------------------------


def test_apply_csv_records_good_lines_and_reports_bad_ones(store: Path, tmp_path: Path) -> None:
    q = queue_keys(store)
    csv_path = tmp_path / "d.csv"
    csv_path.write_bytes(
        (
            "key,decision,reason,reviewer\r\n"
            f"{q[0]},keep,,ana\r\n"
            f"{q[1]},reject,one_sided,bo\r\n"
            f"{q[2]},reject,,bo\r\n"
            "nope,keep,,ana\r\n"
            f"{q[3]},maybe,,ana\r\n"
            f"{q[4]},keep\r\n"
            "\r\n"
            f"{q[5]},reject,orientation_dependent,\r\n"
        ).encode()
    )
    res = invoke(["review", str(store), "--apply", str(csv_path), "--reviewer", "lead", "--json"])
    assert res.exit_code == 1
    out = json.loads(res.stdout)
    assert out["recorded"] == 3 and len(out["bad_lines"]) == 4
    bad = "\n".join(out["bad_lines"])
    assert f"{csv_path}:4: a reject needs a reason" in bad and f"{csv_path}:5: no sample 'nope'" in bad
    assert f"{csv_path}:6: decision must be keep or reject (value 'maybe')" in bad
    assert f"{csv_path}:7: expected 4 columns" in bad
    eff = read_journal(journal_path(store)).effective
    assert {k: (e.decision, e.reviewer, e.reason) for k, e in eff.items()} == {
        q[0]: ("keep", "ana", None),
        q[1]: ("reject", "bo", "one_sided"),
        q[5]: ("reject", "lead", "orientation_dependent"),
    }
    assert all(validate(ln, load_schema("review-journal")) == [] for ln in journal_lines(store))


def test_apply_csv_needs_the_header(store: Path, tmp_path: Path) -> None:
    p = tmp_path / "d.csv"
    p.write_text("key,decision\nx,keep\n")
    res = invoke(["review", str(store), "--apply", str(p)])
    assert res.exit_code == 2 and f"{p}:1: expected the header key,decision,reason,reviewer" in res.output


def test_list_json_is_the_queue(store: Path) -> None:
    res = invoke(["review", str(store), "--list", "--json", *ALL_PENDING])
    assert res.exit_code == 0
    out = json.loads(res.stdout)
    q = queue_keys(store)
    assert out["pending"] == 8 and [x["key"] for x in out["queue"]] == q
    assert [x["position"] for x in out["queue"]] == list(range(1, 9))
    ratios = [x["ratio"] for x in out["queue"]]
    assert ratios == sorted(ratios)  # lowest coverage first
    res = invoke(["review", str(store), "--list", "--order", "key", *ALL_PENDING])
    assert res.exit_code == 0 and "pending review" in res.output
    assert queue_keys(store, "key") == sorted(q)


# --------------------------------------------------------------------------------------------
# one reviewer at a time; kill and resume; a torn journal
# --------------------------------------------------------------------------------------------


def test_same_reviewer_twice_is_refused_others_review_beside(store: Path, tmp_path: Path) -> None:
    """Two processes under one reviewer name are refused (the second names the first's pid and
    host); another name reviews the same store at the same time, into the same journal."""
    first = queue_keys(store)[0]
    with JournalWriter(store, reviewer="ana") as ana:
        with pytest.raises(
            JournalLockedError, match=f"being reviewed by 'ana' already \\(pid {os.getpid()} on "
        ):
            JournalWriter(store, reviewer="ana")
        res = invoke(
            [
                "review",
                str(store),
                "--viewer",
                "save",
                "--rrd",
                str(tmp_path / "a.rrd"),
                "--reviewer",
                "ana",
                *ALL_PENDING,
            ],
            input="k\n",
        )
        assert (
            res.exit_code == 3
            and "being reviewed by 'ana' already" in res.output
            and "one process per reviewer name" in res.output
        )
        res = invoke(["review", str(store), "--apply", str(tmp_path / "none.csv")])
        assert res.exit_code == 2  # a missing CSV is a usage error before any lock
        with JournalWriter(store, reviewer="bo") as bo:  # beside ana
            bo.record(first, "keep")
        ana.record(first, "reject", reason="sparse")
        assert [(e.reviewer, e.decision) for e in ana.state.entries] == [("bo", "keep"), ("ana", "reject")]
    st = read_journal(journal_path(store))
    assert [(e.reviewer, e.decision, e.line) for e in st.entries] == [("bo", "keep", 2), ("ana", "reject", 3)]
    # released: ana may start again
    with JournalWriter(store, reviewer="ana") as w:
        w.record(first, "undo")
    assert read_journal(journal_path(store)).effective[first].reviewer == "bo"


def _wait_for(cond: Any, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        time.sleep(0.05)


def test_kill_a_review_process_and_resume(store: Path, tmp_path: Path) -> None:
    q = queue_keys(store)
    cmd = [
        sys.executable,
        "-m",
        "gkcli.gkdata_cli",
        "review",
        str(store),
        "--viewer",
        "save",
        "--rrd",
        str(tmp_path / "a.rrd"),
        "--reviewer",
        "ana",
        *ALL_PENDING,
    ]
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=Path(__file__).resolve().parents[1],
        start_new_session=True,
    )
    try:
        assert proc.stdin is not None
        proc.stdin.write(b"k\nr\n1\n")
        proc.stdin.flush()
        _wait_for(
            lambda: journal_path(store).exists() and len(journal_path(store).read_text().splitlines()) == 3
        )
        # while it runs, nobody else may review
        with pytest.raises(JournalLockedError, match="'ana'"):
            JournalWriter(store, reviewer="ana")
        proc.stdin.write(b"r\n")  # a decision being typed: reason not yet given
        proc.stdin.flush()
        time.sleep(0.3)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    st = read_journal(journal_path(store))
    assert st.truncated is None and [(e.key, e.decision) for e in st.entries] == [
        (q[0], "keep"),
        (q[1], "reject"),
    ]
    # the lock died with the process: the next review continues at the third image
    res = invoke(
        [
            "review",
            str(store),
            "--viewer",
            "save",
            "--rrd",
            str(tmp_path / "b.rrd"),
            "--reviewer",
            "ana",
            *ALL_PENDING,
        ],
        input="k\nq\n",
    )
    assert res.exit_code == 0 and f"[1 of 6] {q[2]}" in res.output
    assert [(e.key, e.decision) for e in read_journal(journal_path(store)).entries][-1] == (q[2], "keep")


def test_torn_last_line_is_ignored_and_cut(store: Path) -> None:
    q = queue_keys(store)
    with JournalWriter(store, reviewer="ana") as w:
        w.record(q[0], "keep")
    with open(journal_path(store), "ab") as f:
        f.write(b'{"key": "' + q[1].encode() + b'", "decision": "rej')  # killed mid-write
    st = read_journal(journal_path(store))
    assert st.truncated is not None and ":3: truncated last line ignored" in st.truncated
    assert [e.key for e in st.entries] == [q[0]]
    with JournalWriter(store, reviewer="ana") as w:
        w.record(q[1], "skip")
    lines = journal_lines(store)
    assert [ln.get("decision") for ln in lines[1:]] == ["keep", "skip"]
    assert read_journal(journal_path(store)).truncated is None


def test_malformed_journal_names_file_and_line(store: Path, tmp_path: Path) -> None:
    jp = journal_path(store)
    jp.write_text(
        '{"format": "gkdata-review-journal", "format_version": "1.0", "store": "j.h5", "created": "x"}\n'
        "not json\n"
        '{"key": "a", "decision": "keep", "reason": null, "reviewer": "ana", "time": "t"}\n'
    )
    with pytest.raises(JournalError, match=f"{jp}:2: not a JSON line"):
        read_journal(jp)
    res = invoke(["build-ajd", str(store), "-o", str(tmp_path / "a.h5")])
    assert res.exit_code == 3 and f"{jp}:2" in res.output
    jp.write_text(
        '{"format": "gkdata-review-journal", "format_version": "2.0", "store": "j.h5", "created": "x"}\n'
    )
    with pytest.raises(JournalError, match="newer than this gkdata reads"):
        read_journal(jp)
    jp.write_text(
        '{"format": "gkdata-review-journal", "format_version": "1.0", "store": "j.h5", "created": "x"}\n'
        '{"key": "a", "decision": "maybe", "reason": null, "reviewer": "ana", "time": "t"}\n'
        '{"key": "a", "decision": "keep", "reason": null, "reviewer": "ana", "time": "t"}\n'
    )
    with pytest.raises(JournalError, match=f"{jp}:2: unknown decision 'maybe'"):
        read_journal(jp)
    assert lock_path(store).name == "j.h5.review.lock"


def test_bad_reviewer_name_is_a_usage_error(store: Path) -> None:
    res = invoke(["review", str(store), "--list", "--reviewer", "two words"])
    assert res.exit_code == 2
