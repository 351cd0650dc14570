"""What `gkdata ingest` and `gkdata synth` tell a user: --help says what they get and choose (no
processes, threads, temporary names or memory arithmetic), counts agree with their nouns
("1 problem", "1 error"), and synth's summary is a sentence, not a Python dict."""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import pytest
from click.testing import CliRunner
from factories import write_cornell

from gkcli.gkdata_cli import cli

#: internals that do not belong in --help (they are in the module docstrings and BENCHMARKS.md)
INTERNALS = ["second process", "thread", "interpreter", "KB of memory", "OUT.tmp", ".partial-", "per 2 MB"]


@pytest.mark.parametrize("command", ["ingest", "synth"])
def test_help_names_no_internals(command: str) -> None:
    res = CliRunner().invoke(cli, [command, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    text = " ".join(res.output.split())
    assert [w for w in INTERNALS if w.lower() in text.lower()] == []
    assert "--workers" in text and "the same for any number" in text  # what the user chooses, and gets


def _bad_plurals(text: str) -> list[str]:
    """'1 problems', '1 errors', ... anywhere in ``text``."""
    return re.findall(r"(?<![\d.])1 (?:problems|errors|warnings|samples|images|objects|grasp lines)\b", text)


def test_one_problem_is_singular(tmp_path: Path) -> None:
    write_cornell(tmp_path / "src", 1)
    cpos = tmp_path / "src" / "01" / "pcd0100cpos.txt"
    cpos.write_bytes(cpos.read_bytes() + b"nan nan\r\n1 1\r\n2 2\r\n3 3\r\n")  # one rectangle with a NaN
    res = CliRunner().invoke(cli, ["ingest", "cornell", str(tmp_path / "src"), "-o", str(tmp_path / "c.h5")])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "1 (0 errors, 1 warning)" in text, res.output  # the problems row of the table
    assert "0 samples skipped; 1 problem" in text, res.output  # the problem table's title
    assert _bad_plurals(res.output) == []  # (table cells stand apart by several spaces)


def test_synth_prints_a_sentence_not_a_dict(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        cli,
        ["synth", "--format", "jacquard", "-n", "4", "--size", "64", "--views", "1", "--defects", "0.5",
         "--grasp-defects", "0.3", "-o", str(tmp_path / "j")],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    line = res.output.strip().splitlines()[-1]
    assert "{" not in line and "'" not in line, line
    assert line.startswith("wrote 4 jacquard images of 4 objects (") and "defects planted: " in line
    planted = re.search(r"defects planted: ([^;]+);", line).group(1)
    manifest = json.loads((tmp_path / "j" / "manifest.json").read_text())
    kinds = Counter(i["defect"] for i in manifest["images"] if i["defect"])
    assert kinds and {p.rsplit(" ", 1)[0]: int(p.rsplit(" ", 1)[1]) for p in planted.split(", ")} == kinds
    one = CliRunner().invoke(
        cli,
        [
            "synth",
            "--format",
            "jacquard",
            "-n",
            "1",
            "--size",
            "64",
            "--views",
            "1",
            "-o",
            str(tmp_path / "one"),
        ],
    )
    assert one.exit_code == 0, one.output
    assert "wrote 1 jacquard image of 1 object (" in one.output and _bad_plurals(one.output) == []


#: words of internals in any command's --help (STYLE.md point 11: say what the user gets and
#: chooses). Module paths (gkdata.x, gknet.x, gkcli.x; a file such as gknet.json is a name the user
#: sees and passes; "-m gkcli.gknet_cli" is a command line the user types), source files (.py), temporary names (.tmp), fsync, threads and the process
#: machinery; "process" alone stays allowed: "one process per name", "Processes that decode" and
#: "per process" (torchrun) are what the user runs and chooses.
INTERNAL_PATTERNS = [
    r"(?<!-m )\b(?:gkdata|gknet|gkcli)\.(?!(?:json|h5|yaml|toml|txt|png|rrd)\b)[a-z_]",
    r"\w\.py\b",
    r"\.tmp\b",
    r"fsync",
    r"\bthreads?\b",
    r"\bsubprocess",
    r"second process",
    r"child process",
    r"process pool",
]


def _all_help() -> list[tuple[str, str]]:
    from test_cli_width import ALL, help_text

    return [(" ".join((prog, *path)), help_text(prog, path, columns=200)) for prog, path in ALL]


def test_internal_patterns_catch_what_they_should() -> None:  # the list itself, on known phrases
    bad = ["(gknet.training.TrainConfig)", "gkdata.splits", "gknet/pick/scoring.py", "FILE.tmp", "(fsync'd)",
           "Threads that encode", "a second process"]  # fmt: skip
    good = ["stored as gknet.json", "gknet predict", "gkdata.", "torchrun -m gkcli.gknet_cli train", "one process per name", "preprocessing",
            "Processes that read and decode samples", "Batch size (per process)"]  # fmt: skip
    assert all(any(re.search(p, s, re.I) for p in INTERNAL_PATTERNS) for s in bad)
    assert not [s for s in good if any(re.search(p, s, re.I) for p in INTERNAL_PATTERNS)]


def test_no_help_of_any_command_describes_internals() -> None:
    found = []
    for name, text in _all_help():
        flat = " ".join(text.split())
        found += [(name, m.group(0)) for p in INTERNAL_PATTERNS for m in re.finditer(p, flat, re.I)]
    assert found == []


def test_count_agrees_with_its_noun() -> None:
    from gkcli.common import count

    assert [count(n, "sample") for n in (0, 1, 2)] == ["0 samples", "1 sample", "2 samples"]
    assert count(1, "match", "matches") == "1 match" and count(3, "match", "matches") == "3 matches"


def test_export_of_one_key_says_one_sample(tmp_path: Path) -> None:
    from gkdata.ingest import IngestOptions, ingest

    write_cornell(tmp_path / "src", 2)
    ingest(IngestOptions("cornell", str(tmp_path / "src"), str(tmp_path / "c.h5")))
    from gkdata.store import open_store

    keys = open_store(str(tmp_path / "c.h5")).keys
    (tmp_path / "k1.txt").write_text(f"{keys[0]}\n")
    args = ["export", str(tmp_path / "c.h5"), "--format", "cornell", "--keys", str(tmp_path / "k1.txt")]
    res = CliRunner().invoke(cli, [*args, "-o", str(tmp_path / "one")])
    assert res.exit_code == 0, res.output
    assert res.output.startswith("exported 1 sample (") and _bad_plurals(res.output) == [], res.output
    res = CliRunner().invoke(cli, [*args[:-2], "-o", str(tmp_path / "two")])
    assert res.exit_code == 0 and res.output.startswith("exported 2 samples ("), res.output


def test_predict_top_1_says_one_grasp(tmp_path: Path) -> None:
    import cv2
    import numpy as np
    import torch

    from gkcli.gknet_cli import cli as gknet_cli
    from gknet.checkpoint import save_checkpoint
    from gknet.models import build_model

    torch.manual_seed(0)
    model = build_model("dla34-tiny", 36)
    sd = model.state_dict()  # every cell a centre, lm / rm of class 18: many grasps decoded
    sd["heads.ct.2.bias"].fill_(3.0)
    for k in ("lm", "rm"):
        sd[f"heads.{k}.2.bias"].fill_(-4.0)
        sd[f"heads.{k}.2.bias"][18] = 1.0
        sd[f"heads.{k}_tag.2.weight"].zero_()
    meta = {"arch": {"arch": "dla34-tiny", "num_classes": 36}, "input_size": 64, "num_classes": 36}
    norm = {"mean": [0.45, 0.42, 0.5], "std": [0.27, 0.26, 0.3]}
    save_checkpoint(
        tmp_path / "t.pt", {"model": sd, **meta, "normalization": norm, "height": 4.0, "preset": "ajd"}
    )
    rgb = tmp_path / "rgb.png"
    noise = np.random.default_rng(0).integers(0, 255, (128, 128, 3), dtype=np.uint8)
    cv2.imwrite(str(rgb), cv2.GaussianBlur(noise, (0, 0), 5))  # smooth: peaks that pair into grasps
    base = ["predict", "--checkpoint", str(tmp_path / "t.pt"), str(rgb), "--device", "cpu", "--top"]
    doc = json.loads(CliRunner().invoke(gknet_cli, [*base, "1", "--json"]).stdout)
    assert len(doc["grasps"]) == 1
    res = CliRunner().invoke(gknet_cli, [*base, "1"])
    assert res.exit_code == 0 and f"{rgb}: 1 grasp (" in " ".join(res.output.split()), res.output
    many = CliRunner().invoke(gknet_cli, [*base, "3"])
    assert many.exit_code == 0 and f"{rgb}: 3 grasps (" in " ".join(many.output.split()), many.output
