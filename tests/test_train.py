"""gknet train / eval / predict: resume after kill -9 reproduces the uninterrupted run, NaN stops
cleanly, checkpoints are atomic and versioned, eval and predict give what the schemas say."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import gkdata
from gkcli.gknet_cli import cli
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.synth import SynthOptions, synth_dataset
from gknet.checkpoint import CHECKPOINT_VERSION, CheckpointError, load_checkpoint, save_checkpoint
from gknet.training import TrainConfig, TrainingError, train

REPO = Path(__file__).resolve().parents[1]
TINY = ["--arch", "dla34-tiny", "--input-size", "64", "--batch-size", "2", "--lr", "1e-3", "--seed", "3"]


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("train")
    synth_dataset(SynthOptions("jacquard", 10, str(root / "src"), seed=2, size=128, views=2))
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "j.h5")))
    return root / "j.h5"


def tiny(store: Path, out: Path, **kw: Any) -> TrainConfig:
    base = dict(
        store=str(store),
        out=str(out),
        arch="dla34-tiny",
        input_size=64,
        batch_size=2,
        lr=1e-3,
        seed=3,
        epochs=2,
        train_split="all",
        val_split="all",
        lr_steps=[1],
    )
    base.update(kw)
    return TrainConfig(**base)


def quiet(_: str) -> None:
    pass


def state(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path)["model"]


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def env1() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def test_train_writes_checkpoints_logs_and_summary(store: Path, tmp_path: Path) -> None:
    s = train(tiny(store, tmp_path / "run"), say=quiet, progress=False)
    out = tmp_path / "run"
    assert s["finished"] and s["epochs"] == 2 and s["train_samples"] == 10
    n_batches = 5  # 10 samples, batch 2
    assert s["steps"] == 2 * n_batches
    steps = rows(out / "steps.csv")
    assert [int(r["step"]) for r in steps] == list(range(1, 11))
    assert all(np.isfinite(float(r["total"])) for r in steps)
    assert float(steps[0]["lr"]) == pytest.approx(1e-3) and float(steps[-1]["lr"]) == pytest.approx(
        1e-4
    )  # lr step after epoch 1
    ep = rows(out / "epochs.csv")
    assert [int(r["epoch"]) for r in ep] == [1, 2] and all(0 <= float(r["val_top1"]) <= 1 for r in ep)
    ck = load_checkpoint(out / "last.pt")
    assert ck["format_version"] == CHECKPOINT_VERSION and ck["epoch"] == 2 and ck["step"] == 10
    assert ck["num_classes"] == 36 and ck["input_size"] == 64 and ck["preset"] == "ajd"
    assert len(ck["normalization"]["mean"]) == 3 and all(0 < v < 1 for v in ck["normalization"]["std"])
    assert ck["config"]["arch"] == "dla34-tiny" and ck["height"] > 0
    best = load_checkpoint(out / "best.pt")
    assert best["best"]["epoch"] in (1, 2) and best["epoch"] == best["best"]["epoch"]
    import rerun as rr

    ents = {c.entity_path for c in rr.chunk.RrdReader(out / "metrics-0.rrd").stream()}
    assert {"/train/total", "/train/lr", "/epoch/val_top1"} <= ents
    assert json.loads((out / "summary.json").read_text())["steps"] == 10


def test_refuses_to_overwrite_a_run_and_resume_without_one(store: Path, tmp_path: Path) -> None:
    with pytest.raises(TrainingError, match="nothing to resume"):
        train(tiny(store, tmp_path / "none"), resume=True, say=quiet, progress=False)
    train(tiny(store, tmp_path / "r", epochs=1), say=quiet, progress=False, stop_after_steps=1)
    with pytest.raises(TrainingError, match="already holds a run"):
        train(tiny(store, tmp_path / "r"), say=quiet, progress=False)


def test_stop_and_resume_equals_uninterrupted(store: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    train(tiny(store, tmp_path / "a", augment=True), say=quiet, progress=False)
    torch.manual_seed(0)
    train(
        tiny(store, tmp_path / "b", augment=True), say=quiet, progress=False, stop_after_steps=3
    )  # mid epoch 1
    assert load_checkpoint(tmp_path / "b" / "last.pt")["batch_in_epoch"] == 3
    torch.manual_seed(123)  # the resumed run must not depend on the caller's RNG
    s = train(tiny(store, tmp_path / "b", augment=True), resume=True, say=quiet, progress=False)
    assert s["steps"] == 10
    a, b = state(tmp_path / "a" / "last.pt"), state(tmp_path / "b" / "last.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    ra, rb = rows(tmp_path / "a" / "steps.csv"), rows(tmp_path / "b" / "steps.csv")
    assert [r["step"] for r in rb] == [r["step"] for r in ra]
    for x, y in zip(ra, rb):
        assert float(x["total"]) == pytest.approx(float(y["total"]), rel=1e-4)


@pytest.mark.slow
def test_kill_9_and_resume_equals_uninterrupted(store: Path, tmp_path: Path) -> None:
    base = [
        sys.executable,
        "-m",
        "gkcli.gknet_cli",
        "train",
        "--store",
        str(store),
        *TINY,
        "--epochs",
        "2",
        "--lr-steps",
        "1",
        "--save-every",
        "1",
        "--config",
    ]
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"train_split": "all", "val_split": "all"}))
    ref = subprocess.run(
        [*base, str(cfg), "--out", str(tmp_path / "ref")],
        env=env1(),
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert ref.returncode == 0, ref.stderr
    proc = subprocess.Popen(
        [*base, str(cfg), "--out", str(tmp_path / "k")],
        env=env1(),
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    steps = tmp_path / "k" / "steps.csv"
    t0 = time.monotonic()
    while not (steps.exists() and len(steps.read_text().splitlines()) >= 5):  # header + 4 steps
        assert proc.poll() is None and time.monotonic() - t0 < 300
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    killed_at = load_checkpoint(tmp_path / "k" / "last.pt")["step"]
    assert 3 <= killed_at < 10
    res = subprocess.run(
        [*base, str(cfg), "--out", str(tmp_path / "k"), "--resume"],
        env=env1(),
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    assert "resuming at epoch" in res.stdout
    a, b = state(tmp_path / "ref" / "last.pt"), state(tmp_path / "k" / "last.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    assert [r["step"] for r in rows(steps)] == [str(i) for i in range(1, 11)]


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import gknet.losses as losses

    real = losses.gknet_loss
    calls = {"n": 0}

    def flaky(outputs: Any, targets: Any, **kw: Any) -> Any:
        calls["n"] += 1
        total, parts = real(outputs, targets, **kw)
        if calls["n"] == 4:
            return total * float("nan"), {**parts, "total": float("nan")}
        return total, parts

    monkeypatch.setattr(losses, "gknet_loss", flaky)
    with pytest.raises(
        TrainingError, match=r"non-finite loss at epoch 1, step 4 .*holds the last good state \(step 3\)"
    ) as caught:
        train(tiny(store, tmp_path / "n", save_every=1), say=quiet, progress=False)
    assert caught.value.kind == "non_finite"  # what the CLI decides its exit 4 on
    ck = load_checkpoint(tmp_path / "n" / "last.pt")
    assert ck["step"] == 3 and all(
        torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point()
    )


def test_checkpoint_versions_and_torn_files(tmp_path: Path) -> None:
    p = tmp_path / "c.pt"
    good = {
        "model": {"w": torch.ones(2)},
        "arch": {"arch": "x"},
        "normalization": {"mean": [0.5, 0.5, 0.5], "std": [0.2, 0.2, 0.2]},
        "input_size": 64,
        "num_classes": 36,
    }
    save_checkpoint(p, good)
    assert not (tmp_path / "c.pt.tmp").exists()
    assert torch.equal(load_checkpoint(p)["model"]["w"], torch.ones(2))
    save_checkpoint(p, {**good, "format_version": "1.0"})
    data = torch.load(p, weights_only=True)
    data["format_version"] = "2.0"
    torch.save(data, p)
    with pytest.raises(CheckpointError, match="newer than this gknet reads"):
        load_checkpoint(p)
    p.write_bytes(open(tmp_path / "c.pt", "rb").read()[:100])
    with pytest.raises(CheckpointError, match="cannot read the checkpoint"):
        load_checkpoint(p)
    torch.save({"hello": 1}, p)
    with pytest.raises(CheckpointError, match="not a gknet checkpoint"):
        load_checkpoint(p)


@pytest.fixture(scope="module")
def trained(store: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("trained") / "run"
    train(tiny(store, out, epochs=1), say=quiet, progress=False)
    return out / "best.pt"


def test_eval_cli_reports_both_columns_speed_and_jsonl(store: Path, trained: Path, tmp_path: Path) -> None:
    jl = tmp_path / "e.jsonl"
    res = CliRunner().invoke(
        cli,
        [
            "eval",
            "--checkpoint",
            str(trained),
            "--store",
            str(store),
            "--split",
            "all",
            "--per-sample",
            str(jl),
            "--speed-runs",
            "3",
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert rep["samples"] == 10 and rep["split"] == "all"
    lines = [json.loads(x) for x in jl.read_text().splitlines()]
    assert "per_sample" not in rep  # --json prints the summary; the rows are the --per-sample file's
    from gkdata.store import open_store

    s = open_store(store)  # the rows are every sample's, in store order
    try:
        assert len(lines) == 10 and [x["key"] for x in lines] == list(s.keys)
    finally:
        s.close()
    assert rep["top1_accuracy"] == pytest.approx(sum(x["top1"] for x in lines) / 10)
    assert rep["top1_accuracy_no_filter"] == pytest.approx(sum(x["top1_no_filter"] for x in lines) / 10)
    assert all(x["top5"] or not x["top1"] for x in lines)  # top-1 correct implies top-5 correct
    sp = rep["speed"]
    assert sp["runs"] == 3 and sp["total_ms"] == pytest.approx(sp["forward_ms"] + sp["decode_ms"], abs=2e-3)
    assert "threads" in sp["device"] or "GPU" in sp["device"] or "NVIDIA" in sp["device"]


def test_eval_needs_a_checkpoint_or_oracle(store: Path) -> None:
    res = CliRunner().invoke(cli, ["eval", "--store", str(store)])
    assert res.exit_code == 2 and "either --checkpoint" in res.output


def test_predict_json_matches_schema_and_the_recording(store: Path, trained: Path, tmp_path: Path) -> None:
    src = store.parent / "src"
    rgb = sorted(src.glob("*/*_RGB.png"))[0]
    depth = Path(str(rgb).replace("_RGB.png", "_perfect_depth.tiff"))
    rrd = tmp_path / "p.rrd"
    res = CliRunner().invoke(
        cli,
        [
            "predict",
            "--checkpoint",
            str(trained),
            str(rgb),
            "--depth",
            str(depth),
            "--top",
            "3",
            "--save",
            str(rrd),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert validate(doc, load_schema("prediction")) == []
    assert len(doc["grasps"]) == len(doc["scores"]) == len(doc["lm"]) <= 3
    assert doc["scores"] == sorted(doc["scores"], reverse=True)
    ck = load_checkpoint(trained)
    assert all(g[3] == pytest.approx(ck["height"]) for g in doc["grasps"])
    import rerun as rr

    ents = {c.entity_path for c in rr.chunk.RrdReader(rrd).stream()}
    assert {"/predict/rgb", "/predict/depth", "/predict/grasps", "/predict/keypoints/lm"} <= ents


def test_predict_errors_name_the_file(trained: Path, tmp_path: Path) -> None:
    bad = tmp_path / "x.png"
    bad.write_bytes(b"not a png")
    res = CliRunner().invoke(cli, ["predict", "--checkpoint", str(trained), str(bad)])
    assert res.exit_code == 3 and f"{bad}: not a readable image" in res.output


@pytest.mark.slow
def test_two_process_gloo_training_splits_the_data_and_rank0_writes(store: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"train_split": "all", "val_split": "all", "lr_steps": [1]}))
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        "29517",
        "-m",
        "gkcli.gknet_cli",
        "train",
        "--store",
        str(store),
        *TINY,
        "--epochs",
        "1",
        "--device",
        "cpu",
        "--config",
        str(cfg),
        "--out",
        str(tmp_path / "ddp"),
        "--json",
    ]
    res = subprocess.run(cmd, env=env1(), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((tmp_path / "ddp" / "summary.json").read_text())
    assert summary["world_size"] == 2
    assert json.loads(res.stdout) == summary  # one report on stdout, rank 0's (the file's)
    # 10 samples over 2 ranks: 5 each, batch 2 -> 3 steps per epoch on every rank
    assert summary["steps"] == 3
    assert [int(r["step"]) for r in rows(tmp_path / "ddp" / "steps.csv")] == [1, 2, 3]  # rank 0 alone wrote
    ck = load_checkpoint(tmp_path / "ddp" / "last.pt")
    assert not any(
        k.startswith("module.") for k in ck["model"]
    )  # the plain model's weights, not DDP's wrapper
    assert len(list((tmp_path / "ddp").glob("metrics-*.rrd"))) == 1


@pytest.mark.slow
def test_overfit_the_real_jacquard_samples(samples: Path, tmp_path: Path) -> None:
    """Targets, losses and decoder agree: a small GKNet trained on the 10 real Jacquard samples
    and evaluated on the same images reaches >= 95 % top-1 (with the orientation filter)."""
    store = tmp_path / "real.h5"
    ingest(IngestOptions("jacquard", str(samples / "jacquard"), str(store)))
    out = tmp_path / "of"
    s = train(
        TrainConfig(
            store=str(store),
            out=str(out),
            arch="dla34-tiny",
            input_size=256,
            batch_size=2,
            lr=1e-3,
            epochs=70,
            lr_steps=[60],
            augment=False,
            train_split="all",
            val_split="all",
            val_every=10,
        ),
        say=quiet,
        progress=False,
    )
    assert s["train_samples"] == 10
    from gknet.data import GraspDataset, Normalization
    from gknet.evaluate import evaluate_model
    from gknet.predict import decode_params, load_model

    model, ck = load_model(out / "best.pt")  # chosen on val = the same 10 images (an overfit check)
    ds = GraspDataset(
        store, input_size=256, num_classes=36, norm=Normalization.from_dict(ck["normalization"])
    )
    ev = evaluate_model(model, ds, params=decode_params(ck, True), height=float(ck["height"]))
    assert ev["samples"] == 10 and ev["top1_accuracy"] >= 0.95, ev["per_sample"]


def test_kfold_splits_are_disjoint_and_cover(tmp_path: Path) -> None:
    from gkdata.splits import kfold_keys

    items = [(f"pcd{i:04d}", f"obj{i // 4}") for i in range(200)]
    for object_wise in (False, True):
        tests: list[str] = []
        for fold in range(5):
            p = kfold_keys(items, 5, fold, object_wise=object_wise)
            assert set(p["train"]).isdisjoint(p["test"]) and set(p["val"]).isdisjoint(p["test"])
            assert set(p["train"]) | set(p["val"]) | set(p["test"]) == {k for k, _ in items}
            tests += p["test"]
            if object_wise:  # no object on both sides
                obj = dict(items)
                assert not {obj[k] for k in p["test"]} & {obj[k] for k in p["train"] + p["val"]}
                assert not {obj[k] for k in p["val"]} & {obj[k] for k in p["train"]}
        assert sorted(tests) == sorted(k for k, _ in items)  # every sample is tested exactly once
        assert all(len(kfold_keys(items, 5, f, object_wise=object_wise)["test"]) > 10 for f in range(5))
    with pytest.raises(ValueError, match="object-wise folds need an object id"):
        kfold_keys([("a", None)], 5, 0, object_wise=True)


def test_train_and_eval_on_a_fold(store: Path, tmp_path: Path) -> None:
    from gknet.training import fold_keys

    cfg = tiny(
        store,
        tmp_path / "kf",
        epochs=1,
        folds=3,
        fold=1,
        fold_mode="object",
        train_split="train",
        val_split="val",
    )
    parts = {p: fold_keys(cfg, p) for p in ("train", "val", "test")}
    s = train(cfg, say=quiet, progress=False, stop_after_steps=1)
    assert s["train_samples"] == len(parts["train"]) and s["val_samples"] == len(parts["val"])
    jl = tmp_path / "kf.jsonl"
    res = CliRunner().invoke(
        cli,
        [
            "eval",
            "--checkpoint",
            str(tmp_path / "kf" / "last.pt"),
            "--store",
            str(store),
            "--split",
            "test",
            "--speed-runs",
            "0",
            "--per-sample",
            str(jl),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert rep["split"].startswith("test (fold 1 of 3, object-wise)")
    rows = [json.loads(x) for x in jl.read_text().splitlines()]
    assert sorted(r["key"] for r in rows) == sorted(parts["test"])


def test_amp_bf16_on_cpu_trains_with_finite_losses(store: Path, tmp_path: Path) -> None:
    s = train(
        tiny(store, tmp_path / "amp", epochs=1, amp=True), say=quiet, progress=False, stop_after_steps=2
    )
    assert s["steps"] == 2
    totals = [float(r["total"]) for r in rows(tmp_path / "amp" / "steps.csv")]
    assert len(totals) == 2 and all(np.isfinite(totals))
    ck = load_checkpoint(tmp_path / "amp" / "last.pt")
    assert ck["config"]["amp"] is True and all(
        v.dtype != torch.bfloat16 for v in ck["model"].values()
    )  # fp32 weights


@pytest.mark.parametrize(
    "setting, message",
    [
        ({"epochs": "3"}, "'epochs' must be int | None (null: the preset's), got str '3'"),
        ({"lr_steps": [1, 2.5]}, "'lr_steps' must be list[int]"),
        ({"augment": 1}, "'augment' must be bool"),
        ({"val_every": 0}, "val_every must be >= 1, got 0"),
        ({"seed": -1}, "seed must be >= 0"),
        ({"aug_scale": [1.2]}, "aug_scale must be [low, high]"),
        ({"aug_flip": 1.5}, "aug_flip in [0, 1]"),
        ({"arch": "dla35"}, "unknown arch 'dla35'"),
        ({"radius": "wide"}, "radius must be"),
        ({"depth_array": "ir"}, "depth_array must be depth or stereo_depth"),
        ({"no_such": 1}, "unknown setting 'no_such'"),
    ],
)
def test_bad_config_values_exit_2_before_anything_is_written(
    store: Path, tmp_path: Path, setting: dict, message: str
) -> None:
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps(setting))
    out = tmp_path / "run"
    res = CliRunner().invoke(cli, ["train", "--store", str(store), "--out", str(out), "--config", str(cfg)])
    assert res.exit_code == 2, res.output
    assert message in res.output
    assert not out.exists()  # no config.json of a run that never started


def test_unusable_inputs_exit_3_and_leave_no_run(tmp_path: Path) -> None:
    """A file that is not a store, or a split with no samples, is an input that cannot be used
    (exit 3, as the --help says), reported without a traceback and before the run folder exists."""
    from gkdata.splits import split_of

    synth_dataset(SynthOptions("jacquard", 1, str(tmp_path / "src"), seed=2, size=64, views=1))
    ingest(IngestOptions("jacquard", str(tmp_path / "src"), str(tmp_path / "one.h5")))
    s = gkdata.open_store(tmp_path / "one.h5")
    held = split_of(s.keys[0], s[0].object_id)  # one object: the other two splits are empty
    empty = next(x for x in ("test", "val", "train") if x != held)
    (tmp_path / "c.json").write_text(json.dumps({"train_split": empty}))
    bad = tmp_path / "x.h5"
    bad.write_text("not a store")
    cases = [
        (["--store", str(bad)], f"{bad}: not a readable HDF5 file"),
        (
            ["--store", str(tmp_path / "one.h5"), "--config", str(tmp_path / "c.json")],
            f"split {empty!r} holds no samples",
        ),
    ]
    for n, (args, message) in enumerate(cases):
        out = tmp_path / f"run{n}"
        res = CliRunner().invoke(cli, ["train", *args, *TINY, "--epochs", "1", "--out", str(out)])
        assert res.exit_code == 3, res.output
        assert message in res.output and "Traceback" not in res.output
        assert not out.exists()


def test_cuda_without_cuda_is_a_usage_error(store: Path, tmp_path: Path) -> None:
    """Exit 2, as eval / predict / pick give for the same option."""
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    res = CliRunner().invoke(
        cli, ["train", "--store", str(store), *TINY, "--device", "cuda", "--out", str(tmp_path / "r")]
    )
    assert res.exit_code == 2 and "torch sees no CUDA device" in res.output, res.output
    assert not (tmp_path / "r").exists()


def test_the_centre_offset_head_is_trained_with_its_loss(store: Path, tmp_path: Path) -> None:
    """The release's architectures build ct_reg and the release's trainer puts an L1 term on it
    (dbmctdet.py: ct_reg_loss): ours logs offset_ct in steps.csv and its weights move."""
    from gknet.models import build_model

    cfg = tiny(store, tmp_path / "ct", arch="resnet18", epochs=1)
    train(cfg, say=quiet, progress=False, stop_after_steps=2)
    steps = rows(tmp_path / "ct" / "steps.csv")
    assert len(steps) == 2 and all(float(r["offset_ct"]) > 0 for r in steps)
    torch.manual_seed(cfg.seed)
    initial = build_model("resnet18", 36).state_dict()
    trained = state(tmp_path / "ct" / "last.pt")
    head = [k for k in trained if k.startswith("ct_reg.") and k.endswith("weight")]
    assert head and all(not torch.equal(trained[k], initial[k]) for k in head)
    # and the plain networks, which build no ct_reg, log nothing for it
    train(tiny(store, tmp_path / "plain", epochs=1), say=quiet, progress=False, stop_after_steps=1)
    assert rows(tmp_path / "plain" / "steps.csv")[0]["offset_ct"] == ""
