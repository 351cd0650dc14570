"""Several reviewers on one queue: claims that lapse with their holder (kill -9 included), the
overlap shown to two reviewers, the majority rule and its conflicts, ``review --stats`` and what
``build-ajd`` records of who decided."""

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
from click.testing import CliRunner
from factories import write_jacquard

from gkcli.gkdata_cli import cli
from gkdata.curation import (
    CurationParams,
    JournalWriter,
    cohen_kappa,
    decide,
    in_overlap,
    journal_path,
    ratios_for_store,
    read_journal,
    review_queue,
    settle,
    try_claim,
)
from gkdata.curation.claims import claim_path, claims_dir
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.store import open_store, read_derived

ALL_PENDING = ["--keep-above", "1", "--drop-below", "0"]
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def gen_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("team")
    write_jacquard(root / "src", 5, 2, size=96, seed=9, smooth=True)
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "j.h5")))
    return root / "j.h5"


@pytest.fixture()
def store(gen_store: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "j.h5"
    shutil.copy(gen_store, dst)
    return dst


def pending_keys(store: Path) -> list[str]:
    table, _ = ratios_for_store(store)
    return [d.key for d in review_queue(decide(table, CurationParams(1.0, 0.0)))]


def votes_of(store: Path) -> dict[str, dict[str, str]]:
    st = read_journal(journal_path(store))
    return {
        k: {r: e.decision for r, e in v.items() if e.decision in ("keep", "reject")}
        for k, v in st.votes.items()
    }


def _wait_for(cond: Any, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        time.sleep(0.05)


def _reviewer(store: Path, tmp_path: Path, name: str, overlap: float) -> subprocess.Popen[bytes]:
    cmd = [
        sys.executable,
        "-m",
        "gkcli.gkdata_cli",
        "review",
        str(store),
        "--viewer",
        "save",
        "--rrd",
        str(tmp_path / f"{name}.rrd"),
        "--reviewer",
        name,
        "--overlap",
        str(overlap),
        *ALL_PENDING,
    ]
    return subprocess.Popen(
        cmd,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=REPO,
        start_new_session=True,
    )


def _held_by(store: Path, reviewer: str) -> list[str]:
    """Keys whose claim file names ``reviewer`` (what a person looking at the folder sees)."""
    out = []
    for p in claims_dir(store).glob("*.claim"):
        try:
            info = json.loads(p.read_text() or "{}")
        except (OSError, ValueError):
            continue
        if info.get("reviewer") == reviewer:
            out.append(info["key"])
    return out


# --------------------------------------------------------------------------------------------
# three reviewer processes, one killed
# --------------------------------------------------------------------------------------------


def test_three_reviewers_one_killed_every_image_decided_once(store: Path, tmp_path: Path) -> None:
    """cy decides two images and is killed (SIGKILL) while it holds a third; ana and bo run beside
    it. Everybody keeps (agreeing votes: no tie asks for a third vote), so every pending image
    ends with exactly the votes it needs (2 for the overlap share, 1 otherwise); nobody votes
    twice on one image; cy's two decisions are kept; the image cy held went back to the queue and
    was decided by the others. No claim is left held."""
    overlap = 0.5
    keys = pending_keys(store)
    needed = {k: 2 if in_overlap(k, overlap) else 1 for k in keys}
    assert len(keys) == 10 and 1 <= sum(n == 2 for n in needed.values()) <= 9
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        procs["cy"] = _reviewer(store, tmp_path, "cy", overlap)
        assert procs["cy"].stdin is not None
        procs["cy"].stdin.write(b"k\nk\n")
        procs["cy"].stdin.flush()
        _wait_for(lambda: len(read_journal(journal_path(store)).entries) == 2)
        # cy is shown its third image (its claim on the second may linger a moment after the vote)
        _wait_for(lambda: [k for k in _held_by(store, "cy") if k not in votes_of(store)])
        held = [k for k in _held_by(store, "cy") if k not in votes_of(store)][0]
        # while cy holds it, nobody else can claim it
        assert try_claim(store, held, "someone") is None
        procs["ana"] = _reviewer(store, tmp_path, "ana", overlap)
        procs["bo"] = _reviewer(store, tmp_path, "bo", overlap)
        for name, answer in (("ana", b"k\n"), ("bo", b"k\n")):
            stdin = procs[name].stdin
            assert stdin is not None
            stdin.write(answer * 30)
            stdin.close()
            procs[name].stdin = None
        # ana and bo decide everything they can; the image cy holds stays undecided meanwhile
        _wait_for(lambda: all(len(votes_of(store).get(k, {})) >= needed[k] for k in keys if k != held))
        assert held not in {k for k, v in votes_of(store).items() if v}
        os.killpg(procs["cy"].pid, signal.SIGKILL)
        procs["cy"].wait(timeout=30)
        out = {n: procs[n].communicate(timeout=120) for n in ("ana", "bo")}
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    assert procs["cy"].returncode == -signal.SIGKILL
    for name in ("ana", "bo"):
        assert procs[name].returncode == 0, out[name]
    st = read_journal(journal_path(store))
    assert st.truncated is None
    votes = votes_of(store)
    assert {k: len(votes.get(k, {})) for k in keys} == needed  # exactly once, plus the overlap
    # one vote per reviewer and image: no reviewer voted twice on one key
    pairs = [(e.key, e.reviewer) for e in st.entries if e.decision in ("keep", "reject")]
    assert len(pairs) == len(set(pairs)) == sum(needed.values())
    cy = [(e.key, e.decision) for e in st.entries if e.reviewer == "cy"]
    assert [d for _, d in cy] == ["keep", "keep"] and all(votes[k]["cy"] == d for k, d in cy)
    assert held not in dict(cy) and set(votes[held]) <= {"ana", "bo"} and votes[held]
    assert list(claims_dir(store).glob("*.claim")) == []  # every claim given back (cy's by the kernel)
    # both others worked the queue, and said so
    assert {e.reviewer for e in st.entries} == {"ana", "bo", "cy"}
    assert all(" 0 of " in out[n][0].decode() for n in ("ana", "bo"))


# --------------------------------------------------------------------------------------------
# claims and the queue, in one process
# --------------------------------------------------------------------------------------------


def test_a_claim_is_exclusive_and_returns_when_released(store: Path) -> None:
    key = pending_keys(store)[0]
    a = try_claim(store, key, "ana")
    assert a is not None and json.loads(claim_path(store, key).read_text())["reviewer"] == "ana"
    assert try_claim(store, key, "bo") is None
    a.release()
    assert not claim_path(store, key).exists()
    b = try_claim(store, key, "bo")
    assert b is not None
    b.release()


def test_overlap_share_is_deterministic_and_nested() -> None:
    keys = [f"{i}_{i * 7919:08x}" for i in range(4000)]
    for f in (0.1, 0.25, 0.5):
        share = np.mean([in_overlap(k, f) for k in keys])
        assert abs(share - f) < 0.03
    small = {k for k in keys if in_overlap(k, 0.1)}
    assert small <= {k for k in keys if in_overlap(k, 0.25)}
    assert not any(in_overlap(k, 0.0) for k in keys) and all(in_overlap(k, 1.0) for k in keys)


def test_a_session_skips_what_others_hold_and_decided(store: Path, tmp_path: Path) -> None:
    """bo holds the first image; ana's session (CliRunner, same process: flock claims exclude
    sessions of one process too) starts at the second; what bo decided meanwhile is not shown."""
    keys = pending_keys(store)
    with JournalWriter(store, reviewer="bo") as bo:
        held = try_claim(store, keys[0], "bo")
        assert held is not None
        bo.record(keys[1], "keep")
        res = CliRunner().invoke(
            cli,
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
            input="k\nq\n",
        )
        held.release()
    assert res.exit_code == 0, res.output
    assert f"[1 of 9] {keys[2]}" in res.output and keys[0] not in res.output.split("recorded")[0]
    assert votes_of(store)[keys[2]] == {"ana": "keep"}


# --------------------------------------------------------------------------------------------
# the majority rule, --stats and build-ajd
# --------------------------------------------------------------------------------------------


def test_settle_majority_and_ties() -> None:
    from gkdata.curation import JournalEntry

    def e(r: str, d: str, line: int) -> JournalEntry:
        return JournalEntry("k", d, r, "2026-01-01T00:00:00Z", "sparse" if d == "reject" else None, line)

    assert settle({"ana": e("ana", "keep", 2)}).reviewer == "ana"
    tie = settle({"ana": e("ana", "keep", 2), "bo": e("bo", "reject", 3)})
    assert tie.decision == "conflict" and tie.reviewer == "ana,bo"
    won = settle({"ana": e("ana", "keep", 2), "bo": e("bo", "reject", 3), "cy": e("cy", "reject", 4)})
    assert (won.decision, won.reviewer, won.reason) == ("reject", "bo,cy", "sparse")
    assert settle({"ana": e("ana", "skip", 2)}).decision == "skip"
    assert settle({"ana": e("ana", "skip", 2), "bo": e("bo", "keep", 3)}).decision == "keep"


def test_cohen_kappa_by_hand() -> None:
    # 3 of 4 agree; rater A keeps 3/4, B 2/4: chance 3/4 * 1/2 + 1/4 * 1/2 = 1/2, kappa 1/2
    a, b = ["keep", "keep", "reject", "keep"], ["keep", "reject", "reject", "keep"]
    assert cohen_kappa(a, b) == pytest.approx(0.5)
    assert cohen_kappa(["keep"], ["reject"]) == pytest.approx(0.0)
    assert cohen_kappa(["keep"] * 3, ["keep"] * 3) is None and cohen_kappa([], []) is None


def _team_journal(store: Path, keys: list[str]) -> None:
    """ana and bo on keys 0-3: (k, k) (k, r) (r, r) (k, k); cy breaks the tie on key 1 (reject);
    ana and bo tie on key 4 (open); ana alone keeps key 5."""
    ana, bo, cy = (JournalWriter(store, reviewer=n) for n in ("ana", "bo", "cy"))
    try:
        for k, (x, y) in zip(
            keys[:4], [("keep", "keep"), ("keep", "reject"), ("reject", "reject"), ("keep", "keep")]
        ):
            ana.record(k, x, reason="sparse" if x == "reject" else None)
            bo.record(k, y, reason="one_sided" if y == "reject" else None)
        cy.record(keys[1], "reject", reason="implausible")
        ana.record(keys[4], "keep")
        bo.record(keys[4], "reject", reason="sparse")
        ana.record(keys[5], "keep")
    finally:
        for w in (ana, bo, cy):
            w.close()


def test_stats_json_agreement_conflicts_and_schema(store: Path) -> None:
    keys = pending_keys(store)
    _team_journal(store, keys)
    res = CliRunner().invoke(cli, ["review", str(store), "--stats", "--json"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert validate(s, load_schema("review-stats")) == []
    rows = {r["reviewer"]: r for r in s["reviewers"]}
    assert (rows["ana"]["decided"], rows["ana"]["kept"], rows["ana"]["rejected"]) == (6, 5, 1)
    assert (rows["bo"]["decided"], rows["bo"]["kept"], rows["bo"]["rejected"]) == (5, 2, 3)
    assert (rows["cy"]["decided"], rows["cy"]["rejected"]) == (1, 1)
    o = s["overlap"]
    # first two votes of keys 0-4: (k,k) (k,r) (r,r) (k,k) (k,r): 3 of 5 agree; A keeps 4/5, B 2/5:
    # chance 4/5 * 2/5 + 1/5 * 3/5 = 11/25; kappa (3/5 - 11/25) / (14/25) = 4/14
    assert (o["images"], o["agreeing"]) == (5, 3)
    assert o["agreement"] == pytest.approx(0.6) and o["kappa"] == pytest.approx(4 / 14, abs=1e-6)
    pairs = {tuple(p["reviewers"]): p for p in o["pairs"]}
    assert pairs[("ana", "bo")]["images"] == 5 and pairs[("ana", "cy")]["agreeing"] == 0
    assert pairs[("bo", "cy")]["kappa"] is None  # both rejected the one image: chance agreement 1
    conflicts = {c["key"]: c for c in s["conflicts"]}
    assert set(conflicts) == {keys[1], keys[4]} and s["open_conflicts"] == 1
    assert conflicts[keys[1]]["settled"] and conflicts[keys[1]]["decision"] == "reject"
    assert (
        conflicts[keys[4]]["votes"] == {"ana": "keep", "bo": "reject"} and not conflicts[keys[4]]["settled"]
    )
    text = CliRunner().invoke(cli, ["review", str(store), "--stats"])
    assert text.exit_code == 0 and "Cohen's kappa 0.286" in text.output and "open: pending" in text.output


def test_build_ajd_applies_the_settled_decision_and_records_who(store: Path, tmp_path: Path) -> None:
    keys = pending_keys(store)
    _team_journal(store, keys)
    out = tmp_path / "ajd.h5"
    res = CliRunner().invoke(
        cli, ["build-ajd", str(store), "-o", str(out), "--size", "32", *ALL_PENDING, "--json"]
    )
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert validate(rep, load_schema("ajd-report")) == []
    assert rep["conflicts"] == 1 and rep["kept"] == 3 and rep["dropped"] == 2
    assert rep["decided_by"] == {"ana": 1, "ana,bo": 4, "bo,cy": 1, "rule": 4}
    ajd = open_store(out)
    try:
        assert sorted(ajd.keys) == sorted([keys[0], keys[3], keys[5]])
        assert ajd.extra(keys[0])["origin"] == "ana,bo" and ajd.extra(keys[5])["origin"] == "ana"
    finally:
        ajd.close()
    arrays, _ = read_derived(out, "curation")
    by_key = dict(zip([str(k) for k in arrays["keys"]], range(len(arrays["keys"]))))
    i1, i4 = by_key[keys[1]], by_key[keys[4]]
    assert (arrays["decision"][i1], arrays["origin"][i1]) == ("drop", "bo,cy")
    assert json.loads(arrays["votes"][i1]) == {"ana": "keep", "bo": "reject", "cy": "reject"}
    assert (arrays["decision"][i4], arrays["origin"][i4]) == ("pending", "ana,bo")
    # the open conflict is in the queue of a reviewer who has not voted on it, and of nobody else
    st = read_journal(journal_path(store))
    from gkdata.curation import needs_vote

    assert needs_vote(keys[4], st, "dee", overlap=0.0) and not needs_vote(keys[4], st, "ana", overlap=0.0)
    assert not needs_vote(keys[1], st, "dee", overlap=0.0)


# --------------------------------------------------------------------------------------------
# the journal with several writers
# --------------------------------------------------------------------------------------------

_WRITER = """
import sys
from gkdata.curation import JournalWriter
store, name, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
with JournalWriter(store, reviewer=name) as w:
    for i in range(n):
        w.record(f"{name}-{i}", "keep" if i % 2 else "reject", reason=None if i % 2 else "sparse")
"""


def test_concurrent_writers_append_whole_lines(store: Path) -> None:
    """Three processes append 60 decisions each at once: every line whole, each writer's own in
    order, line numbers as in the file."""
    procs = [
        subprocess.Popen([sys.executable, "-c", _WRITER, str(store), name, "60"], cwd=REPO)
        for name in ("ana", "bo", "cy")
    ]
    assert [p.wait(timeout=120) for p in procs] == [0, 0, 0]
    lines = journal_path(store).read_text().splitlines()
    schema = load_schema("review-journal")
    assert len(lines) == 1 + 180 and all(validate(json.loads(ln), schema) == [] for ln in lines)
    st = read_journal(journal_path(store))
    for name in ("ana", "bo", "cy"):
        assert [e.key for e in st.entries if e.reviewer == name] == [f"{name}-{i}" for i in range(60)]
    assert [e.line for e in st.entries] == list(range(2, 182))


def test_a_torn_line_of_a_dead_writer_is_cut_by_a_live_one(store: Path) -> None:
    keys = pending_keys(store)
    with JournalWriter(store, reviewer="ana") as ana:
        ana.record(keys[0], "keep")
        with open(journal_path(store), "ab") as f:  # bo, killed in the middle of its write
            f.write(b'{"key": "' + keys[1].encode() + b'", "decision": "ke')
        assert read_journal(journal_path(store)).truncated is not None
        ana.record(keys[2], "reject", reason="sparse")
    st = read_journal(journal_path(store))
    assert st.truncated is None and [(e.key, e.line) for e in st.entries] == [(keys[0], 2), (keys[2], 3)]


def test_an_unusable_claims_folder_is_a_clear_error(store: Path, tmp_path: Path) -> None:
    claims_dir(store).write_text("not a folder")
    res = CliRunner().invoke(
        cli,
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
    assert res.exit_code == 3 and f"{claims_dir(store)}" in res.stderr and "cannot open" in res.stderr
    assert not journal_path(store).exists() or read_journal(journal_path(store)).entries == []


def test_list_with_a_reviewer_and_overlap_is_their_queue(store: Path) -> None:
    keys = pending_keys(store)
    with JournalWriter(store, reviewer="bo") as bo:
        for k in keys:
            bo.record(k, "keep")
    res = CliRunner().invoke(cli, ["review", str(store), "--list", "--json", *ALL_PENDING])
    assert res.exit_code == 0 and json.loads(res.stdout)["pending"] == 0  # bo decided everything
    res = CliRunner().invoke(
        cli, ["review", str(store), "--list", "--json", "--reviewer", "ana", "--overlap", "0.5", *ALL_PENDING]
    )
    assert res.exit_code == 0
    assert [q["key"] for q in json.loads(res.stdout)["queue"]] == [k for k in keys if in_overlap(k, 0.5)]
