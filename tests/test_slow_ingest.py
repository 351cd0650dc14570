"""Slow checks: kill -9 of a real ingest process and resume; peak memory over 5,000 images."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from factories import write_jacquard
from test_store_ingest import _store_content

from gkdata.store import validate_store

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parent.parent


def _cmd(src: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "cli.gkdata_cli", "ingest", "jacquard", str(src), "-o", str(out), "--json", *extra]


def _replicate(src: Path, dst: Path, copies: int) -> int:
    """Hard-link every image of ``src`` under new object ids until ``copies`` images exist."""
    images = sorted(p for p in src.rglob("*_RGB.png"))
    n = 0
    while n < copies:
        for rgb in images:
            if n >= copies:
                break
            key = rgb.name[: -len("_RGB.png")]
            view, obj = key.split("_", 1)
            new_obj = f"{n:08x}{obj[8:]}"
            folder = dst / new_obj
            folder.mkdir(parents=True, exist_ok=True)
            for f in rgb.parent.glob(f"{key}_*"):
                os.link(f, folder / f.name.replace(obj, new_obj))
            n += 1
    return n


def test_kill_minus_9_then_resume_matches_uninterrupted(tmp_path: Path) -> None:
    src = tmp_path / "src"
    write_jacquard(src, 6, 5, size=384, seed=31)  # 30 images
    ref = tmp_path / "ref.h5"
    subprocess.run(_cmd(src, ref, "--shard-size", "2"), cwd=REPO, check=True, capture_output=True)
    want = _store_content(ref)
    t_full = float(__import__("json").loads(subprocess.run(
        _cmd(src, tmp_path / "t.h5", "--shard-size", "2"), cwd=REPO, check=True, capture_output=True, text=True).stdout)["seconds"])
    # kill at several moments across the run: during reading, around assembly, near the end
    interrupted = 0
    for frac in (0.15, 0.4, 0.7, 0.9, 0.97):
        out = tmp_path / f"k{frac}.h5"
        for workers in ("1", "2"):
            if out.exists():
                out.unlink()
            p = subprocess.Popen(_cmd(src, out, "--shard-size", "2", "--workers", workers), cwd=REPO,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
            time.sleep(max(0.05, frac * t_full + (0.8 if workers == "2" else 0.3)))
            os.killpg(p.pid, signal.SIGKILL)  # the driver and its worker processes
            p.wait()
            interrupted += Path(str(out) + ".partial").exists()
            # never a half-written store at the output path
            if out.exists():
                assert validate_store(out) == []
            r = subprocess.run(_cmd(src, out, "--shard-size", "2", "--resume"), cwd=REPO, capture_output=True, text=True)
            assert r.returncode == 0, r.stderr
            assert validate_store(out) == []
            assert _store_content(out) == want
            assert not Path(str(out) + ".partial").exists() and not Path(str(out) + ".tmp").exists()
    assert interrupted >= 5, f"only {interrupted} of 10 kills landed mid-ingest"


def test_peak_memory_5000_images_under_1gb(tmp_path: Path) -> None:
    seed_dir = tmp_path / "seed"
    write_jacquard(seed_dir, 10, 5, size=512, seed=32, smooth=True)
    src = tmp_path / "src"
    assert _replicate(seed_dir, src, 5000) == 5000
    out = tmp_path / "big.h5"
    rep, peak_kb = _ingest_peak_rss(src, out)
    assert rep["samples"] == 5000 and rep["grasps"] > 5000
    print(f"peak RSS {peak_kb / 1024:.0f} MiB for 5000 images of 512x512 in {rep['seconds']:.0f} s")
    assert peak_kb < 1024 * 1024, f"peak RSS {peak_kb / 1024:.0f} MiB"
    # flat, not merely small: a tenth of the images needs about the same
    small = tmp_path / "small"
    _replicate(seed_dir, small, 500)
    _, small_kb = _ingest_peak_rss(small, tmp_path / "small.h5")
    assert peak_kb < small_kb + 64 * 1024, f"{small_kb / 1024:.0f} MiB for 500 images, {peak_kb / 1024:.0f} MiB for 5000"


def _ingest_peak_rss(src: Path, out: Path) -> tuple[dict, int]:
    """Run one ingest in a fresh wrapper process and return its report and peak RSS in KiB."""
    import json

    wrapper = ("import json, resource, subprocess, sys\n"
               "r = subprocess.run(sys.argv[1:], capture_output=True, text=True)\n"
               "print(json.dumps({'rc': r.returncode, 'out': r.stdout, 'err': r.stderr,\n"
               "                  'rss': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))\n")
    r = subprocess.run([sys.executable, "-c", wrapper, *_cmd(src, out)], cwd=REPO, capture_output=True, text=True, check=True)
    res = json.loads(r.stdout)
    assert res["rc"] == 0, res["err"]
    return json.loads(res["out"]), int(res["rss"])
