"""The oracle ceiling of the five grasp keypoint representations (paper Table eodgr), with the
reasons each loses grasps (:mod:`gknet.representations.ceiling`): ground truth at stride 4 ->
oracle maps -> the representation's decoder -> CONVENTIONS' rectangle metric.

Sets: the real samples (10 Jacquard images as an AJD at the AJD preset, 512 px, 36 classes; 15
Cornell frames at the Cornell preset, 256 px, 18 classes; ingested as tests/conftest.py does) and
``--synthetic`` synthetic Jacquard scenes of 128 px (``gkdata synth``'s scenes, the demo's size) at
the demo's input (128 px, 36 classes, AJD thresholds), and the first ``--synthetic-512`` of them at
the AJD preset (512 px). Each row is also written to stderr as JSON as soon as it is measured. TlBlBr is also
measured grouped by geometry alone (``tlblbr/geom``: embeddings 0): its grouping ambiguity.

    .venv/bin/python benchmarks/bench_representations.py [--synthetic 1000] [--samples DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import gkdata  # noqa: E402
from gkdata.ingest import IngestOptions, ingest  # noqa: E402
from gknet.representations.ceiling import (  # noqa: E402
    FATES,
    ceiling_table,
    representation_ceiling,
    samples_from_store,
    synthetic_samples,
)

NAMES = ("tlblbr", "tlbr", "tlbrori", "lere", "lmrm")


def rows_for(label: str, samples: list, **kw: object) -> list[dict]:
    rows = ceiling_table(samples, NAMES, **kw)
    try:
        geo = representation_ceiling(samples, "tlblbr", group="geometry", **kw)
        geo["representation"] = "tlblbr/geom"
        rows.insert(1, geo)
    except ValueError:
        pass
    for r in rows:
        r["set"] = label
        print(json.dumps(r), file=sys.stderr, flush=True)  # progress, one row at a time
    return rows


def print_table(rows: list[dict]) -> None:
    lost = [f for f in FATES if f != "recovered" and any(r.get("fates", {}).get(f) for r in rows)]
    head = ["set", "repr", "grasps", "kept", "coverage", "round-trip", "top1"] + lost + ["false"]
    print(" | ".join(head))
    for r in rows:
        if "na" in r:
            print(" | ".join([r["set"], r["representation"], "N/A (needs masks)"]))
            continue
        f = r["fates"]
        cells = (
            [
                r["set"],
                r["representation"],
                str(r["annotated"]),
                str(r["kept"]),
                f"{100 * r['coverage']:.2f}",
                f"{100 * r['round_trip']:.2f}",
                f"{100 * r['top1']:.1f}",
            ]
            + [str(f[k]) for k in lost]
            + [str(r["false_groups"])]
        )
        print(" | ".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--synthetic", type=int, default=1000, help="synthetic images (0: none)")
    ap.add_argument(
        "--synthetic-512",
        type=int,
        default=200,
        help="of those, how many also at the AJD preset's 512 px input",
    )
    ap.add_argument("--samples", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    ap.add_argument("--json", action="store_true", help="print the rows as JSON instead of the table")
    a = ap.parse_args()
    rows: list[dict] = []
    root = Path(a.samples)
    if (root / "jacquard").is_dir() and (root / "cornell").is_dir():
        with tempfile.TemporaryDirectory() as d:
            for fmt, preset in (("jacquard", "ajd"), ("cornell", "cornell")):
                p = Path(d) / f"{fmt}.h5"
                ingest(IngestOptions(fmt, str(root / fmt), str(p)))
                samples = samples_from_store(gkdata.open_store(p))
                rows += rows_for(f"real {fmt} ({preset})", samples, preset=preset)
    else:
        print(f"real samples not found under {root}: skipped", file=sys.stderr)
    if a.synthetic:
        synth = synthetic_samples(a.synthetic, size=128)
        rows += rows_for(f"synth {len(synth)} @128", synth, preset="ajd", input_size=128)
        big = synth[: a.synthetic_512]
        if big:
            rows += rows_for(f"synth {len(big)} @512", big, preset="ajd", input_size=512)
    if a.json:
        print(json.dumps(rows, indent=1))
    else:
        print_table(rows)


if __name__ == "__main__":
    main()
