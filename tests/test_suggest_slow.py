"""Slow: the suggestion-recovery measurement end to end (issue 26.5). ``gkdata synth
--grasp-defects`` removes grasps (truth in the manifest), a GKNet is trained on the store with the
demo's recipe (fewer images and epochs here; benchmarks/bench_suggest.py runs the full one),
``gknet suggest`` stores its suggestions, gkdata reads them back, and the share of removed grasps
they recover (:func:`gkdata.curation.suggestions.measure_recovery`) equals a brute-force count made
with shapely polygons one pair at a time."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

pytestmark = pytest.mark.slow


def _brute_recovered(manifest: dict, back: object, k: int, iou: float) -> tuple[int, int]:
    """(removed, recovered at k) by hand: shapely rectangles, one pair at a time."""
    from shapely.geometry import Polygon

    def poly(g: np.ndarray) -> Polygon:
        cx, cy, w, h, t = (float(v) for v in g)
        u = np.array([math.cos(t), math.sin(t)])
        v = np.array([-math.sin(t), math.cos(t)])
        c = np.array([cx, cy])
        return Polygon(
            [
                c - w / 2 * u - h / 2 * v,
                c + w / 2 * u - h / 2 * v,
                c + w / 2 * u + h / 2 * v,
                c - w / 2 * u + h / 2 * v,
            ]
        )

    removed = found = 0
    for img in manifest["images"]:
        for m in img.get("missing_grasps", []):
            removed += 1
            g = np.asarray(m["grasp"], np.float64)
            for p in back.image(img["key"]).grasps[:k].astype(np.float64):  # type: ignore[attr-defined]
                d = abs(((p[4] - g[4] + math.pi / 2) % math.pi) - math.pi / 2)
                a, b = poly(p), poly(g)
                inter = a.intersection(b).area
                if d < math.pi / 6 and inter / (a.area + b.area - inter) > iou:
                    found += 1
                    break
    return removed, found


def _train_like_demo(store: Path, out: Path, *, seed: int, epochs: int) -> Path:
    """The demo's recipe (gknet.demo.DemoOptions: arch, input, lr and its drop, batch, augmentation)."""
    from gknet.demo import DemoOptions
    from gknet.training import TrainConfig, train

    d = DemoOptions()
    cfg = TrainConfig(
        store=str(store),
        out=str(out),
        arch=d.train_arch,
        input_size=d.train_input,
        epochs=epochs,
        lr=d.train_lr,
        lr_steps=[max(1, epochs - d.train_lr_drop)],
        batch_size=d.train_batch,
        seed=seed,
        aug_scale=[0.8, 1.2],
        aug_shift=0.1,
    )
    train(cfg, say=lambda m: None)
    return out / "best.pt"


def test_suggestions_recover_removed_grasps_as_measured_by_hand(tmp_path: Path) -> None:
    from gkcli.gknet_cli import cli
    from gkdata.curation.suggestions import measure_recovery, read_suggestions
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.store import open_store
    from gkdata.synth import SynthOptions, synth_dataset

    manifest = synth_dataset(
        SynthOptions(
            "jacquard",
            60,
            str(tmp_path / "synth"),
            seed=3,
            size=128,
            views=2,
            defect_fraction=0.0,
            grasp_defect_rate=0.2,
        )
    )
    store = tmp_path / "j.h5"
    ingest(IngestOptions("jacquard", str(tmp_path / "synth"), str(store)))
    ckpt = _train_like_demo(store, tmp_path / "run", seed=3, epochs=2)
    res = CliRunner().invoke(
        cli,
        [
            "suggest",
            "--checkpoint",
            str(ckpt),
            "--store",
            str(store),
            "--top",
            "20",
            "--device",
            "cpu",
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    s = open_store(store)
    back = read_suggestions(s)
    s.close()
    assert back is not None and doc["totals"]["images"] == 60 and doc["totals"]["bad_samples"] == 0
    n_missing = sum(len(i.get("missing_grasps", [])) for i in manifest["images"])
    assert n_missing > 0
    r = measure_recovery(manifest, back, tops=(1, 5, 20))
    assert r["removed"] == n_missing
    shares = [r["recovered"][k] for k in ("1", "5", "20")]
    assert shares == sorted(shares)  # more suggestions never recover fewer
    for k in (5, 20):
        removed, found = _brute_recovered(manifest, back, k, 0.2)
        assert removed == n_missing and r["recovered"][str(k)] == pytest.approx(found / removed)
