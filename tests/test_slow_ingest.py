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
    return [
        sys.executable,
        "-m",
        "gkcli.gkdata_cli",
        "ingest",
        "jacquard",
        str(src),
        "-o",
        str(out),
        "--json",
        *extra,
    ]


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
    n_shards = 15  # 30 images in shards of 2
    # kill at several moments across the run, chosen by the progress seen on disk (not by a clock,
    # which on a loaded 2-core CI machine lands before start-up or after the end): after the first
    # shard, in the middle, near the end of reading, and once every shard is written (assembly)
    interrupted = 0
    for target in (1, 5, 10, 14, n_shards):
        out = tmp_path / f"k{target}.h5"
        for workers in ("1", "2"):
            if out.exists():
                out.unlink()
            work = Path(str(out) + ".partial")
            p = subprocess.Popen(
                _cmd(src, out, "--shard-size", "2", "--workers", workers),
                cwd=REPO,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
            )
            deadline = time.monotonic() + 300
            while p.poll() is None and time.monotonic() < deadline:
                if work.is_dir() and len(list(work.glob("shard-*.shard"))) >= target:
                    break
                time.sleep(0.002)
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)  # the driver and its worker processes
            p.wait()
            interrupted += work.exists()
            # never a half-written store at the output path
            if out.exists():
                assert validate_store(out) == []
            r = subprocess.run(
                _cmd(src, out, "--shard-size", "2", "--resume"), cwd=REPO, capture_output=True, text=True
            )
            assert r.returncode == 0, r.stderr
            assert validate_store(out) == []
            assert _store_content(out) == want
            assert sorted(q.name for q in tmp_path.glob(out.name + "*")) == [
                out.name
            ]  # no .partial, .tmp or .tmp-PID
    # the kills while reading (targets 1-14) cannot miss; the one at assembly may find the run done
    assert interrupted >= 8, f"only {interrupted} of 10 kills landed mid-ingest"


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
    assert peak_kb < small_kb + 64 * 1024, (
        f"{small_kb / 1024:.0f} MiB for 500 images, {peak_kb / 1024:.0f} MiB for 5000"
    )


def _tree_rss_kb(root: int) -> int:
    """Resident memory of a process and all its descendants, KiB (Linux /proc)."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            parents[int(stat.parent.name)] = int(fields[1])
        except (OSError, ValueError, IndexError):
            continue
    tree, frontier = {root}, [root]
    while frontier:
        kids = [c for c, pp in parents.items() if pp in frontier and c not in tree]
        tree.update(kids)
        frontier = kids
    total = 0
    for pid in tree:
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            pass
    return total


def _ingest_peak_rss(src: Path, out: Path) -> tuple[dict, int]:
    """Run one ingest and return its report and the peak RSS of its whole process tree (the
    driver and the store assembler process together), KiB, sampled every 20 ms."""
    import json

    proc = subprocess.Popen(
        _cmd(src, out), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    peak = 0
    while proc.poll() is None:
        peak = max(peak, _tree_rss_kb(proc.pid))
        time.sleep(0.02)
    stdout, stderr = proc.communicate()
    assert proc.returncode == 0, stderr
    return json.loads(stdout), peak
