"""Release parity: the GKNet release's own network code against gknet, through ``import-official``.

    .venv/bin/python benchmarks/bench_release_parity.py --release-src DIR [--archs ...] [--datasets ajd cornell]
        [--size 256] [--hourglass-size 128] [--dcn-stand-in grid_sample|gknet] [--release-commit SHA]
        [--seed 0] [--json]

Exit status 0 when every difference is within ``--goal`` (relative to the largest output), 1 if not.

``DIR`` is a checkout of ivalab/GraspKpNet that the user provides (the benchmark never copies it
into this tree; it reads ``DIR/gknet/models/networks/*.py`` and nothing else). For each
architecture and dataset:

1. the release's network is built by the release's own builder (``get_pose_net`` /
   ``get_large_hourglass_nl_net`` of ``alexnet_nl``, ``msra_resnet_nl``, ``vggnet_nl``,
   ``pose_dla_dcn_nonlocal``, ``large_hourglass_nl``), with the heads of the release's
   ``opts.py`` (``lm``, ``rm``: C channels; ``lm_reg``, ``rm_reg``, ``ct_reg``: 2; ``lm_tag``,
   ``rm_tag``, ``ct``: 1) and its ``head_conv`` (256 for DLA, else 64);
2. every parameter and buffer is set to seeded random values (weights N(0, 1 / fan-in); BN affine
   parameters and biases away from identity and zero; DCN offset branches non-zero so that the
   taps move by about a pixel; BN statistics measured on random inputs, then perturbed, so that
   every layer stays alive), so nothing passes by being zero, constant or identity; an output
   map that is constant over the image stops the benchmark;
3. its state dict is written as a release checkpoint (``{'epoch', 'state_dict'}``, keys prefixed
   ``module.``, as the released ``.pth`` files) and imported with gknet's import-official path
   (:func:`gknet.models.release_import.import_release_checkpoint`, what ``gknet import-official``
   calls), then loaded with :func:`gknet.predict.load_model`;
4. both run the same random input in eval mode; every output map is compared, the release's ``lm``
   / ``rm`` channels taken in the order the import maps them to our classes (the hourglasses: the
   release's last stack, which is what both decode). As a control, the difference of ``lm`` /
   ``rm`` without that permutation is reported too (it must be large: the check has teeth).

What cannot be the release's code here, and what stands in for it (printed with the results):

* the compiled DCNv2 extension (``from dcn_v2 import DCN``; lbin/DCNv2 builds only against the
  old torch / CUDA it was written for, not against torch 2.13 CPU). A module named ``dcn_v2`` is
  put in ``sys.modules`` of this process only, whose ``DCN`` has the extension's parameters
  (``weight``, ``bias``, ``conv_offset_mask``) and forward (offsets ``cat(o1, o2)``, mask
  ``sigmoid``), computed by ``bench_dcn.grid_sample_dcn`` (bilinear sampling of every tap with
  ``grid_sample``, written independently of gknet's DCN). So the ``dla34`` rows compare the release's
  DLA code + that stand-in against gknet's DLA + gknet's DCN; the other six architectures contain no
  DCN (alexnet_nl and vggnet_nl import it but build none). ``--dcn-stand-in gknet`` computes the
  stand-in layer with gknet's ``deform_conv2d`` instead, so that the dla34 rows compare the DLA
  code alone;
* ImageNet weights (the release's builders download them): ``torch.utils.model_zoo.load_url`` is
  replaced, in this process, by a function returning no weights (for DLA only the 1000-way ``fc``
  bias, so that its classifier is built as the release builds it); step 2 then overwrites every
  tensor anyway. The release's prints are silenced.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import math
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path
from typing import Any

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench_dcn import grid_sample_dcn  # noqa: E402
from benchtime import load_average  # noqa: E402

from gkdata.sysinfo import cpu_name  # noqa: E402

PACKAGE = "_gknet_release_networks"  # the release's networks folder, imported under this name
# our arch -> (release module, builder, num_layers argument, head_conv)
RELEASE_BUILDERS = {
    "alexnet": ("alexnet_nl", "get_pose_net", 0, 64),
    "resnet18": ("msra_resnet_nl", "get_pose_net", 18, 64),
    "resnet50": ("msra_resnet_nl", "get_pose_net", 50, 64),
    "vgg16": ("vggnet_nl", "get_pose_net", 16, 64),
    "dla34": ("pose_dla_dcn_nonlocal", "get_pose_net", 34, 256),
    "hg52": ("large_hourglass_nl", "get_large_hourglass_nl_net", 1, 64),
    "hg104": ("large_hourglass_nl", "get_large_hourglass_nl_net", 2, 64),
}
NUM_CLASSES = {"ajd": 36, "cornell": 18}


class StandInDCN(nn.Module):
    """lbin/DCNv2's ``DCN`` (3 x 3, stride 1, padding 1, one deformable group, the release's only
    use) with its parameter names, computed by ``bench_dcn.grid_sample_dcn``."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: Any = (3, 3),
        stride: int = 1,
        padding: int = 1,
        dilation: int = 1,
        deformable_groups: int = 1,
    ) -> None:
        super().__init__()
        if tuple(kernel_size) != (3, 3) or (stride, padding, dilation, deformable_groups) != (1, 1, 1, 1):
            raise ValueError(
                "the stand-in DCN covers the release's setting only (3 x 3, stride 1, padding 1)"
            )
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, 3, 3))
        self.bias = nn.Parameter(torch.zeros(out_channels))
        nn.init.uniform_(self.weight, -1 / math.sqrt(9 * in_channels), 1 / math.sqrt(9 * in_channels))
        self.conv_offset_mask = nn.Conv2d(in_channels, 27, 3, stride=1, padding=1, bias=True)
        nn.init.zeros_(self.conv_offset_mask.weight)
        nn.init.zeros_(self.conv_offset_mask.bias)

    #: the function computing the deformable convolution: ``grid_sample_dcn`` (default) or, with
    #: ``--dcn-stand-in gknet``, gknet's own (to separate the DLA code from the DCN's numerics)
    evaluate = staticmethod(grid_sample_dcn)
    evaluate_name = "grid_sample"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        o1, o2, m = torch.chunk(self.conv_offset_mask(x), 3, dim=1)
        return self.evaluate(x, torch.cat((o1, o2), dim=1), torch.sigmoid(m), self.weight, self.bias)


def load_release_networks(src: Path) -> str:
    """Make ``DIR/gknet/models/networks`` importable as :data:`PACKAGE` (its relative imports
    work), with the stand-in ``dcn_v2``; returns the package name."""
    folder = src / "gknet" / "models" / "networks"
    if not (folder / "pose_dla_dcn_nonlocal.py").is_file():
        raise SystemExit(
            f"--release-src {src}: no gknet/models/networks/pose_dla_dcn_nonlocal.py there "
            "(give the root of an ivalab/GraspKpNet checkout)"
        )
    dcn_v2 = types.ModuleType("dcn_v2")
    dcn_v2.DCN = StandInDCN  # type: ignore[attr-defined]
    dcn_v2.__doc__ = "stand-in for lbin/DCNv2 (benchmarks/bench_release_parity.py): grid_sample DCN"
    sys.modules["dcn_v2"] = dcn_v2
    pkg = types.ModuleType(PACKAGE)
    pkg.__path__ = [str(folder)]  # type: ignore[attr-defined]
    sys.modules[PACKAGE] = pkg
    return PACKAGE


@contextlib.contextmanager
def no_downloads():
    """``torch.utils.model_zoo.load_url`` returns no weights (the 1000-way ``fc.bias`` only, which
    DLA's ``load_pretrained_model`` reads the class count from), and prints are silenced."""
    import torch.utils.model_zoo as model_zoo

    saved = model_zoo.load_url
    model_zoo.load_url = lambda *a, **k: {"fc.bias": torch.zeros(1000)}
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        model_zoo.load_url = saved


def release_heads(num_classes: int) -> dict[str, int]:
    """The release's ``opts.py`` heads for the ``dbmctdet`` tasks."""
    return {
        "lm": num_classes,
        "lm_reg": 2,
        "lm_tag": 1,
        "rm": num_classes,
        "rm_reg": 2,
        "rm_tag": 1,
        "ct": 1,
        "ct_reg": 2,
    }


def build_release(arch: str, num_classes: int) -> nn.Module:
    module, builder, layers, head_conv = RELEASE_BUILDERS[arch]
    mod = importlib.import_module(f"{PACKAGE}.{module}")
    with no_downloads():
        return getattr(mod, builder)(layers, release_heads(num_classes), head_conv)


def randomise(model: nn.Module, seed: int, size: int) -> None:
    """Seeded random values in every float parameter and buffer, chosen so that every layer stays
    alive (no ReLU network that outputs its biases alone): weights N(0, 1 / fan-in); then the
    batch-norm statistics measured on two random inputs (train-mode forwards, cumulative average),
    and perturbed; BN affine parameters and biases away from identity and zero; DCN offset branches
    giving offsets of about a pixel."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if not t.is_floating_point() or name.endswith(("running_mean", "running_var")):
                continue
            if t.dim() == 1:  # biases, BN weights
                base = 1.0 if name.endswith("weight") else 0.0
                t.copy_(base + torch.randn(t.shape, generator=g) * 0.1)
            else:
                std = (0.5 if "conv_offset_mask" in name else 1.0) / math.sqrt(max(1, t[0].numel()))
                t.copy_(torch.randn(t.shape, generator=g) * std)
        bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        for m in bns:
            m.reset_running_stats()
            m.momentum = None  # cumulative average over the calibration forwards
        model.train()
        for _ in range(2):
            model(torch.randn(2, 3, size, size, generator=g))
        model.eval()
        for m in bns:
            m.running_mean.mul_(1 + 0.1 * torch.randn(m.running_mean.shape, generator=g))
            m.running_var.mul_(1 + 0.1 * torch.rand(m.running_var.shape, generator=g))
            m.momentum = 0.1


def compare(arch: str, dataset: str, size: int, seed: int, tmp: Path) -> dict[str, Any]:
    from gknet.models.release_import import import_release_checkpoint, release_channel
    from gknet.predict import load_model

    n = NUM_CLASSES[dataset]
    torch.manual_seed(seed)
    release = build_release(arch, n)
    randomise(release, seed, size)
    pth = tmp / f"model_{arch}_{dataset}.pth"
    torch.save({"epoch": 1, "state_dict": {"module." + k: v for k, v in release.state_dict().items()}}, pth)
    out = tmp / f"{arch}_{dataset}.pt"
    report = import_release_checkpoint(pth, arch=arch, dataset=dataset, out=out)
    ours, _ = load_model(out)
    x = torch.randn(1, 3, size, size, generator=torch.Generator().manual_seed(seed + 1))
    with torch.inference_mode():
        t0 = time.perf_counter()
        want = release(x)[-1]  # the release returns one dict per stack
        t_release = time.perf_counter() - t0
        t0 = time.perf_counter()
        got = ours(x)
        t_ours = time.perf_counter() - t0
    if isinstance(got, list):
        got = got[-1]
    perm = torch.tensor([release_channel(dataset, c) for c in range(n)])
    if set(got) != set(want):
        raise SystemExit(f"{arch} {dataset}: heads differ: ours {sorted(got)}, release {sorted(want)}")
    heads = {}
    for k in want:
        ref = want[k].index_select(1, perm) if k in ("lm", "rm") else want[k]
        if ref.shape != got[k].shape:
            raise SystemExit(
                f"{arch} {dataset} {k}: shapes differ: ours {tuple(got[k].shape)}, release {tuple(ref.shape)}"
            )
        heads[k] = {
            "max_abs_diff": (got[k] - ref).abs().max().item(),
            "max_abs": ref.abs().max().item(),
            "spatial_std": ref.std(dim=(2, 3)).min().item(),  # a constant map would compare trivially
        }
        if not heads[k]["spatial_std"] > 1e-6 * max(heads[k]["max_abs"], 1e-30):
            raise SystemExit(
                f"{arch} {dataset} {k}: the release's output map is constant; the comparison would be empty"
            )
    unpermuted = max((got[k] - want[k]).abs().max().item() for k in ("lm", "rm"))
    largest = max(h["max_abs"] for h in heads.values())
    worst = max(h["max_abs_diff"] for h in heads.values())
    pth.unlink()
    out.unlink()
    return {
        "arch": arch,
        "dataset": dataset,
        "classes": n,
        "input": size,
        "tensors_imported": report["tensors"],
        "dropped": sorted(report["dropped"]),
        "permuted": report["permuted"],
        "heads": heads,
        "max_abs_diff": worst,
        "largest_output": largest,
        "relative": worst / largest if largest else float("nan"),
        "relative_without_permutation": unpermuted / largest if largest else float("nan"),
        "forward_s": {"release": t_release, "ours": t_ours},
        "dcn": f"release DLA code + {StandInDCN.evaluate_name} stand-in DCN"
        if arch == "dla34"
        else "none in this network",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--release-src", required=True, type=Path, help="root of an ivalab/GraspKpNet checkout")
    ap.add_argument("--archs", nargs="+", default=list(RELEASE_BUILDERS), choices=list(RELEASE_BUILDERS))
    ap.add_argument("--datasets", nargs="+", default=["ajd", "cornell"], choices=list(NUM_CLASSES))
    ap.add_argument("--size", type=int, default=256, help="input side (default 256)")
    ap.add_argument(
        "--hourglass-size", type=int, default=128, help="input side for hg52 / hg104 (default 128)"
    )
    ap.add_argument(
        "--release-commit",
        default=None,
        help="the checkout's commit, recorded (default: git rev-parse in DIR)",
    )
    ap.add_argument(
        "--dcn-stand-in",
        choices=("grid_sample", "gknet"),
        default="grid_sample",
        help="what computes the release's DCN: the benchmark's grid_sample DCN (default) or gknet's own "
        "(then the dla34 rows compare the DLA code alone)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--goal", type=float, default=1e-4, help="largest difference allowed, relative (default 1e-4)"
    )
    ap.add_argument("--json", action="store_true", help="print one JSON document instead of Markdown")
    args = ap.parse_args()
    src = args.release_src.resolve()
    load_release_networks(src)
    if args.dcn_stand_in == "gknet":
        from gknet.models.dcn import deform_conv2d

        StandInDCN.evaluate = staticmethod(lambda x, o, m, w, b: deform_conv2d(x, o, m, w, b, padding=1))
        StandInDCN.evaluate_name = "gknet"
    load_before = load_average()
    rows = []
    with tempfile.TemporaryDirectory(prefix="release_parity_") as d:
        for arch in args.archs:
            size = args.hourglass_size if arch.startswith("hg") else args.size
            for dataset in args.datasets:
                rows.append(compare(arch, dataset, size, args.seed, Path(d)))
                r = rows[-1]
                print(  # progress, one line a row (the table comes at the end)
                    f"{arch} {dataset} {size} px: largest abs difference {r['max_abs_diff']:.1e}, relative "
                    f"{r['relative']:.1e}, without the permutation {r['relative_without_permutation']:.2f}",
                    file=sys.stderr,
                    flush=True,
                )

    commit = args.release_commit
    try:
        commit = (
            commit
            or subprocess.run(
                ["git", "-C", str(src), "rev-parse", "HEAD"],
                capture_output=True,
                text=True,
                timeout=30,
                check=True,
            ).stdout.strip()
        )
    except (OSError, subprocess.SubprocessError):
        commit = None  # not a git work tree (an archive): give --release-commit
    env = {
        "cpu": cpu_name(),
        "torch": torch.__version__,
        "release_src": str(src),
        "release_commit": commit,
        "load_average": [round(load_before, 2), round(load_average(), 2)],
        "dcn_v2": (
            "stand-in: grid_sample DCN (bench_dcn.grid_sample_dcn), this process only"
            if args.dcn_stand_in == "grid_sample"
            else "stand-in: gknet.models.dcn.deform_conv2d in the extension's DCN layer, this process only"
        ),
        "imagenet_weights": "none (model_zoo.load_url replaced in this process; every tensor randomised)",
    }
    ok = all(r["relative"] <= args.goal for r in rows)
    if args.json:
        print(json.dumps({"env": env, "goal": args.goal, "within_goal": ok, "rows": rows}, indent=1))
        sys.exit(0 if ok else 1)
    print(
        f"{env['cpu']}, torch {env['torch']}; release code from {src} (commit {commit or 'not recorded'}); "
        f"1-minute load average {env['load_average'][0]} before, {env['load_average'][1]} after"
    )
    print(f"dcn_v2: {env['dcn_v2']}; ImageNet weights: {env['imagenet_weights']}\n")
    print(
        "| arch | dataset | input | tensors imported | dropped | largest abs difference | largest output | "
        "relative | worst head | control: relative without the channel permutation | DCN in the release network |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        worst = max(r["heads"], key=lambda k: r["heads"][k]["max_abs_diff"])
        print(
            f"| {r['arch']} | {r['dataset']} | {r['input']} | {r['tensors_imported']} | {len(r['dropped'])} | "
            f"{r['max_abs_diff']:.1e} | {r['largest_output']:.3g} | {r['relative']:.1e} | {worst} | "
            f"{r['relative_without_permutation']:.2f} | {r['dcn']} |"
        )
    print(f"\nAll within the {args.goal:g} goal (relative): {ok}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
