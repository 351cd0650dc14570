"""The exported model (``gknet export``: network + decoder in one file) against the in-package model
(``gknet.models`` network + ``gknet.decode.decode``), CPU, batch 1.

    .venv/bin/python benchmarks/bench_deploy.py [--repeats 20] [--warmup 3] [--configs demo,dla34-512] [--json]

Per configuration (``demo``: dla34-tiny at 128 px, the demo's network; ``dla34-512``: the release's
DLA-34 with deformable convolutions at 512 px, AJD's 36 classes; random weights: the time does not
depend on them beyond the decoder's pair count, which is the same for both paths), a checkpoint
is written and exported in both formats (``torchscript``, ``export``) through
:func:`gknet.deploy.export_model` (its own check against the in-package model included); then on
the same random normalised inputs the median wall time of ``(grasps, scores)`` at batch 1 under
``torch.no_grad()``: the in-package model, the TorchScript file (``torch.jit.load``) and the
torch.export file (``torch.export.load(...).module()``), interleaved run by run so that load
changes on a shared machine hit all three alike. Also: export time, file size, load time.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gkdata.sysinfo import cpu_name  # noqa: E402
from gknet.checkpoint import save_checkpoint  # noqa: E402
from gknet.deploy import DeployedGKNet, export_model, load_deployed  # noqa: E402
from gknet.models import build_model  # noqa: E402
from gknet.predict import decode_params, load_model  # noqa: E402

CONFIGS = {"demo": ("dla34-tiny", 128), "dla34-512": ("dla34", 512)}


def _checkpoint(path: Path, arch: str, size: int) -> None:
    torch.manual_seed(0)
    model = build_model(arch, 36)
    save_checkpoint(
        path,
        {
            "model": model.state_dict(),
            "arch": {"arch": arch, "num_classes": 36},
            "normalization": {"mean": [0.5, 0.5, 0.5], "std": [0.25, 0.25, 0.25]},
            "input_size": size,
            "num_classes": 36,
            "height": 20.0,
            "preset": "ajd",
        },
    )


def bench(
    name: str, repeats: int, warmup: int, folder: Path, formats: tuple[str, ...] = ("torchscript", "export")
) -> dict:
    arch, size = CONFIGS[name]
    ck_path = folder / f"{name}.pt"
    _checkpoint(ck_path, arch, size)
    model, ck = load_model(ck_path)
    ours = DeployedGKNet(model, decode_params(ck, True), ck["height"]).eval()
    row: dict = {"config": name, "arch": arch, "input_size": size, "formats": {}}
    runners = {"in-package": ours}
    for method, suffix in (("torchscript", ".ts"), ("export", ".pt2")):
        if method not in formats:
            continue
        out = folder / f"{name}{suffix}"
        rep = export_model(ck_path, out, method=method)
        t0 = time.perf_counter()
        mod, _ = load_deployed(out)
        load_s = time.perf_counter() - t0
        runners[method] = mod
        row["formats"][method] = {
            "export_s": rep["seconds"],
            "load_s": round(load_s, 3),
            "mb": round(rep["bytes"] / 2**20, 2),
            "max_abs_diff": rep["max_abs_diff"],
        }
    gen = torch.Generator().manual_seed(3)
    xs = [torch.randn(1, 3, size, size, generator=gen) for _ in range(4)]
    times: dict[str, list[float]] = {k: [] for k in runners}
    with torch.no_grad():
        for i in range(warmup + repeats):
            x = xs[i % len(xs)]
            for k, m in runners.items():
                t0 = time.perf_counter()
                m(x)
                if i >= warmup:
                    times[k].append(time.perf_counter() - t0)
    row["ms"] = {k: round(1e3 * statistics.median(v), 2) for k, v in times.items()}
    row["ratio_vs_in_package"] = {k: round(row["ms"][k] / row["ms"]["in-package"], 3) for k in runners}
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--formats", default="torchscript,export", help="the exported formats to time")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    machine = f"{cpu_name()}, {torch.get_num_threads()} threads, torch {torch.__version__}"
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        rows = [
            bench(c, a.repeats, a.warmup, Path(tmp), tuple(a.formats.split(",")))
            for c in a.configs.split(",")
        ]
    result = {
        "machine": machine,
        "load_before": round(load0, 2),
        "load_after": round(os.getloadavg()[0], 2),
        "rows": rows,
    }
    if a.json:
        print(json.dumps(result, indent=1))
        return
    print(f"machine: {machine}; load average {load0:.1f} before, {result['load_after']:.1f} after")
    print(
        "| config | input | in-package ms | TorchScript ms (x) | torch.export ms (x) | export s (ts / pt2) | load s (ts / pt2) | MB |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        f, ms, q = r["formats"], r["ms"], r["ratio_vs_in_package"]
        cell = {k: f"{ms[k]} ({q[k]})" if k in ms else "-" for k in ("torchscript", "export")}
        info = {
            k: f[k] if k in f else {"export_s": "-", "load_s": "-", "mb": "-"}
            for k in ("torchscript", "export")
        }
        print(
            f"| {r['config']} ({r['arch']}) | {r['input_size']} | {ms['in-package']} | {cell['torchscript']} "
            f"| {cell['export']} | {info['torchscript']['export_s']} / {info['export']['export_s']} "
            f"| {info['torchscript']['load_s']} / {info['export']['load_s']} | {info['torchscript']['mb']} |"
        )


if __name__ == "__main__":
    main()
