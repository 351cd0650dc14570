"""The per-grasp review in the journal (format 1.2): grasp lines, their votes (majority, tie
pending, undo, skip), a 1.1 journal written before them still read, the queue of images with
findings in its stated order, --stats' agreement per grasp, and the per-grasp CSV."""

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
from factories import write_jacquard

from gkdata.curation import JournalError, JournalWriter, journal_path, read_journal, stats_of, try_claim
from gkdata.curation.grasp_checks_store import check_store, write_grasp_checks
from gkdata.curation.grasp_review import (
    GraspReviewUsageError,
    apply_grasp_csv,
    grasp_edits,
    grasp_queue,
    load_grasp_review,
    needs_grasp_vote,
    open_items,
)
from gkdata.grasp_checks import CheckSettings
from gkdata.grasp_ids import grasp_ids
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.store import open_store

FIXTURES = Path(__file__).parent / "fixtures"
REPO = Path(__file__).resolve().parents[1]
GOOD = ["48;48;0;50;10", "48;40;0;50;12"]  # across the object (cols 32..63), fingers off it
OFF = "10;85;0;20;8"  # in the background's corner: off_object and cannot_close
EDGE = "85;10;90;20;8"  # vertical opening from y = 0 to 20 at the top edge: also degenerate
CKPT = {"sha256": "ab" * 32, "name": "demo.pt"}
SUGG = {"values": [48.0, 60.0, 50.0, 10.0, 0.0], "score": 0.9, "checkpoint": CKPT}


def _grasp_file(root: Path, key: str) -> Path:
    return next(root.rglob(f"{key}_grasps.txt"))


@pytest.fixture(scope="module")
def gen_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four images of a 96 px object (mask rows 24..71, cols 32..63): 0_A with two good grasps,
    the off-object one and the edge one; 1_A with the good ones and the off-object one; the
    object B's two images with the good ones only. Findings stored by check-grasps."""
    root = tmp_path_factory.mktemp("gr")
    write_jacquard(root / "src", 2, 2, size=96, seed=3, smooth=True)
    objs = sorted({p.name.split("_")[1] for p in (root / "src").rglob("*_grasps.txt")})
    a = objs[0]
    for f in (root / "src").rglob("*_grasps.txt"):
        lines = list(GOOD)
        if f.name.split("_")[1] == a:
            lines.append(OFF)
            if f.name.startswith("0_"):
                lines.append(EDGE)
        f.write_text("\n".join(lines) + "\n")
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "j.h5")))
    write_grasp_checks(root / "j.h5", check_store(open_store(root / "j.h5"), CheckSettings()))
    return root / "j.h5"


@pytest.fixture()
def store(gen_store: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "j.h5"
    shutil.copy(gen_store, dst)
    return dst


def ids_of(store: Path, key: str) -> list[str]:
    with open_store(store) as s:
        return grasp_ids(key, s.read(key, "grasps")["grasps"])


def keys_of(store: Path) -> list[str]:
    with open_store(store) as s:
        return list(s.keys)


def test_a_journal_of_format_1_1_is_read_as_it_was_and_can_be_appended_to(tmp_path: Path) -> None:
    # written by gkdata before the per-grasp lines (format 1.1), copied verbatim
    j = tmp_path / "j.h5.review.jsonl"
    shutil.copy(FIXTURES / "review-journal-1.1.jsonl", j)
    st = read_journal(j)
    assert st.header["format_version"] == "1.1"
    got = {k: (e.decision, e.reviewer, e.reason) for k, e in st.effective.items()}
    # by hand from the fixture's lines: ana keeps 0, ana and bo reject 1, ana skips 2, bo's keep of 3
    # undone, 4 rejected from a CSV
    assert got == {
        "0_aaa": ("keep", "ana", None),
        "1_bbb": ("reject", "ana,bo", "implausible"),
        "2_ccc": ("skip", "ana", None),
        "4_eee": ("reject", "ana", "free text reason"),
    }
    assert st.grasp_votes == {} and st.grasp_effective == {}
    assert [e.source for e in st.entries].count("csv") == 1
    (tmp_path / "j.h5").write_bytes(b"")
    with JournalWriter(tmp_path / "j.h5", reviewer="cy") as w:
        w.record("0_aaa", "grasp_drop", grasp="0123456789ab", reason="off_object")
    st2 = read_journal(j)
    assert {k: e.decision for k, e in st2.effective.items()} == {k: v[0] for k, v in got.items()}
    assert st2.grasp_effective[("0_aaa", "0123456789ab")].decision == "grasp_drop"
    schema = load_schema("review-journal")
    for line in j.read_text().splitlines():
        assert validate(json.loads(line), schema) == []


def test_grasp_votes_settle_by_majority_a_tie_stays_pending_undo_and_skip(tmp_path: Path) -> None:
    s = tmp_path / "s.h5"
    s.write_bytes(b"")
    g1, g2, g3 = "aaaaaaaaaaaa", "bbbbbbbbbbbb", "cccccccccccc~2"
    with JournalWriter(s, reviewer="ana", also_as=["bo", "cy"]) as w:
        w.record("k", "grasp_drop", grasp=g1, reason="off_object")
        w.record("k", "grasp_keep", grasp=g1, reviewer="bo")  # 1 : 1 -> conflict
        w.record("k", "grasp_skip", grasp=g2)
        w.record("k", "grasp_add", grasp=g3, suggestion=SUGG, reviewer="bo")
        w.record("k", "keep")  # the image's own vote stays apart
    st = read_journal(journal_path(s))
    e1 = st.grasp_effective[("k", g1)]
    assert (e1.decision, e1.reviewer) == ("conflict", "ana,bo")
    assert st.grasp_effective[("k", g2)].decision == "grasp_skip"
    add = st.grasp_effective[("k", g3)]
    assert add.decision == "grasp_add" and add.suggestion["values"] == SUGG["values"]
    assert st.effective["k"].decision == "keep" and st.votes["k"].keys() == {"ana"}
    with JournalWriter(s, reviewer="cy") as w:
        w.record("k", "grasp_drop", grasp=g1, reason="my own words")  # 2 : 1 -> dropped
    st = read_journal(journal_path(s))
    e1 = st.grasp_effective[("k", g1)]
    assert (e1.decision, e1.reviewer, e1.reason) == ("grasp_drop", "ana,cy", "my own words")
    with JournalWriter(s, reviewer="cy") as w:
        w.record("k", "grasp_undo", grasp=g1)  # back to the tie
    st = read_journal(journal_path(s))
    assert st.grasp_effective[("k", g1)].decision == "conflict"
    assert st.recent["cy"] == []
    # what each reviewer's next undo takes back, image and grasp decisions in one order
    assert st.recent["ana"] == [("k", g1), ("k", g2), ("k", None)]
    edits = grasp_edits(st)
    assert list(edits) == ["k"] and edits["k"].drops == {} and [e.grasp for e in edits["k"].adds] == [g3]


@pytest.mark.parametrize(
    "line, what",
    [
        ({"decision": "grasp_drop", "grasp": "aaaaaaaaaaaa", "reason": None}, "needs a reason"),
        ({"decision": "grasp_keep", "grasp": "nothex"}, "not a grasp content id"),
        ({"decision": "grasp_add", "grasp": "aaaaaaaaaaaa"}, "carries a suggestion"),
        ({"decision": "drop"}, "unknown decision 'drop' for an image"),
        ({"decision": "keep", "grasp": "aaaaaaaaaaaa"}, "unknown decision 'keep' for a grasp"),
        (
            {
                "decision": "grasp_add",
                "grasp": "aaaaaaaaaaaa",
                "suggestion": {**SUGG, "values": [1, 2, 0, 4, 5]},
            },
            "w > 0",
        ),
    ],
)
def test_a_bad_grasp_line_is_one_error_naming_file_and_line(tmp_path: Path, line: dict, what: str) -> None:
    j = tmp_path / "s.h5.review.jsonl"
    head = {
        "format": "gkdata-review-journal",
        "format_version": "1.2",
        "store": "s.h5",
        "created": "2026-01-01T00:00:00Z",
    }
    obj = {"key": "k", "reason": None, "reviewer": "ana", "time": "2026-01-01T00:00:01Z", **line}
    j.write_text(json.dumps(head) + "\n" + json.dumps(obj) + "\n" + json.dumps(obj | {"key": "z"}) + "\n")
    with pytest.raises(JournalError) as ei:
        read_journal(j)
    assert f"{j}:2:" in str(ei.value) and what in str(ei.value)


def test_the_queue_holds_the_images_with_findings_most_flagged_first(store: Path) -> None:
    keys = keys_of(store)
    r = load_grasp_review(store)
    # by hand: the image with OFF and EDGE (2 flagged), then the one with OFF (1); B's have none
    a0, a1 = [k for k in keys if k.startswith("0_")][0], [k for k in keys if k.startswith("1_")][0]
    q = grasp_queue(r, "ana")
    assert [im.key for im in q] == [a0, a1]
    assert [im.flagged for im in q] == [2, 1]
    ids = ids_of(store, a0)
    assert [t.grasp for t in q[0].items] == ids[2:4]  # stored order: GOOD, GOOD, OFF, EDGE
    assert set(q[0].items[0].findings) == {"off_object", "cannot_close"}
    assert "degenerate" in q[0].items[1].findings
    only = grasp_queue(load_grasp_review(store, rules=["degenerate"]), "ana")
    assert [im.key for im in only] == [a0] and [t.grasp for t in only[0].items] == [ids[3]]


def test_votes_needed_per_grasp_follow_the_overlap_and_skipped_images_come_last(store: Path) -> None:
    r = load_grasp_review(store)
    q = grasp_queue(r, "ana")
    a0, a1 = q[0].key, q[1].key
    with JournalWriter(store, reviewer="ana") as w:
        for t in q[0].items:
            w.record(a0, "grasp_skip", grasp=t.grasp)
        w.record(a1, "grasp_drop", grasp=q[1].items[0].grasp, reason="off_object")
    r = load_grasp_review(store)
    assert [im.key for im in grasp_queue(r, "ana")] == [a0]  # a1 voted; a0 only skipped
    assert [im.key for im in grasp_queue(r, "bo")] == [a0]  # one vote needed without overlap
    assert [im.key for im in grasp_queue(r, "bo", overlap=1.0)] == [a0, a1]  # two with it
    assert not needs_grasp_vote(q[1].items[0], r.state, "ana", overlap=1.0)
    with JournalWriter(store, reviewer="ana") as w:  # rejecting the whole image ends its grasps for ana
        w.record(a0, "reject", reason="implausible")
    assert grasp_queue(load_grasp_review(store), "ana") == []


def test_stats_agreement_per_grasp_by_hand(tmp_path: Path) -> None:
    s = tmp_path / "s.h5"
    s.write_bytes(b"")
    ids = [f"{i:012x}" for i in range(4)]
    # ana / bo over four grasps: goes/goes, stays/stays, goes/stays, stays/stays (bo adds the last)
    ana = ["grasp_drop", "grasp_keep", "grasp_drop", "grasp_keep"]
    bo = ["grasp_drop", "grasp_keep", "grasp_keep", "grasp_add"]
    with JournalWriter(s, reviewer="ana", also_as=["bo"]) as w:
        for gid, a, b in zip(ids, ana, bo):
            for who, d in (("ana", a), ("bo", b)):
                w.record(
                    "k",
                    d,
                    grasp=gid,
                    reviewer=who,
                    reason="r" if d == "grasp_drop" else None,
                    suggestion=SUGG if d == "grasp_add" else None,
                )
    out = stats_of(read_journal(journal_path(s)), store=str(s))
    g = out["grasps"]
    # observed 3/4; ana goes 2/4, bo goes 1/4: chance = 0.5 * 0.25 + 0.5 * 0.75 = 0.5; kappa 0.5
    assert g["overlap"]["grasps"] == 4 and g["overlap"]["agreeing"] == 3
    assert g["overlap"]["agreement"] == pytest.approx(0.75)
    assert g["overlap"]["kappa"] == pytest.approx(0.5)
    assert g["open_conflicts"] == 1 and g["conflicts"][0]["grasp_id"] == ids[2]
    rows = {r["reviewer"]: r for r in g["reviewers"]}
    assert (rows["bo"]["kept"], rows["bo"]["dropped"], rows["bo"]["added"]) == (2, 1, 1)
    assert validate(out, load_schema("review-stats")) == []


def test_apply_a_per_grasp_csv_records_each_good_row_and_names_the_bad(store: Path, tmp_path: Path) -> None:
    r = load_grasp_review(store)
    a0 = grasp_queue(r, "ana")[0].key
    ids = ids_of(store, a0)
    csv = tmp_path / "g.csv"
    csv.write_text(
        "key,grasp_id,decision,reason,reviewer\n"
        f"{a0},{ids[2]},drop,off_object,ana\n"
        f"{a0},{ids[0]},keep,,bo\n"
        f"{a0},{ids[3]},drop,,ana\n"  # a drop without a reason
        f"{a0},ffffffffffff,keep,,ana\n"  # no such grasp
        f"{a0},{ids[1]},add,,ana\n"  # an annotation cannot be added
    )
    res = apply_grasp_csv(str(store), csv, "ana")
    assert res.recorded == 2 and res.held == []
    assert [b.split(": ")[0] for b in res.bad] == [f"{csv}:4", f"{csv}:5", f"{csv}:6"]
    st = read_journal(journal_path(store))
    assert st.grasp_effective[(a0, ids[2])].decision == "grasp_drop"
    assert st.grasp_effective[(a0, ids[0])].reviewer == "bo"
    assert all(e.source == "csv" for e in st.entries)
    assert grasp_edits(st)[a0].drops.keys() == {ids[2]}


def test_without_stored_findings_the_review_says_what_to_run(tmp_path: Path) -> None:
    write_jacquard(tmp_path / "src", 1, 1, size=64, seed=1, smooth=True)
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "n.h5")))
    with pytest.raises(GraspReviewUsageError, match="check-grasps"):
        load_grasp_review(tmp_path / "n.h5")


def test_grasp_ids_in_the_queue_survive_reordering_of_the_file(store: Path, tmp_path: Path) -> None:
    # the content id, not the position: the same grasps in another order keep their ids
    key = grasp_queue(load_grasp_review(store), "ana")[0].key
    with open_store(store) as s:
        g = s.read(key, "grasps")["grasps"]
    order = np.array([3, 1, 2, 0])
    assert [grasp_ids(key, g[order])[i] for i in np.argsort(order)] == grasp_ids(key, g)


# --------------------------------------------------------------------------------------------
# the command: gkdata review STORE --grasps
# --------------------------------------------------------------------------------------------


def _cli(args: list[str], input: str = "") -> Any:
    from click.testing import CliRunner

    from gkcli.gkdata_cli import cli

    return CliRunner().invoke(cli, args, input=input, catch_exceptions=False)


def test_the_interactive_loop_records_drop_undo_keep_skip_and_an_image_reject(
    store: Path, tmp_path: Path
) -> None:
    q = grasp_queue(load_grasp_review(store), "ana")
    a0, a1 = q[0].key, q[1].key
    off0, edge0 = (t.grasp for t in q[0].items)
    # a0's OFF: drop (menu 1: its first finding, off_object); EDGE: undo (takes back that drop);
    # OFF again: keep; EDGE: skip; a1's OFF: x (not an answer), then reject the image
    answers = "d\n1\nu\nk\ns\nx\nr\nsparse\n"
    rrd = tmp_path / "g.rrd"
    res = _cli(
        ["review", str(store), "--grasps", "--viewer", "save", "--rrd", str(rrd), "--reviewer", "ana"],
        answers,
    )
    assert res.exit_code == 0, res.output
    st = read_journal(journal_path(store))
    lines = [(e.key, e.decision, e.grasp, e.reason) for e in st.entries]
    assert lines == [
        (a0, "grasp_drop", off0, "off_object"),
        (a0, "grasp_undo", off0, None),
        (a0, "grasp_keep", off0, None),
        (a0, "grasp_skip", edge0, None),
        (a1, "reject", None, "sparse"),
    ]
    assert st.grasp_effective[(a0, off0)].decision == "grasp_keep"
    assert "type one of the letters" in res.output
    assert rrd.stat().st_size > 0
    # a rerun: only the skipped grasp is left for ana
    left = grasp_queue(load_grasp_review(store), "ana")
    assert [
        (im.key, [t.grasp for t in open_items(im, read_journal(journal_path(store)), "ana", overlap=0.0)])
        for im in left
    ] == [(a0, [edge0])]


def test_list_json_and_the_usage_errors(store: Path, tmp_path: Path) -> None:
    res = _cli(["review", str(store), "--grasps", "--list", "--json"])
    assert res.exit_code == 0
    doc = json.loads(res.output)
    assert [r["flagged"] for r in doc["queue"]] == [2, 1] and "most flagged" in doc["order"]
    res = _cli(["review", str(store), "--rule", "off_object"])
    assert res.exit_code == 2 and "go with --grasps" in res.output
    res = _cli(["review", str(store), "--grasps", "--rule", "nonsense", "--list"])
    assert res.exit_code == 2 and "nonsense" in res.output


def test_apply_csv_from_the_command_and_stats(store: Path, tmp_path: Path) -> None:
    a0 = grasp_queue(load_grasp_review(store), "ana")[0].key
    ids = ids_of(store, a0)
    csv = tmp_path / "g.csv"
    csv.write_text(
        f"key,grasp_id,decision,reason,reviewer\n{a0},{ids[2]},drop,off_object,ana\n{a0},{ids[2]},keep,,bo\n"
        f"{a0},{ids[3]},drop,degenerate,bo\nnokey,{ids[3]},drop,x,bo\n"
    )
    res = _cli(["review", str(store), "--grasps", "--apply", str(csv)])
    assert res.exit_code == 1  # the bad line
    assert f"{csv}:5: no sample" in res.output and "3 grasp decisions recorded" in res.output
    res = _cli(["review", str(store), "--stats", "--json"])
    g = json.loads(res.output)["grasps"]
    assert g["open_conflicts"] == 1 and g["conflicts"][0]["grasp_id"] == ids[2]
    res = _cli(["review", str(store), "--stats"])
    assert "grasp conflicts: 1 (1 open)" in res.output


def _grasp_reviewer(store: Path, tmp_path: Path, name: str) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "gkcli.gkdata_cli", "review", str(store), "--grasps", "--viewer", "save"]
    cmd += ["--rrd", str(tmp_path / f"{name}.rrd"), "--reviewer", name]
    return subprocess.Popen(
        cmd,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=REPO,
        start_new_session=True,
    )


def _wait_for(cond: Any, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        time.sleep(0.05)


def test_a_reviewer_killed_while_holding_an_image_loses_nothing(store: Path, tmp_path: Path) -> None:
    """cy decides the first grasp of the first image and is killed (SIGKILL) while asked about the
    second; the drop it recorded stays, the image goes back to the queue at once, and ana, run
    after, is asked only about what cy left: the second grasp of that image and the other image."""
    q = grasp_queue(load_grasp_review(store), "cy")
    a0, a1 = q[0].key, q[1].key
    first, second = (t.grasp for t in q[0].items)
    p = _grasp_reviewer(store, tmp_path, "cy")
    try:
        assert p.stdin is not None
        p.stdin.write(b"d\n1\n")
        p.stdin.flush()
        _wait_for(lambda: len(read_journal(journal_path(store)).entries) == 1)
        assert try_claim(store, a0, "someone") is None  # cy holds a0 while asked about its second grasp
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    claim = try_claim(store, a0, "someone")  # the claim lapsed with cy
    assert claim is not None
    claim.release()
    st = read_journal(journal_path(store))
    assert [(e.key, e.decision, e.grasp, e.reviewer) for e in st.entries] == [(a0, "grasp_drop", first, "cy")]
    # ana: one vote per grasp is enough; cy's drop settled the first
    res = _cli(
        [
            "review",
            str(store),
            "--grasps",
            "--viewer",
            "save",
            "--rrd",
            str(tmp_path / "a.rrd"),
            "--reviewer",
            "ana",
        ],
        "k\nk\n",
    )
    assert res.exit_code == 0, res.output
    st = read_journal(journal_path(store))
    assert [(e.key, e.grasp, e.reviewer) for e in st.entries[1:]] == [
        (a0, second, "ana"),
        (a1, q[1].items[0].grasp, "ana"),
    ]
    assert grasp_queue(load_grasp_review(store), "ana") == []


# --------------------------------------------------------------------------------------------
# build-ajd applies the settled decisions; export writes the curated grasps
# --------------------------------------------------------------------------------------------


def _build(store: Path, out: Path) -> dict:
    res = _cli(
        [
            "build-ajd",
            str(store),
            "-o",
            str(out),
            "--keep-above",
            "0",
            "--drop-below",
            "0",
            "--size",
            "96",
            "--json",
        ]
    )
    assert res.exit_code == 0, res.output
    return json.loads(res.output)


def test_build_ajd_drops_and_adds_grasps_and_records_every_origin(
    gen_store: Path, store: Path, tmp_path: Path
) -> None:
    from gkdata.store import read_derived

    keys = keys_of(store)
    a0, a1 = [k for k in keys if k.startswith("0_")][0], [k for k in keys if k.startswith("1_")][0]
    with open_store(store) as s:
        src = {k: s.read(k, "grasps")["grasps"] for k in keys}
    # the source files as written: their path under the dataset root
    files = {
        k: _grasp_file(gen_store.parent / "src", k).relative_to(gen_store.parent / "src").as_posix()
        for k in keys
    }
    ids0 = grasp_ids(a0, src[a0])
    add_id = grasp_ids(a1, np.asarray([SUGG["values"]], np.float32))[0]
    with JournalWriter(store, reviewer="ana", also_as=["bo"]) as w:
        w.record(a0, "grasp_drop", grasp=ids0[2], reason="off_object")  # OFF, line 3 of a0's file
        w.record(a0, "grasp_drop", grasp=ids0[3], reason="degenerate")  # EDGE: ana drops, bo keeps: a tie
        w.record(a0, "grasp_keep", grasp=ids0[3], reviewer="bo")
        w.record(a1, "grasp_add", grasp=add_id, suggestion=SUGG)
    out = tmp_path / "ajd.h5"
    rep = _build(store, out)
    assert validate(rep, load_schema("ajd-report")) == []
    label = "demo.pt (sha256 abababababab)"
    assert rep["grasp_edits"] == {
        "images": 2,
        "dropped": 1,
        "added": 1,
        "dropped_by_reason": {"off_object": 1},
        "added_by_reason": {f"suggestion of {label}": 1},
        "drops_not_found": 0,
    }
    with open_store(out) as ajd:
        got = {k: ajd.read(k, "grasps")["grasps"] for k in ajd.keys}
        arrays, attrs = read_derived(ajd, "grasp_origins")
    # 96 px in, 96 px out: the letterbox is the identity, the grasps are the source's
    np.testing.assert_allclose(got[a0], src[a0][[0, 1, 3]], atol=1e-4)
    np.testing.assert_allclose(got[a1], np.concatenate([src[a1], [SUGG["values"]]]), atol=1e-4)
    origin = dict(zip([str(k) for k in arrays["keys"]], np.split(arrays["origin"], arrays["offsets"][1:-1])))
    assert [str(o) for o in origin[a0]] == [f"{files[a0]}:1", f"{files[a0]}:2", f"{files[a0]}:4"]
    assert [str(o) for o in origin[a1]] == [
        f"{files[a1]}:1",
        f"{files[a1]}:2",
        f"{files[a1]}:3",
        f"added by ana from {label}'s suggestion",
    ]
    assert int(arrays["added"].sum()) == 1 and attrs["version"] == 1
    # the same again: nothing to write; an undo of the drop re-derives a0 (resized, not copied)
    assert _build(store, out)["written"] is False
    with JournalWriter(store, reviewer="ana") as w:
        w.record(a0, "grasp_undo", grasp=ids0[3])  # takes back ana's drop of EDGE: bo's keep settles it
        w.record(a0, "grasp_undo", grasp=ids0[2])
    rep = _build(store, out)
    assert rep["written"] is True and rep["resized"] == 1 and rep["grasp_edits"]["dropped"] == 0
    with open_store(out) as ajd:
        np.testing.assert_allclose(ajd.read(a0, "grasps")["grasps"], src[a0], atol=1e-4)
    # gkdata export writes the AJD's (curated) grasps: a1's grasps file has the added line
    exp = tmp_path / "exp"
    res = _cli(["export", str(out), "--format", "jacquard", "-o", str(exp)])
    assert res.exit_code == 0, res.output
    lines = _grasp_file(exp, a1).read_text().split()
    assert len(lines) == 4 and [float(v) for v in lines[3].split(";")] == pytest.approx(
        [48.0, 60.0, 0.0, 50.0, 10.0]
    )


# --------------------------------------------------------------------------------------------
# with the model's suggestions (gknet suggest's store, read without torch)
# --------------------------------------------------------------------------------------------


def _store_suggestions(store: Path, extra_key: str) -> dict:
    """Every image's predictions: its own annotations (each supported, IoU 1) at score 0.6, and
    for ``extra_key`` one more grasp no annotation covers (SUGG: rows 55..65 against 43..53 and
    34..46), score 0.9: a missing-label candidate."""
    from gkdata.curation.suggestions import collect, match_image, write_suggestions

    ck = {"sha256": "cd" * 32, "path": "/runs/x/model.pt", "arch": "tiny"}
    ims = []
    with open_store(store) as s:
        for k in s.keys:
            g = s.read(k, "grasps")["grasps"]
            preds = np.concatenate([g, [SUGG["values"]]]) if k == extra_key else g
            scores = np.asarray([0.6] * len(g) + ([0.9] if k == extra_key else []), np.float32)
            ims.append(match_image(k, g, preds.astype(np.float32), scores))
    settings = {"iou": 0.2, "top": 10, "min_score": 0.5, "angle_deg": 30.0}
    write_suggestions(store, collect(ims, checkpoint=ck, settings=settings, store=str(store)))
    return ck


def test_suggestions_join_the_queue_and_an_accepted_one_is_added_with_the_checkpoint(
    store: Path, tmp_path: Path
) -> None:
    keys = keys_of(store)
    a0, a1 = [k for k in keys if k.startswith("0_")][0], [k for k in keys if k.startswith("1_")][0]
    ck = _store_suggestions(store, a1)
    r = load_grasp_review(store, rules=["degenerate"], suggestions=True)
    q = grasp_queue(r, "ana")
    # by hand: a0 has EDGE (degenerate), a1 only the candidate: flagged first, then suggestions
    assert [(im.key, im.flagged, im.candidates, im.unsupported) for im in q] == [(a0, 1, 0, 0), (a1, 0, 1, 0)]
    sugg_item = q[1].items[0]
    assert sugg_item.kind == "suggestion" and sugg_item.values == pytest.approx(tuple(SUGG["values"]))
    assert sugg_item.grasp == grasp_ids(a1, np.asarray([SUGG["values"]], np.float32))[0]
    args = ["review", str(store), "--grasps", "--rule", "degenerate", "--suggestions", "--viewer", "save"]
    res = _cli([*args, "--rrd", str(tmp_path / "s.rrd"), "--reviewer", "ana"], "k\nk\na\n")
    # 'k' on a suggestion accepts it too; the third answer is never asked for
    assert res.exit_code == 0, res.output
    st = read_journal(journal_path(store))
    add = [e for e in st.entries if e.decision == "grasp_add"]
    assert len(add) == 1 and add[0].key == a1 and add[0].grasp == sugg_item.grasp
    assert add[0].suggestion == {
        "values": pytest.approx(SUGG["values"]),
        "score": pytest.approx(0.9),
        "checkpoint": {"sha256": ck["sha256"], "name": "model.pt"},
    }
    schema = load_schema("review-journal")
    assert all(validate(json.loads(x), schema) == [] for x in journal_path(store).read_text().splitlines())
    rep = _build(store, tmp_path / "ajd.h5")
    assert rep["grasp_edits"]["added_by_reason"] == {"suggestion of model.pt (sha256 cdcdcdcdcdcd)": 1}
    # without stored suggestions, --suggestions says what to run
    res = _cli(["review", str(tmp_path / "ajd.h5"), "--grasps", "--suggestions", "--list"])
    assert res.exit_code == 2 and "gknet suggest" in res.output
