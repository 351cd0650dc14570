"""One training step of each architecture as ``gknet train`` runs it, samples per second, and the
estimated wall time of each full recipe on this machine (issue 18, point 6).

The step is the trainer's own (:meth:`gknet.training.run._Run.train_step`: forward, the paper's loss
as :func:`gknet.losses.gknet_loss` computes it, backward, Adam step), on the run state the trainer
builds (:func:`gknet.training.setup.build_run_model`, ``_Run``'s Adam and schedule), from the settings of
the recipes (``gknet/recipes/paper-cornell.json``, ``paper-ajd.json`` read through
:func:`gknet.training.recipes.compose_settings`: input size, classes, max grasps, augmentation, batch),
with only the store, the architecture and, for a quick run, the batch replaced. The batches are the
training feed's (:func:`gknet.training.setup.build_datasets` and ``make_loader``: augmentation, colour
augmentation, targets, ``collate``) on a tiny synthetic store (``gkdata.synth`` -> ``gkdata.ingest``;
for the AJD recipe also ``gkdata.curation.build_ajd`` at its 512 px), so every tensor has the shape
and the grasp count of a real run. One warm-up step, then ``--steps`` timed steps (median and
minimum); the feed's time per batch in the main process (``workers 0``) is measured as the batches
are made.

Baseline, in the same run: the loss computed as the paper writes it, image by image and grasp by
grasp (pull, push over every pair, offsets at every keypoint; the focal sums per image), against
gknet's batched loss, forward and backward, on the outputs of the last timed step. Why this one: it
is the only part of the step that is ours rather than torch's (the networks' layers are torch's
kernels either way), it costs milliseconds to measure, and it shows whether the loss matters in the
step. Both give the same total (checked: the largest relative difference is printed). The other
baselines the issue named cost a second full pass of every network (fp32 with torch's default
threads is what the trainer already runs on the CPU, so it is no baseline here; channels-last
doubles the time of the whole benchmark).

Full-recipe estimate = the recipe's epochs x ceil(training images / recipe batch) steps x the median
step time scaled to the recipe batch (a smaller ``--batch`` is scaled linearly: samples / s taken as
constant in the batch, which a CPU roughly gives and a GPU does not). Training images:
``--cornell-images`` (885, the paper's Cornell dataset) x (k - 1) / k of ``--folds`` 5 x (1 - the
validation share of ``gkdata.splits.kfold_keys``), i.e. one fold of ``gknet cv`` (a cross-validation
is ``--folds`` of them); ``--ajd-images`` (46,857, the paper's AJD, section "Jacquard Dataset") x the
train share of ``gkdata.splits.DEFAULT_FRACTIONS``. The estimate leaves out the validation passes and
the checkpoints; the column "with feed" adds the feed's time per batch in the same process.

    .venv/bin/python benchmarks/bench_train_step.py [--archs dla34,resnet18] [--sizes 256,512]
        [--steps 5] [--batch N] [--threads N] [--json]
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

#: the paper's image counts: Cornell ("Cornell Dataset": 885 RGB-D images of 244 objects) and the
#: AJD ("Jacquard Dataset": 46,857 images of 10,799 objects)
CORNELL_IMAGES = 885
AJD_IMAGES = 46_857


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# recipes and their data
# --------------------------------------------------------------------------------------------


def recipes_by_size() -> dict[int, str]:
    """Input size -> the recipe of that size (read from the shipped recipes)."""
    from gknet.training.recipes import RECIPES, load_recipe

    out: dict[int, str] = {}
    for name in RECIPES:
        out[int(load_recipe(name).settings["input_size"])] = name
    return out


def train_images(preset: str, cornell_images: int, ajd_images: int, folds: int) -> tuple[int, str]:
    """Training images of one full run of a recipe and how they are counted."""
    from gkdata.splits import DEFAULT_FRACTIONS, kfold_keys

    if preset == "cornell":
        val = float(inspect.signature(kfold_keys).parameters["val_fraction"].default)
        n = round(cornell_images * (folds - 1) / folds * (1 - val))
        return (
            n,
            f"{cornell_images} x {folds - 1}/{folds} (one fold of {folds}) x {1 - val:g} (less the val part)",
        )
    share = float(DEFAULT_FRACTIONS[0])
    return round(ajd_images * share), f"{ajd_images:,} x {share:g} (train share of gkdata.splits)"


def make_store(preset: str, root: Path, images: int) -> str:
    """A tiny synthetic store of the preset's dataset: Cornell frames, or an AJD built from
    synthetic Jacquard images at the AJD's 512 px."""
    from gkdata.ingest import IngestOptions, ingest
    from gkdata.synth import SynthOptions, synth_dataset

    if preset == "cornell":
        synth_dataset(SynthOptions("cornell", images, str(root / "c-src"), seed=3))
        ingest(IngestOptions("cornell", str(root / "c-src"), str(root / "cornell.h5")))
        return str(root / "cornell.h5")
    from gkdata.curation import CurationParams, build_ajd

    synth_dataset(SynthOptions("jacquard", images, str(root / "j-src"), seed=3, size=1024))
    ingest(IngestOptions("jacquard", str(root / "j-src"), str(root / "j.h5")))
    build_ajd(root / "j.h5", root / "ajd.h5", CurationParams(size=512, pending="include"))
    return str(root / "ajd.h5")


def recipe_config(recipe: str, store: str, out: str, arch: str, batch: int | None, device: str) -> Any:
    """The recipe's TrainConfig with only the store, the output, the arch, the device, the
    in-process feed and (when given) the batch replaced; resolved against the store."""
    from gknet.training.config import TrainConfig
    from gknet.training.recipes import compose_settings
    from gknet.training.setup import store_source_of

    settings = compose_settings(
        recipe=recipe,
        command_line={
            "store": store,
            "out": out,
            "arch": arch,
            "batch_size": batch,
            "device": device,
            "workers": 0,
            "train_split": "all",
            "val_split": "all",
        },
    )
    cfg = TrainConfig(**settings)
    cfg.check()
    return cfg.resolved(store_source_of(store))


def feed_batches(cfg: Any, n: int) -> tuple[Any, list[dict[str, Any]], list[float]]:
    """The run's datasets and ``n`` batches from its train loader (cycled over epochs), with the
    seconds each batch took to make."""
    from gknet.training.setup import DistContext, build_datasets, make_loader

    data = build_datasets(cfg, None)
    loader = make_loader(data.train, cfg, DistContext())
    batches: list[dict[str, Any]] = []
    secs: list[float] = []
    epoch = 0
    while len(batches) < n:
        loader.sampler.set_epoch(epoch)
        data.train.set_epoch(epoch)
        it = iter(loader)
        while len(batches) < n:
            t = time.perf_counter()
            try:
                b = next(it)
            except StopIteration:
                break
            secs.append(time.perf_counter() - t)
            if b["input"].shape[0] == cfg.batch_size:  # a short last batch is not the run's batch
                batches.append(b)
        epoch += 1
    return data, batches, secs


# --------------------------------------------------------------------------------------------
# the baseline: the loss as the paper writes it, image by image and grasp by grasp
# --------------------------------------------------------------------------------------------


def _focal_sums(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(sum of the positive and negative terms, number of positives) of one image's heatmap."""
    x = x.float()
    pos = y.eq(1)
    p = torch.sigmoid(x)
    pos_t = ((1 - p[pos]) ** 2 * torch.nn.functional.logsigmoid(x[pos])).sum()
    neg = ~pos
    neg_t = ((1 - y[neg]) ** 4 * p[neg] ** 2 * torch.nn.functional.logsigmoid(-x[neg])).sum()
    return pos_t + neg_t, pos.sum()


def loop_loss(outputs: Any, targets: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """The paper's training loss (weights 1, as :func:`gknet.losses.gknet_loss` with its defaults)
    written image by image and grasp by grasp: the baseline (a hourglass's stacks averaged)."""
    if not isinstance(outputs, Mapping):
        return sum(loop_loss(o, targets) for o in outputs) / len(outputs)  # type: ignore[return-value]
    mask = targets["mask"].bool()
    b = mask.shape[0]
    w = outputs["lm"].shape[-1]
    total = outputs["lm"].new_zeros(())
    for head in ("lm", "rm", "ct"):
        s, n = outputs[head].new_zeros(()), 0
        for i in range(b):
            si, ni = _focal_sums(outputs[head][i], targets[head][i])
            s, n = s + si, n + int(ni)
        total = total - s / max(1, n)
    pulls, pushes = [], []
    off = {"lm": outputs["lm"].new_zeros(()), "rm": outputs["lm"].new_zeros(())}
    n_kp = 0
    for i in range(b):
        ks = [k for k in range(mask.shape[1]) if bool(mask[i, k])]
        n_kp += len(ks)
        e = []
        for k in ks:
            li, ri = int(targets["lm_index"][i, k]), int(targets["rm_index"][i, k])
            el = outputs["lm_tag"][i, 0, li // w, li % w]
            er = outputs["rm_tag"][i, 0, ri // w, ri % w]
            mk = (el + er) / 2
            e.append((el, er, mk))
            for side, idx in (("lm", li), ("rm", ri)):
                pred = outputs[f"{side}_reg"][i, :, idx // w, idx % w]
                off[side] = off[side] + torch.nn.functional.smooth_l1_loss(
                    pred, targets[f"{side}_offset"][i, k], reduction="sum", beta=1.0
                )
        n = len(ks)
        if n >= 1:
            pulls.append(sum((el - mk) ** 2 + (er - mk) ** 2 for el, er, mk in e) / n)
        if n >= 2:
            s = outputs["lm"].new_zeros(())
            for a in range(n):
                for c in range(n):
                    if a != c:
                        s = s + torch.relu(1 - (e[a][2] - e[c][2]).abs())
            pushes.append(s / (n * (n - 1)))
    if pulls:
        total = total + sum(pulls) / len(pulls)
    if pushes:
        total = total + sum(pushes) / len(pushes)
    total = total + (off["lm"] + off["rm"]) / max(1, n_kp)
    if "ct_reg" in outputs:
        s = outputs["lm"].new_zeros(())
        for i in range(b):
            for k in range(mask.shape[1]):
                if bool(mask[i, k]):
                    ci = int(targets["ct_index"][i, k])
                    pred = outputs["ct_reg"][i, :, ci // w, ci % w]
                    s = s + torch.nn.functional.smooth_l1_loss(
                        pred, targets["ct_offset"][i, k], reduction="sum", beta=1.0
                    )
        total = total + s / max(1, n_kp)
    return total


def _leaves(outputs: Any) -> Any:
    if isinstance(outputs, Mapping):
        return {k: v.detach().clone().requires_grad_(True) for k, v in outputs.items()}
    return [_leaves(o) for o in outputs]


def time_loss(
    fn: Callable[[Any, Any], torch.Tensor], outputs: Any, targets: Any, repeats: int
) -> tuple[float, float]:
    """(median seconds of forward + backward of ``fn`` on fresh leaves of ``outputs``, the total)."""
    ts, value = [], float("nan")
    if repeats > 1:  # one untimed call first (allocator, first-call overheads)
        fn(_leaves(outputs), targets).backward()
    for _ in range(repeats):
        leaves = _leaves(outputs)
        t = time.perf_counter()
        total = fn(leaves, targets)
        total.backward()
        ts.append(time.perf_counter() - t)
        value = float(total.detach())
    return statistics.median(ts), value


# --------------------------------------------------------------------------------------------
# the step
# --------------------------------------------------------------------------------------------


def measure_step(
    cfg: Any,
    data: Any,
    batches: Sequence[dict[str, Any]],
    steps: int,
    device: torch.device,
    amp_dtype: torch.dtype | None = None,
    keep_outputs: bool = False,
) -> dict[str, Any]:
    """The trainer's step on ``batches`` (cycled): 1 warm-up, then ``steps`` timed. ``amp_dtype``
    (GPU benchmark): autocast in that dtype without a gradient scaler, in place of the trainer's
    own choice. Returns the times, the loss parts of the last step and, with ``keep_outputs``,
    that step's outputs and targets."""
    from gknet.losses import TARGET_KEYS
    from gknet.models import count_parameters
    from gknet.training.run import _Run
    from gknet.training.setup import DistContext, build_run_model

    model, _ = build_run_model(cfg, device, False, None)
    run = _Run(cfg, data, model, device, DistContext(), None, say=lambda m: None)
    if amp_dtype is not None:
        run.amp_dtype = None if amp_dtype == torch.float32 else amp_dtype
        run.scaler = None
    seen: dict[str, Any] = {}
    inner = run.loss_fn

    def capturing(outputs: Any, targets: Any) -> Any:
        if keep_outputs:
            seen["outputs"] = _leaves(outputs)
            seen["targets"] = targets
        return inner(outputs, targets)

    run.loss_fn = capturing
    model.train()

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    parts = run.train_step(batches[0])  # warm-up
    sync()
    ts = []
    for i in range(steps):
        b = batches[(i + 1) % len(batches)]
        sync()
        t = time.perf_counter()
        parts = run.train_step(b)
        sync()
        ts.append(time.perf_counter() - t)
    out = {
        "arch": cfg.arch,
        "parameters": count_parameters(model),
        "batch": cfg.batch_size,
        "steps": steps,
        "step_s_median": statistics.median(ts),
        "step_s_min": min(ts),
        "samples_per_s": cfg.batch_size / statistics.median(ts),
        "loss_total": parts["total"],
        "grasps_per_image": float(batches[0]["mask"].sum()) / batches[0]["mask"].shape[0],
    }
    if device.type == "cuda":
        out["peak_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    if keep_outputs:
        out["_outputs"] = seen["outputs"]
        out["_targets"] = {k: v for k, v in seen["targets"].items() if k in TARGET_KEYS}
    del run, model
    return out


def full_recipe_s(
    step_s: float, batch: int, recipe_batch: int, epochs: int, images: int
) -> tuple[int, float]:
    """(optimizer steps of the full run, its seconds at the measured samples / s)."""
    steps = epochs * math.ceil(images / recipe_batch)
    return steps, steps * step_s * recipe_batch / batch


def _hms(s: float) -> str:
    if s >= 48 * 3600:
        return f"{s / 86400:.1f} d"
    if s >= 3600:
        return f"{s / 3600:.1f} h"
    return f"{s / 60:.1f} min"


def print_markdown(res: dict[str, Any]) -> None:
    """The result (``--json``'s document) as Markdown."""
    print(
        f"machine: {res['machine']}; load average {res['load_start'][0]:.2f} at the start, {res['load_end'][0]:.2f} at the end\n"
    )

    for rec in res["recipes"]:
        scaled = (
            ""
            if rec["batch"] == rec["recipe_batch"]
            else f", scaled linearly to the recipe's batch {rec['recipe_batch']}"
        )
        print(
            f"{rec['recipe']}: input {rec['input']}, {rec['classes']} classes, batch {rec['batch']}, "
            f"{rec['epochs']} epochs over {rec['train_images']:,} images ({rec['train_images_from']}){scaled}; "
            f"{rec['rows'][0].get('grasps_per_image', 0) if rec['rows'] else 0:.1f} grasps per image; "
            f"feed {1e3 * rec['feed_s_per_batch']:.0f} ms per batch in the main process\n"
        )
        print(
            "| arch | parameters | step s median (min) | samples/s | loss fwd+bwd ms (share) | full recipe | with feed |"
        )
        print("|---|---:|---:|---:|---:|---:|---:|")
        for r in rec["rows"]:
            if "error" in r:
                print(f"| {r['arch']} | - | failed: {r['error']} | - | - | - | - |")
                continue
            print(
                f"| {r['arch']} | {r['parameters'] / 1e6:.1f}M | {r['step_s_median']:.2f} ({r['step_s_min']:.2f}) | "
                f"{r['samples_per_s']:.2f} | {1e3 * r['loss_s']:.1f} ({100 * r['loss_share']:.1f} %) | "
                f"{_hms(r['recipe_s'])} | {_hms(r['recipe_with_feed_s'])} |"
            )
        if "loop_loss_s" in rec:
            print(
                f"\nloss, forward + backward on {rec['loop_loss_arch']}'s outputs: gknet's batched "
                f"{1e3 * rec['ours_loss_s']:.1f} ms against the per-image, per-grasp loop {1e3 * rec['loop_loss_s']:.0f} ms "
                f"({rec['loop_loss_s'] / rec['ours_loss_s']:.0f}x; same total within {rec['loop_rel_diff']:.1e} relative)\n"
            )


def main() -> None:
    from gknet.models import ARCHS

    release = ",".join(a for a, spec in ARCHS.items() if spec.release)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--archs", default=release, help=f"architectures (default the release's: {release})")
    ap.add_argument(
        "--sizes",
        default=None,
        help="input sizes, each picking the recipe of that size (default every recipe's: 256 = paper-cornell, 512 = paper-ajd)",
    )
    ap.add_argument("--steps", type=int, default=5, help="timed steps after 1 warm-up step (default 5)")
    ap.add_argument(
        "--batch",
        type=int,
        default=None,
        help="batch size (default the recipe's, 8); smaller for a quick run: the estimate scales samples/s",
    )
    ap.add_argument(
        "--threads", type=int, default=None, help="torch threads (default: as torch starts, the machine's)"
    )
    ap.add_argument(
        "--images",
        type=int,
        default=None,
        help="images of the synthetic store (default 2 batches, at least 8)",
    )
    ap.add_argument("--loss-repeats", type=int, default=3, help="repeats of each loss timing (default 3)")
    ap.add_argument(
        "--cornell-images",
        type=int,
        default=CORNELL_IMAGES,
        help=f"Cornell images (default {CORNELL_IMAGES})",
    )
    ap.add_argument(
        "--ajd-images", type=int, default=AJD_IMAGES, help=f"AJD images (default {AJD_IMAGES:,}, the paper's)"
    )
    ap.add_argument("--folds", type=int, default=5, help="Cornell cross-validation folds (default 5)")
    ap.add_argument("--json", action="store_true", help="print the raw numbers as JSON instead of Markdown")
    ap.add_argument("--from-json", default=None, help="print the Markdown of a saved --json result and exit")
    args = ap.parse_args()
    if args.from_json:
        print_markdown(json.loads(Path(args.from_json).read_text()))
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    by_size = recipes_by_size()
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else sorted(by_size)
    for s in sizes:
        if s not in by_size:
            sys.exit(
                f"bench_train_step: no recipe has input size {s}; the recipes' sizes are {sorted(by_size)}"
            )
    archs = [a for a in args.archs.split(",") if a]
    for a in archs:
        if a not in ARCHS:
            sys.exit(f"bench_train_step: unknown arch {a!r}; known: {', '.join(ARCHS)}")
    from gknet.training.recipes import load_recipe

    device = torch.device("cpu")
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads (interop {torch.get_num_interop_threads()})"
    )
    say(f"machine: {machine}; load {os.getloadavg()[0]:.2f}")
    res: dict[str, Any] = {"machine": machine, "load_start": os.getloadavg(), "recipes": []}
    with tempfile.TemporaryDirectory() as tmp:
        for size in sizes:
            name = by_size[size]
            recipe = load_recipe(name)
            rs = recipe.settings
            batch = args.batch or int(rs["batch_size"])
            preset = str(rs["preset"])
            root = Path(tmp) / name
            root.mkdir()
            t = time.perf_counter()
            store = make_store(preset, root, args.images or max(8, 2 * batch))
            cfg0 = recipe_config(name, store, str(root / "run"), archs[0], args.batch, "cpu")
            n_batches = min(args.steps + 1, 4)
            data, batches, feed_s = feed_batches(cfg0, n_batches)
            say(f"{name}: store and {len(batches)} batches of {batch} in {time.perf_counter() - t:.1f} s")
            images, how = train_images(preset, args.cornell_images, args.ajd_images, args.folds)
            rec: dict[str, Any] = {
                "recipe": name,
                "input": size,
                "classes": cfg0.num_classes,
                "recipe_batch": int(rs["batch_size"]),
                "batch": batch,
                "epochs": cfg0.epochs,
                "train_images": images,
                "train_images_from": how,
                "feed_s_per_batch": statistics.median(feed_s),
                "rows": [],
            }
            for i, arch in enumerate(archs):
                cfg = recipe_config(name, store, str(root / "run"), arch, args.batch, "cpu")
                t = time.perf_counter()
                try:
                    row = measure_step(cfg, data, batches, args.steps, device, keep_outputs=True)
                except RuntimeError as exc:  # the allocator's refusal (out of memory) and the like
                    say(f"  {arch}: failed: {str(exc).splitlines()[0]}")
                    rec["rows"].append({"arch": arch, "error": str(exc).splitlines()[0]})
                    continue
                outs, tg = row.pop("_outputs"), row.pop("_targets")
                from gknet.losses import gknet_loss

                row["loss_s"], ours = time_loss(
                    lambda o, t_: gknet_loss(o, t_)[0], outs, tg, args.loss_repeats
                )
                row["loss_share"] = row["loss_s"] / row["step_s_median"]
                if i == 0 or "loop_loss_s" not in rec:
                    rec["loop_loss_s"], loop_v = time_loss(loop_loss, outs, tg, 1)
                    rec["loop_loss_arch"] = arch
                    rec["ours_loss_s"] = row["loss_s"]
                    rec["loop_rel_diff"] = abs(loop_v - ours) / max(1e-12, abs(ours))
                    rec["loss_values"] = {"gknet": ours, "loop": loop_v}
                n_steps, secs = full_recipe_s(
                    row["step_s_median"], batch, rec["recipe_batch"], cfg.epochs, images
                )
                row["recipe_steps"] = n_steps
                row["recipe_s"] = secs
                row["recipe_with_feed_s"] = (
                    secs + n_steps * rec["feed_s_per_batch"] * rec["recipe_batch"] / batch
                )
                rec["rows"].append(row)
                say(
                    f"  {arch}: {row['step_s_median']:.2f} s/step, {row['samples_per_s']:.2f} samples/s "
                    f"({time.perf_counter() - t:.0f} s)"
                )
                del outs, tg
            res["recipes"].append(rec)
    res["load_end"] = os.getloadavg()
    if args.json:
        print(json.dumps(res, indent=1))
        return
    print_markdown(res)


if __name__ == "__main__":
    main()
