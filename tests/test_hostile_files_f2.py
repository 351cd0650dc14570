"""Verifier findings N4, N5, N6, N10, N11: a full disk outside export, duplicated keys in camera
files, NaN accuracies and a mislabelled dataset in report inputs, InputError from every file
option, and messages that say what a file really is.

Expected texts come from the OS (``os.strerror``) or from the inputs written here, never from the
code under test."""

from __future__ import annotations

import errno
import json
import os
import resource
import signal
import statistics
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from gkcli.gkdata_cli import cli as gkdata_cli
from gkcli.gknet_cli import cli as gknet_cli
from gkdata.camera import CameraFileError, read_camera, read_extrinsics
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.synth import SynthOptions, synth_dataset
from gknet.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from gknet.models.release_import import ReleaseImportError, read_release_state_dict
from gknet.report import load_result
from gknet.report_inputs import ReportError

ENOSPC_TEXT = os.strerror(errno.ENOSPC)  # "No space left on device"
EFBIG_TEXT = os.strerror(errno.EFBIG)  # "File too large"


def _fsize_limit() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))


def _error_lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


# -- N4: a full disk while saving a checkpoint or writing a synthetic dataset ----------------------


def test_a_full_disk_while_saving_a_checkpoint_keeps_the_previous_one(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "last.pt"
    save_checkpoint(path, {"model": {"w": torch.ones(3)}})
    before = path.read_bytes()

    def full_disk(obj: object, f: object) -> None:
        f.write(b"PK\x03\x04 half a checkpoint")  # type: ignore[attr-defined]
        raise OSError(errno.ENOSPC, ENOSPC_TEXT)

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(CheckpointError) as e:
        save_checkpoint(path, {"model": {"w": torch.zeros(3)}})
    assert e.value.kind == "write"
    assert str(e.value) == f"{path}: cannot write the checkpoint ({ENOSPC_TEXT})"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]  # no temporary file left
    assert path.read_bytes() == before


def test_torchs_writer_failing_under_a_size_limit_is_one_checkpoint_error(tmp_path: Path) -> None:
    """The real torch zip writer: the OS error (EFBIG here, ENOSPC on a full disk) surfaces as
    torch's RuntimeError 'enforce fail at inline_container.cc'; ours names the file and the reason."""
    code = (
        "import torch, sys\n"
        "from gknet.checkpoint import CheckpointError, save_checkpoint\n"
        "try:\n"
        "    save_checkpoint('c.pt', {'model': {'w': torch.arange(100_000, dtype=torch.float32)}})\n"
        "except CheckpointError as exc:\n"
        "    print(exc.kind, exc, sep='|')\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        preexec_fn=_fsize_limit,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"write|c.pt: cannot write the checkpoint ({EFBIG_TEXT})", r.stdout + r.stderr
    assert list(tmp_path.iterdir()) == []


def test_train_on_a_full_disk_is_one_line_exit_3(tmp_path: Path, monkeypatch) -> None:
    synth_dataset(SynthOptions("jacquard", 4, str(tmp_path / "src"), seed=1, size=64, views=2))
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "j.h5")))

    def full_disk(obj: object, f: object) -> None:
        raise OSError(errno.ENOSPC, ENOSPC_TEXT)

    monkeypatch.setattr(torch, "save", full_disk)
    out = tmp_path / "run"
    r = CliRunner().invoke(
        gknet_cli,
        ["train", "--store", str(tmp_path / "j.h5"), "--arch", "resnet18-tiny", "--input-size", "64"]
        + ["--batch-size", "2", "--epochs", "1", "--out", str(out)],
    )
    assert r.exit_code == 3, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit)
    assert r.stderr.strip() == f"gknet: error: {out / 'last.pt'}: cannot write the checkpoint ({ENOSPC_TEXT})"
    assert not (out / "last.pt").exists() and not list(out.glob(".*tmp"))


@pytest.mark.parametrize("fmt", ["cornell", "jacquard"])
def test_synth_under_a_size_limit_names_the_output_file_not_the_partial_one(fmt: str, tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "gkcli.gkdata_cli", "synth", "--format", fmt, "-n", "2", "-o", "out"],
        cwd=tmp_path,
        preexec_fn=_fsize_limit,
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = _error_lines(r.stderr)
    assert r.returncode == 3 and len(lines) == 1, r.stderr
    assert lines[0].startswith("gkdata: error: out/") and lines[0].endswith(
        f": cannot write the file ({EFBIG_TEXT})"
    )
    assert ".partial" not in r.stderr
    assert list(tmp_path.iterdir()) == []  # nothing half-written


# -- N5: a key given twice in a camera or extrinsics file -------------------------------------------

_CAMERA = "fx: 1000\nfy: 1000\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n"


def test_a_camera_key_given_twice_is_refused_in_yaml_and_json(tmp_path: Path) -> None:
    y = tmp_path / "cam.yaml"
    y.write_text(_CAMERA + "fx: 5\n")
    with pytest.raises(CameraFileError) as e:
        read_camera(y)
    assert e.value.kind == "duplicate_key"
    assert str(e.value).startswith(f"{y}:7: key 'fx' given twice (first on line 1)")
    j = tmp_path / "cam.json"
    j.write_text('{"fx": 1000, "fy": 1000, "cx": 320, "cy": 240, "width": 640, "height": 480,\n "fx": 5}')
    with pytest.raises(CameraFileError) as e:
        read_camera(j)
    assert str(e.value).startswith(f"{j}:2: key 'fx' given twice (first on line 1)")
    ok = tmp_path / "ok.yaml"
    ok.write_text(_CAMERA)
    assert read_camera(ok).fx == 1000.0


def test_a_nested_key_given_twice_is_refused_in_extrinsics(tmp_path: Path) -> None:
    p = tmp_path / "ext.yaml"
    p.write_text("translation: [0, 0, 1]\nrotation:\n  x: 0\n  y: 0\n  z: 0\n  w: 1\n  w: 0\n")
    with pytest.raises(CameraFileError) as e:
        read_extrinsics(p)
    assert str(e.value) == (
        f"{p}:7: key 'w' given twice (first on line 6); an extrinsics file gives each key once"
    )


def test_pick_with_a_duplicated_camera_key_is_one_line_exit_2(tmp_path: Path) -> None:
    import cv2

    cv2.imwrite(str(tmp_path / "d.png"), np.full((48, 64), 800, np.uint16))
    (tmp_path / "c.json").write_text("[[32, 24, 10, 5, 0]]")
    (tmp_path / "cam.yaml").write_text(_CAMERA + "fx: 5\n")
    r = CliRunner().invoke(
        gknet_cli,
        ["pick", "--depth", str(tmp_path / "d.png"), "--candidates", str(tmp_path / "c.json")]
        + ["--camera", str(tmp_path / "cam.yaml")],
    )
    assert r.exit_code == 2, r.output
    assert _error_lines(r.stderr) == [
        f"gknet: error: {tmp_path / 'cam.yaml'}:7: key 'fx' given twice (first on line 1); "
        "a camera file gives each key once"
    ]


# -- N6: NaN accuracies, a dataset its config contradicts -----------------------------------------


def _cv(root: Path, top1s: list[float], **over: object) -> Path:
    out = root / "cv"
    out.mkdir()
    folds = [
        {
            "fold": i,
            "run": str(out / f"fold-{i}"),
            "test_keys": [f"k{i}"],
            "train_samples": 80,
            "val_samples": 10,
            "test_samples": 20,
            "best_epoch": 20,
            "top1": t,
            "top1_no_filter": t,
            "top5": t,
            "top5_no_filter": t,
            "fps": 10.0,
            "device": "test CPU",
        }
        for i, t in enumerate(top1s)
    ]
    ms = ("top1", "top1_no_filter", "top5", "top5_no_filter", "fps")
    cv = {
        "format": "gknet-cv",
        "format_version": "1.0",
        "store": "c.h5",
        "folds": len(folds),
        "mode": "image",
        "recipe": "paper-cornell",
        "overrides": {},
        "arch": "dla34",
        "dataset": "cornell",
        "device": "test CPU",
        "config": {"arch": "dla34", "preset": "cornell", "num_classes": 18},
        "finished": True,
        "fold_results": folds,
        "mean": {k: statistics.mean(f[k] for f in folds) for k in ms},
        "std": {k: statistics.stdev(f[k] for f in folds) for k in ms},
    }
    cv.update(over)
    (out / "cv.json").write_text(json.dumps(cv))  # json.dumps writes NaN as the token NaN
    return out


def test_a_nan_mean_in_cv_json_is_refused_naming_the_field(tmp_path: Path) -> None:
    good = _cv(tmp_path, [0.95, 0.97])
    assert load_result(good).metrics["top1"] == pytest.approx(96.0)  # (95 + 97) / 2
    doc = json.loads((good / "cv.json").read_text())
    doc["mean"]["top1"] = float("nan")
    (good / "cv.json").write_text(json.dumps(doc))
    assert '"top1": NaN' in (good / "cv.json").read_text()
    with pytest.raises(ReportError, match=r"cv\.json: /mean/top1: nan is not a finite number"):
        load_result(good)
    r = CliRunner().invoke(gknet_cli, ["report", str(good)])
    assert r.exit_code == 3 and "/mean/top1" in r.stderr, r.output


def test_a_nan_accuracy_in_an_eval_summary_is_refused(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"arch": "dla34", "num_classes": 18, "preset": None}))
    summary = {
        "format": "gknet-eval-summary",
        "format_version": "1.0",
        "samples": 10,
        "selected": 10,
        "unusable": [],
        "top1_accuracy": 0.5,
        "top5_accuracy": 0.6,
        "top1_accuracy_no_filter": 0.5,
        "top5_accuracy_no_filter": 0.6,
        "height": 20.0,
        "height_source": "checkpoint",
        "mode": "checkpoint",
        "checkpoint": "best.pt",
        "store": "s.h5",
        "split": "test",
        "arch": {"arch": "dla34", "num_classes": 18},
        "epoch": 1,
        "speed": {
            "device": "test CPU",
            "runs": 5,
            "forward_ms": 1.0,
            "decode_ms": 1.0,
            "total_ms": 2.0,
            "fps": 500.0,
            "input_size": 256,
        },
        "per_sample_file": "eval-test.jsonl",
    }
    assert validate(summary, load_schema("eval-summary")) == []
    (run / "eval-test.json").write_text(json.dumps(summary))
    assert load_result(run).metrics["top1"] == pytest.approx(50.0)
    summary["top1_accuracy"] = float("nan")
    (run / "eval-test.json").write_text(json.dumps(summary))
    with pytest.raises(ReportError, match=r"eval-test\.json: /top1_accuracy: nan is not a finite number"):
        load_result(run)
    (run / "eval-test.json").unlink()
    (run / "eval-test.jsonl").write_text('{"top1": true, "top1_no_filter": true, "top5": Infinity}\n')
    with pytest.raises(ReportError, match=r"eval-test\.jsonl:1: Infinity is not a finite number"):
        load_result(run)


@pytest.mark.parametrize(
    "config", [{"arch": "dla34", "preset": "ajd", "num_classes": 36}, {"arch": "dla34", "num_classes": 36}]
)
def test_a_cv_json_whose_config_is_the_ajds_is_not_put_in_cornells_table(
    tmp_path: Path, config: dict
) -> None:
    out = _cv(tmp_path, [0.95, 0.97], dataset="cornell", config=config)
    with pytest.raises(ReportError, match=r"cv\.json: /dataset: 'cornell' but its config's"):
        load_result(out)


# -- N10: every file option turns InputError into one line ----------------------------------------


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="needs /dev/zero")
def test_a_device_given_as_a_file_is_one_line(tmp_path: Path) -> None:
    import cv2

    cv2.imwrite(str(tmp_path / "d.png"), np.full((48, 64), 800, np.uint16))
    (tmp_path / "c.json").write_text("[[32, 24, 10, 5, 0]]")
    d, c = str(tmp_path / "d.png"), str(tmp_path / "c.json")
    want = "/dev/zero: is a device or socket, not a regular file; not read"
    for args, code in (
        (["pick", "--depth", d, "--candidates", "/dev/zero"], 3),
        (["pick", "--depth", d, "--candidates", c, "--gripper", "/dev/zero"], 2),
        (["pick", "--depth", d, "--candidates", c, "--camera", "/dev/zero"], 2),
        (["train", "--store", d, "--config", "/dev/zero", "--out", str(tmp_path / "r")], 2),
    ):
        r = CliRunner().invoke(gknet_cli, args)
        assert r.exit_code == code, (args, r.output)
        assert _error_lines(r.stderr) == [f"gknet: error: {want}"], (args, r.output)


# -- N11: messages that say what a file really is --------------------------------------------------


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="needs /dev/zero")
def test_checkpoint_messages_say_what_the_file_is(tmp_path: Path) -> None:
    link = tmp_path / "zero.pt"
    link.symlink_to("/dev/zero")
    zeros = tmp_path / "zeros.pt"
    zeros.write_bytes(bytes(1_000_000))
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    text = tmp_path / "text.pt"
    text.write_bytes(b"hi\n")
    cases = {
        Path("/dev/zero"): "/dev/zero: is a device, FIFO or socket, not a checkpoint file; not read",
        link: f"{link}: is a device, FIFO or socket (a link to /dev/zero), not a checkpoint file; not read",
        zeros: f"{zeros}: not a torch checkpoint (a zip archive or a pickle); its first bytes are 00 00 00 00 "
        "(zero-filled?)",
        empty: f"{empty}: not a torch checkpoint (a zip archive or a pickle); its first bytes are nothing "
        "(an empty file)",
        text: f"{text}: not a torch checkpoint (a zip archive or a pickle); its first bytes are 68 69 0a",
        tmp_path / "absent.pt": f"{tmp_path / 'absent.pt'}: no such checkpoint file",
    }
    for path, want in cases.items():
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(path)
        assert str(e.value) == want
    r = CliRunner().invoke(gknet_cli, ["eval", "--checkpoint", str(zeros), "--store", str(zeros)])
    assert r.exit_code == 3 and _error_lines(r.stderr) == [f"gknet: error: {cases[zeros]}"], r.output
    good = save_checkpoint(tmp_path / "ok.pt", {"model": {}})
    assert torch.load(good, weights_only=True)["format"] == "gknet-checkpoint"  # the check lets a real one by


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="needs /dev/zero")
def test_report_names_a_cv_json_or_eval_summary_that_links_to_a_device(tmp_path: Path) -> None:
    run = tmp_path / "R"
    run.mkdir()
    (run / "cv.json").symlink_to("/dev/zero")
    with pytest.raises(ReportError) as e:
        load_result(run)
    assert str(e.value) == (
        f"{run / 'cv.json'}: is a device or socket, not a regular file; not read "
        f"({run / 'cv.json'} is a link to /dev/zero)"
    )
    ev = tmp_path / "E"
    ev.mkdir()
    (ev / "config.json").write_text(json.dumps({"arch": "dla34", "num_classes": 18}))
    (ev / "eval-test.json").symlink_to("/dev/zero")
    with pytest.raises(ReportError, match=r"eval-test\.json: is a device or socket.*is a link to /dev/zero"):
        load_result(ev / "eval-test.json")


def test_export_to_a_link_says_it_is_a_link(tmp_path: Path) -> None:
    synth_dataset(SynthOptions("jacquard", 2, str(tmp_path / "src"), seed=1, size=64, views=2))
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "j.h5")))
    (tmp_path / "a").mkdir()
    (tmp_path / "HL").symlink_to("a")
    r = CliRunner().invoke(
        gkdata_cli, ["export", str(tmp_path / "j.h5"), "--format", "jacquard", "-o", str(tmp_path / "HL")]
    )
    assert r.exit_code == 3, r.output
    assert _error_lines(r.stderr) == [
        f"gkdata: error: -o {tmp_path / 'HL'}: is a symbolic link (to a); give the folder itself"
    ]


def test_import_official_shows_no_torch_warning_for_a_quantized_tensor(tmp_path: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        q = torch.quantize_per_tensor(torch.randn(4), 0.1, 0, torch.qint8)
    torch.save({"state_dict": {"w": q}}, tmp_path / "q.pth")
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        state, _ = read_release_state_dict(tmp_path / "q.pth")
    assert [str(w.message) for w in seen] == []
    assert state["w"].is_quantized  # read as it is; the import refuses it in one line of ours
    with pytest.raises(ReleaseImportError, match="no such file"):
        read_release_state_dict(tmp_path / "absent.pth")


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="needs /dev/zero")
def test_init_weights_from_a_device_say_it_is_a_device(tmp_path: Path) -> None:
    from gknet.models.loading import read_weights

    with pytest.raises(FileNotFoundError) as e:
        read_weights("/dev/zero")
    assert str(e.value) == "/dev/zero: is a device, FIFO or socket, not a checkpoint file"
    with pytest.raises(FileNotFoundError) as e:
        read_weights(str(tmp_path))
    assert str(e.value) == f"{tmp_path}: is a folder, not a checkpoint file"
    with pytest.raises(FileNotFoundError, match="no checkpoint file at"):
        read_weights(str(tmp_path / "absent.pt"))
