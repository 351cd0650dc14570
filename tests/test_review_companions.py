"""The review's companion files under hostile input (issue 25, points 2, 3 and 7; issue 29, 13):
a companion planted as a symbolic link is refused and its target left byte for byte; a journal or
CSV that is a device is refused at once; ``--apply`` takes the locks and claims a session takes;
decisions applied from a CSV are no reviewer's pace."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from factories import write_jacquard

from gkcli.gkdata_cli import cli
from gkdata.curation import (
    CurationParams,
    JournalError,
    decide,
    journal_path,
    lock_path,
    ratios_for_store,
    read_journal,
    review_queue,
    review_stats,
    try_claim,
)
from gkdata.curation.claims import claim_path, claims_dir
from gkdata.curation.journal import reviewer_lock_path
from gkdata.ingest import IngestOptions, ingest
from gkdata.inputs import TEXT_CAPS
from gkdata.schemas import load_schema, validate

ALL_PENDING = ["--keep-above", "1", "--drop-below", "0"]
REPO = Path(__file__).resolve().parents[1]
PRECIOUS = b"the user's own file\n\x00\x01 not ours to touch\n"


@pytest.fixture(scope="module")
def gen_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("companions")
    write_jacquard(root / "src", 3, 2, size=96, seed=11, smooth=True)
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


def run(args: list[str], input: str | None = None) -> Any:
    return CliRunner().invoke(cli, [str(a) for a in args], input=input)


def precious(tmp_path: Path) -> Path:
    target = tmp_path / "elsewhere" / "precious.txt"
    target.parent.mkdir(exist_ok=True)
    target.write_bytes(PRECIOUS)
    return target


def write_csv(path: Path, rows: list[tuple[str, str, str, str]]) -> Path:
    path.write_text("key,decision,reason,reviewer\n" + "".join(",".join(r) + "\n" for r in rows))
    return path


def one_error_line(res: Any) -> str:
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gkdata: error: "), res.stderr
    return lines[0]


# --------------------------------------------------------------------------------------------
# symbolic links planted as companions (issue 25, point 2): refused, exit 3, target untouched
# --------------------------------------------------------------------------------------------


def test_a_reviewer_lock_that_is_a_link_is_refused_and_its_target_kept(store: Path, tmp_path: Path) -> None:
    """The finding: review --apply truncated the target of a reviewer-NAME.lock link to 0 bytes."""
    keys = pending_keys(store)
    target = precious(tmp_path)
    link = reviewer_lock_path(store, "ann")
    link.parent.mkdir()
    link.symlink_to(target)
    csv = write_csv(tmp_path / "d.csv", [(keys[0], "keep", "", "ann")])
    res = run(["review", store, "--apply", csv, "--reviewer", "ann"])
    assert res.exit_code == 3, res.output
    line = one_error_line(res)
    assert str(link) in line and "symbolic link" in line
    assert target.read_bytes() == PRECIOUS and link.is_symlink()
    assert read_journal(journal_path(store)).entries == []  # nothing recorded


def test_a_reviewer_lock_that_is_a_hard_link_is_refused_and_its_other_name_kept(
    store: Path, tmp_path: Path
) -> None:
    """A hard link is no symlink, but writing through it changes the user's file all the same."""
    keys = pending_keys(store)
    target = precious(tmp_path)
    lock = reviewer_lock_path(store, "ann")
    lock.parent.mkdir()
    os.link(target, lock)
    csv = write_csv(tmp_path / "d.csv", [(keys[0], "keep", "", "ann")])
    res = run(["review", store, "--apply", csv, "--reviewer", "ann"])
    assert res.exit_code == 3, res.output
    line = one_error_line(res)
    assert str(lock) in line and "hard links" in line
    assert target.read_bytes() == PRECIOUS
    assert read_journal(journal_path(store)).entries == []


def test_a_claim_that_is_a_link_is_refused_and_its_target_kept(store: Path, tmp_path: Path) -> None:
    """The finding: an interactive review wrote the claim's JSON through a .claim link."""
    keys = pending_keys(store)
    target = precious(tmp_path)
    link = claim_path(store, keys[0])  # the first image of the queue (lowest ratio)
    link.parent.mkdir()
    link.symlink_to(target)
    args = [
        "review",
        store,
        "--viewer",
        "save",
        "--rrd",
        tmp_path / "a.rrd",
        "--reviewer",
        "cy",
        *ALL_PENDING,
    ]
    res = run(args, input="k\nq\n")
    assert res.exit_code == 3, res.output
    assert str(link) in res.stderr and "symbolic link" in res.stderr
    assert target.read_bytes() == PRECIOUS and link.is_symlink()
    assert read_journal(journal_path(store)).entries == []


@pytest.mark.parametrize("which", ["journal", "append lock", "claims folder"])
def test_the_journal_its_lock_and_the_claims_folder_are_never_followed(
    store: Path, tmp_path: Path, which: str
) -> None:
    keys = pending_keys(store)
    target = precious(tmp_path)
    if which == "journal":
        link = journal_path(store)
        link.symlink_to(target)
    elif which == "append lock":
        link = lock_path(store)
        link.symlink_to(target)
    else:
        link = claims_dir(store)
        link.symlink_to(target.parent, target_is_directory=True)
    before = sorted(p.name for p in target.parent.iterdir())
    csv = write_csv(tmp_path / "d.csv", [(keys[0], "keep", "", "ann")])
    res = run(["review", store, "--apply", csv, "--reviewer", "ann"])
    assert res.exit_code == 3, res.output
    line = one_error_line(res)
    assert str(link) in line and "symbolic link" in line
    assert target.read_bytes() == PRECIOUS and link.is_symlink()
    assert sorted(p.name for p in target.parent.iterdir()) == before  # nothing created through it


@pytest.mark.parametrize("given", [False, True])
def test_the_recording_is_not_written_through_a_link(store: Path, tmp_path: Path, given: bool) -> None:
    target = precious(tmp_path)
    link = tmp_path / "mine.rrd" if given else store.with_name(store.name + ".review.rrd")
    link.symlink_to(target)
    rrd = ["--rrd", link] if given else []
    res = run(["review", store, "--viewer", "save", *rrd, "--reviewer", "cy", *ALL_PENDING], input="q\n")
    assert res.exit_code == 3 and str(link) in one_error_line(res)
    assert target.read_bytes() == PRECIOUS


# --------------------------------------------------------------------------------------------
# bounded reads (issue 25, point 3)
# --------------------------------------------------------------------------------------------


def test_a_journal_that_is_dev_zero_is_refused_at_once(store: Path) -> None:
    """The finding: --stats with the journal a link to /dev/zero grew without bound."""
    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero on this system")
    jp = journal_path(store)
    jp.symlink_to("/dev/zero")
    t0 = time.perf_counter()
    for args in (["--stats"], ["--stats", "--json"], ["--list"]):
        res = run(["review", store, *args])
        assert res.exit_code == 3, res.output
        assert str(jp) in one_error_line(res)
    assert time.perf_counter() - t0 < 30
    # the device itself, not through a link: refused before a byte is read
    with pytest.raises(JournalError, match="not a regular file"):
        read_journal("/dev/zero")


@pytest.mark.parametrize("which", ["journal", "reviewer lock"])
def test_a_fifo_planted_as_a_companion_is_refused_without_waiting(
    store: Path, tmp_path: Path, which: str
) -> None:
    """Nobody writes the FIFO: a reader that opened it blocking would hang for ever."""
    keys = pending_keys(store)
    fifo = journal_path(store) if which == "journal" else reviewer_lock_path(store, "ann")
    fifo.parent.mkdir(exist_ok=True)
    os.mkfifo(fifo)
    csv = write_csv(tmp_path / "d.csv", [(keys[0], "keep", "", "ann")])
    t0 = time.perf_counter()
    for args in (["--stats"], ["--apply", csv, "--reviewer", "ann"]):
        if which != "journal" and args[0] == "--stats":
            continue
        res = run(["review", store, *args])
        assert res.exit_code == 3, res.output
        assert str(fifo) in one_error_line(res) and "not a regular file" in res.stderr
    assert time.perf_counter() - t0 < 30


def test_a_journal_over_its_cap_is_refused(store: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    jp = journal_path(store)
    header = '{"format": "gkdata-review-journal", "format_version": "1.0", "store": "j.h5", "created": "x"}\n'
    line = '{"key": "k", "decision": "keep", "reason": null, "reviewer": "ann", "time": "2025-01-01T00:00:00Z"}\n'
    jp.write_text(header + line * 20)
    assert len(read_journal(jp).entries) == 20
    monkeypatch.setitem(TEXT_CAPS, "journal", jp.stat().st_size - 1)
    with pytest.raises(JournalError, match="cap"):
        review_stats(store)
    res = run(["review", store, "--stats"])
    assert res.exit_code == 3 and "cap" in one_error_line(res)


def test_an_apply_csv_that_is_a_device_is_one_line(store: Path) -> None:
    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero on this system")
    res = run(["review", store, "--apply", "/dev/zero", "--reviewer", "ann"])
    assert res.exit_code == 3, res.output
    assert "/dev/zero" in one_error_line(res) and "not a regular file" in res.stderr


# --------------------------------------------------------------------------------------------
# --apply beside running sessions (issue 25, point 7)
# --------------------------------------------------------------------------------------------

_HOLDER = """
import sys
from gkdata.curation import JournalWriter, try_claim
store, what, name = sys.argv[1:4]
if what == "reviewer":
    held = JournalWriter(store, reviewer=name)
else:
    held = try_claim(store, what, name)
    assert held is not None
print("ready", flush=True)
sys.stdin.read()
"""


def _holder(store: Path, what: str, name: str) -> subprocess.Popen[str]:
    p = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(store), what, name],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    return p


def _stop(p: subprocess.Popen[str]) -> None:
    if p.stdin is not None:
        p.stdin.close()
    p.wait(timeout=30)


@pytest.mark.parametrize("given", ["ann", "someone-else"])
def test_apply_is_refused_while_a_reviewer_it_names_is_reviewing(
    store: Path, tmp_path: Path, given: str
) -> None:
    """The finding: a CSV row for an image that a running reviewer of the same name held was
    accepted, and that reviewer's next answer replaced the CSV's vote. Now the CSV's reviewer
    lock is taken as a session takes it: refused (exit 3), naming the holder's pid; nothing
    recorded. The CSV's reviewer column decides, whatever --reviewer says."""
    keys = pending_keys(store)
    csv = write_csv(tmp_path / "d.csv", [(keys[0], "reject", "sparse", "ann"), (keys[1], "keep", "", "")])
    p = _holder(store, "reviewer", "ann")
    try:
        res = run(["review", store, "--apply", csv, "--reviewer", given])
    finally:
        _stop(p)
    assert res.exit_code == 3, res.output
    line = one_error_line(res)
    assert "'ann'" in line and f"pid {p.pid} on " in line
    assert read_journal(journal_path(store)).entries == []
    # once the session is over the same apply goes through, every line marked as applied
    res = run(["review", store, "--apply", csv, "--reviewer", given])
    assert res.exit_code == 0, res.output
    st = read_journal(journal_path(store))
    assert [(e.key, e.reviewer, e.source) for e in st.entries] == [
        (keys[0], "ann", "csv"),
        (keys[1], given, "csv"),
    ]
    lines = [json.loads(ln) for ln in journal_path(store).read_text().splitlines()]
    assert all(validate(ln, load_schema("review-journal")) == [] for ln in lines)


def test_apply_leaves_out_rows_whose_image_another_reviewer_holds(store: Path, tmp_path: Path) -> None:
    keys = pending_keys(store)
    csv = write_csv(tmp_path / "d.csv", [(keys[0], "keep", "", "ann"), (keys[1], "reject", "sparse", "ann")])
    p = _holder(store, keys[0], "bo")  # bo's session is looking at keys[0]
    try:
        res = run(["review", store, "--apply", csv, "--json"])
    finally:
        _stop(p)
    assert res.exit_code == 1, res.output
    out = json.loads(res.stdout)
    assert out["recorded"] == 1 and out["bad_lines"] == [] and len(out["held_lines"]) == 1
    held = out["held_lines"][0]
    assert held.startswith(f"{csv}:2: ") and "'bo'" in held and f"pid {p.pid} on " in held
    assert held in res.stderr
    st = read_journal(journal_path(store))
    assert [(e.key, e.decision) for e in st.entries] == [(keys[1], "reject")]
    assert not claim_path(store, keys[1]).exists()  # apply's own claim given back
    # bo's process ended without releasing: its file stays, unlocked (claims.py), the image free
    again = try_claim(store, keys[0], "ann")
    assert again is not None
    again.release()


# --------------------------------------------------------------------------------------------
# --stats: applied decisions are no reviewer's pace (issue 29, point 13)
# --------------------------------------------------------------------------------------------


def test_stats_leave_applied_decisions_out_of_the_pace(store: Path) -> None:
    """ann types three answers 30 s apart (2 timed answers in 1 minute: 2.0 per minute) and has
    100 rows applied from a CSV within one second in the middle; bo only applied. Counting the
    applied lines, ann's pace would be ~100 / min and bo's thousands."""
    keys = pending_keys(store)
    head = {
        "format": "gkdata-review-journal",
        "format_version": "1.1",
        "store": "j.h5",
        "created": "2025-01-01T09:00:00Z",
    }
    rows: list[dict[str, Any]] = []

    def add(key: str, who: str, t: str, source: str | None = None) -> None:
        row = {"key": key, "decision": "keep", "reason": None, "reviewer": who, "time": t}
        if source:
            row["source"] = source
        rows.append(row)

    add(keys[0], "ann", "2025-01-01T10:00:00Z")
    for i in range(100):
        add(f"csv-{i}", "ann", f"2025-01-01T10:00:10.{i * 1000:06d}Z", "csv")
        add(f"csv-{i}", "bo", f"2025-01-01T10:00:10.{i * 1000 + 1:06d}Z", "csv")
    add(keys[1], "ann", "2025-01-01T10:00:30Z")
    add(keys[2], "ann", "2025-01-01T10:01:00Z")
    journal_path(store).write_text("".join(json.dumps(r) + "\n" for r in [head, *rows]))
    assert all(validate(r, load_schema("review-journal")) == [] for r in [head, *rows])
    res = run(["review", store, "--stats", "--json"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert validate(s, load_schema("review-stats")) == []
    by = {r["reviewer"]: r for r in s["reviewers"]}
    assert by["ann"]["applied"] == 100 and by["ann"]["decided"] == 103
    assert by["ann"]["images_per_minute"] == pytest.approx(2.0) and by["ann"][
        "active_minutes"
    ] == pytest.approx(1.0)
    assert by["bo"]["applied"] == 100 and by["bo"]["images_per_minute"] is None
    text = run(["review", store, "--stats"])
    assert text.exit_code == 0 and "applied from CSV: 200 decisions" in text.output
    assert "9995" not in text.output


def test_stats_after_a_real_apply_show_no_pace(store: Path, tmp_path: Path) -> None:
    keys = pending_keys(store)
    csv = write_csv(tmp_path / "d.csv", [(k, "keep", "", "ann") for k in keys])
    assert run(["review", store, "--apply", csv]).exit_code == 0
    s = json.loads(run(["review", store, "--stats", "--json"]).stdout)
    (ann,) = s["reviewers"]
    assert (ann["applied"], ann["decided"], ann["images_per_minute"]) == (len(keys), len(keys), None)


def test_an_apply_csv_with_a_huge_field_is_one_short_line(store: Path, tmp_path: Path) -> None:
    """csv's field limit (131,072 characters) was a traceback; a long unknown key was echoed whole."""
    over = tmp_path / "over.csv"
    over.write_text('key,decision,reason,reviewer\n"' + "x" * 200_000 + '",keep,,ann\n')
    res = run(["review", store, "--apply", over, "--reviewer", "ann"])
    assert res.exit_code == 2 and "field larger than field limit" in one_error_line(res)
    long_key = tmp_path / "long.csv"
    long_key.write_text("key,decision,reason,reviewer\n" + "k" * 100_000 + ",keep,,ann\n")
    res = run(["review", store, "--apply", long_key, "--reviewer", "ann"])
    assert res.exit_code == 1, res.output
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith(f"gkdata: {long_key}:2: no sample ") and len(line) < 200 + len(
        str(long_key)
    ) + len(str(store))


def test_a_journal_line_nesting_too_deeply_is_one_line(store: Path) -> None:
    """100,000 nested [ on a journal line was a RecursionError traceback."""
    head = '{"format": "gkdata-review-journal", "format_version": "1.0", "store": "j.h5", "created": "x"}\n'
    journal_path(store).write_text(head + "[" * 100_000 + "]" * 100_000 + "\n" + head)
    for args in (["--stats"], ["--list"]):
        res = run(["review", store, *args])
        assert res.exit_code == 3, res.output
        line = one_error_line(res)
        assert f"{journal_path(store)}:2:" in line and "nests too deeply" in line and len(line) < 400


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("reviewer", "[/]", "is not usable"),  # rich markup: the --stats table was a MarkupError traceback
        ("reviewer", "bo\x1b[31m", "is not usable"),
        ("key", "k\x1b]0;owned\x07", "control characters"),  # a terminal escape in a key
        ("reason", "sparse\x1b[2J", "control characters"),
        ("key", "k" * 600, "over the 512-character limit"),
    ],
)
def test_a_journal_line_with_unprintable_or_unusable_text_is_refused(
    store: Path, field: str, value: str, message: str
) -> None:
    head = {"format": "gkdata-review-journal", "format_version": "1.1", "store": "j.h5", "created": "x"}
    row = {
        "key": "k",
        "decision": "reject",
        "reason": "sparse",
        "reviewer": "ann",
        "time": "2025-01-01T00:00:00Z",
    }
    row[field] = value
    journal_path(store).write_text(json.dumps(head) + "\n" + json.dumps(row) + "\n" + json.dumps(head) + "\n")
    # the schema says the same of the reviewer (its pattern); keys and reasons: see journal.check_text
    if field == "reviewer":
        assert validate(row, load_schema("review-journal")) != []
    res = run(["review", store, "--stats"])
    assert res.exit_code == 3, res.output
    line = one_error_line(res)
    assert f"{journal_path(store)}:2:" in line and message in line and "\x1b" not in line


def test_unprintable_reasons_never_reach_the_journal(store: Path, tmp_path: Path) -> None:
    keys = pending_keys(store)
    csv = write_csv(
        tmp_path / "d.csv", [(keys[0], "reject", "sparse\x1b[2J", "ann"), (keys[1], "keep", "", "ann")]
    )
    res = run(["review", store, "--apply", csv])
    assert res.exit_code == 1 and f"{csv}:2: reason " in res.stderr and "control characters" in res.stderr
    assert [e.key for e in read_journal(journal_path(store)).entries] == [keys[1]]
    # at the prompt: an arrow key's escape sequence as the reason is asked again, not recorded
    args = [
        "review",
        store,
        "--viewer",
        "save",
        "--rrd",
        tmp_path / "a.rrd",
        "--reviewer",
        "cy",
        *ALL_PENDING,
    ]
    res = run(args, input="r\n\x1b[A\n3\nq\n")
    assert res.exit_code == 0, res.output
    assert "control characters" in res.output
    cy = [(e.decision, e.reason) for e in read_journal(journal_path(store)).entries if e.reviewer == "cy"]
    assert cy == [("reject", "sparse")]


def test_a_store_name_that_looks_like_rich_markup_is_printed_as_it_is(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A file name with rich markup ("[bold]") lost it in the --stats / --list titles."""
    name = "x[bold]y.h5"
    shutil.copy(store, tmp_path / name)
    monkeypatch.chdir(tmp_path)
    for args in (["--stats"], ["--list", *ALL_PENDING]):
        res = run(["review", name, *args])
        assert res.exit_code == 0, res.output
        assert name in res.output


def test_build_ajd_refuses_a_journal_that_is_a_link(store: Path, tmp_path: Path) -> None:
    """build-ajd reads the same journal: a link there is refused as review refuses it, nothing built."""
    target = precious(tmp_path)
    journal_path(store).symlink_to(target)
    res = run(["build-ajd", store, "-o", tmp_path / "ajd.h5"])
    assert res.exit_code == 3 and str(journal_path(store)) in one_error_line(res)
    assert target.read_bytes() == PRECIOUS and not (tmp_path / "ajd.h5").exists()
