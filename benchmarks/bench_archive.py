"""Ingest from a folder, a zip, a tar and a tar.gz of the same Jacquard files, and what random
access into a tar.gz costs with ``tarfile``'s own seeking against gkdata's checkpoint index
(``gkdata.readers.archive``).

Data: the real Jacquard samples of ``../shared/data`` (or ``$GKDATA_SAMPLES``), hard-linked
``--copies`` times under new object ids (the files themselves unchanged), then archived with the
standard tools' formats (``zipfile`` deflate, ``tarfile`` plain and gzip level 9). Each round
ingests every source once (1 worker, default settings), in turn; the table gives the median of the
rounds and the ratio to the folder. "reads" times reading every file of every sample in the
reader's order (sorted keys; RGB, mask, depths, grasps per sample) without decoding: gkdata's
``SourceTree`` against ``tarfile.open(...).extractfile`` on the same tar.gz.

    .venv/bin/python benchmarks/bench_archive.py [--copies 1] [--rounds 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tarfile
import tempfile
import time
import zipfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gkdata.ingest import IngestOptions, ingest  # noqa: E402
from gkdata.readers import archive  # noqa: E402
from gkdata.readers.common import SourceTree  # noqa: E402
from gkdata.readers.jacquard import JacquardReader  # noqa: E402


def _samples() -> Path:
    env = os.environ.get("GKDATA_SAMPLES")
    root = Path(env) if env else Path(__file__).resolve().parent.parent.parent / "shared" / "data"
    if not (root / "jacquard").is_dir():
        sys.exit(f"no real samples at {root}: set GKDATA_SAMPLES")
    return root / "jacquard"


def _build(work: Path, copies: int) -> dict[str, Path]:
    src = _samples()
    folder = work / "jacquard"
    for c in range(copies):
        for obj in sorted(p for p in src.iterdir() if p.is_dir()):
            new = obj.name if c == 0 else f"{obj.name[:-4]}{c:04x}"
            (folder / new).mkdir(parents=True, exist_ok=True)
            for f in sorted(obj.iterdir()):
                os.link(f, folder / new / f.name.replace(obj.name, new))
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    out = {"folder": folder}
    with zipfile.ZipFile(work / "j.zip", "w", zipfile.ZIP_DEFLATED) as z:
        for f in files:
            z.write(f, f.relative_to(work).as_posix())
    out["zip"] = work / "j.zip"
    for name, mode in (("tar", "w"), ("tar.gz", "w:gz")):
        with tarfile.open(
            work / f"j.{name}", mode, dereference=True
        ) as t:  # the copies are hard links: store files
            for f in files:
                t.add(f, f.relative_to(work).as_posix())
        out[name] = work / f"j.{name}"
    return out


def _reads_ours(path: Path) -> float:
    archive._CACHE.clear()  # a cold index: the listing pass is part of the cost
    t0 = time.perf_counter()
    r = JacquardReader(str(path))
    refs, _ = r.discover()
    tree = SourceTree(path)
    for ref in refs:
        for p in ref.files.values():
            tree.read_bytes(p)
    return time.perf_counter() - t0


def _reads_tarfile(path: Path) -> float:
    refs, _ = JacquardReader(str(path)).discover()
    t0 = time.perf_counter()
    with tarfile.open(path, "r:gz") as t:
        members = {m.name: m for m in t.getmembers()}
        for ref in refs:
            for p in ref.files.values():
                with t.extractfile(members[p.split("!", 1)[1]]) as f:
                    f.read()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--copies", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        srcs = _build(work, a.copies)
        times: dict[str, list[float]] = {k: [] for k in srcs}
        reads: dict[str, list[float]] = {"ours": [], "tarfile": []}
        n = 0
        for _ in range(a.rounds):
            for name, src in srcs.items():
                archive._CACHE.clear()
                os.sync()
                t0 = time.perf_counter()
                rep = ingest(IngestOptions("jacquard", str(src), str(work / "out.h5"), overwrite=True))
                times[name].append(time.perf_counter() - t0)
                n = rep["samples"]
            reads["ours"].append(_reads_ours(srcs["tar.gz"]))
            reads["tarfile"].append(_reads_tarfile(srcs["tar.gz"]))
        sizes = {
            k: (
                sum(f.stat().st_size for f in v.rglob("*") if f.is_file()) if v.is_dir() else v.stat().st_size
            )
            for k, v in srcs.items()
        }
    med = {k: statistics.median(v) for k, v in times.items()}
    res = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "samples": n,
        "rounds": a.rounds,
        "ingest_s": med,
        "ratio_to_folder": {k: med[k] / med["folder"] for k in med},
        "bytes": sizes,
        "reads_tar_gz_s": {k: statistics.median(v) for k, v in reads.items()},
    }
    if a.json:
        print(json.dumps(res, indent=1))
        return
    print(f"{n} samples, median of {a.rounds} rounds")
    for k in med:
        print(
            f"  ingest from {k:7s} {med[k]:6.2f} s  x{med[k] / med['folder']:.2f}  ({sizes[k] / 2**20:.1f} MiB)"
        )
    r = res["reads_tar_gz_s"]
    print(
        f"  read every file of the tar.gz in the reader's order: gkdata {r['ours']:.2f} s, tarfile {r['tarfile']:.2f} s"
    )


if __name__ == "__main__":
    main()
