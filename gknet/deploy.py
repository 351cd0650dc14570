"""A trained GKNet as one file that runs where gknet is not installed (``gknet export``).

The file holds the network *and* the grasp decoder (:func:`gknet.decode.decode`, the checkpoint's
preset and class count) as one module: a normalised input ``x`` ``(B, 3, S, S)`` float32 (the
letterboxed RG-D image whitened with the checkpoint's mean / std, exactly what
:func:`gknet.predict.predict` feeds the network) -> ``(grasps, scores)``: ``grasps`` ``(B, K, 5)``
``(cx, cy, w, h, theta)`` in input pixels, ``h`` the checkpoint's fixed jaw size
(:func:`gknet.predict.input_height`, scaled to the exported input size; divided by the letterbox
scale, as ``w``, it is what ``gknet predict`` reports), ``theta`` radians in ``[-pi/2, pi/2)``;
``scores`` ``(B, K)``; best first, ``K = 100``, rows without a grasp NaN. ``S`` is fixed at export
(``input_size``); the batch size is free up to the metadata's ``max_batch``.

Two formats, both loadable with ``torch`` alone:

* ``torchscript`` (default; ``torch.jit.load``): traced. Chosen because, measured on torch 2.13
  CPU (``benchmarks/bench_deploy.py``, 2-core EPYC under load), it runs at least as fast as the
  in-package model (0.77x its time at the demo's 128 px; 0.89-1.20x, median 0.93x over three
  runs, for dla34 at 512 px), loads in 0.1-0.6 s and loads from C++ too (libtorch, e.g. a ROS
  node). torch 2.13 marks ``torch.jit.save`` / ``load`` deprecated, hence the second format;
* ``export`` (``torch.export`` ``.pt2``; ``torch.export.load(path).module()``): the format torch
  develops now, with shape guards (a wrong input size is refused with a clear error); on the CPU
  it runs through the FX interpreter (1.05-1.28x the in-package model's time), loads in 2-21 s
  and takes two to three times as long to write.

Either way the traced / exported module is checked against the in-package model on a random
input before the file is written (equal outputs, NaN rows in the same places).

The preprocessing constants travel inside the file, as the extra file ``gknet.json``
(``schemas/deployed-model.schema.json``): input size, channel order, mean / std, the depth
scaling rule, the letterbox, the fixed height, the decoder's parameters, the source checkpoint.
Read them with ``torch.jit.load(path, _extra_files=d)`` / ``torch.export.load(path,
extra_files=d)`` where ``d = {"gknet.json": ""}`` (``examples/deploy_loop.py`` does the whole
capture -> predict -> pose loop that way, importing neither gkdata nor gknet).
"""

from __future__ import annotations

import json
import os
import time
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from gknet.decode import DecodeParams, decode

__all__ = [
    "DEPLOY_FORMAT",
    "DEPLOY_FORMAT_VERSION",
    "METHODS",
    "META_NAME",
    "DeployedGKNet",
    "deploy_metadata",
    "export_model",
    "load_deployed",
]

DEPLOY_FORMAT = "gknet-deployed-model"
DEPLOY_FORMAT_VERSION = "1.0"
#: the file formats ``export_model`` writes
METHODS = ("torchscript", "export")
#: the name of the metadata inside the file
META_NAME = "gknet.json"


class DeployedGKNet(torch.nn.Module):
    """Network + decoder: ``forward(x (B, 3, S, S)) -> (grasps (B, K, 5), scores (B, K))`` (module docstring)."""

    def __init__(self, model: torch.nn.Module, params: DecodeParams, height: float) -> None:
        super().__init__()
        self.model = model
        self.params = params
        self.height = float(height)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d = decode(self.model(x), self.params, h=self.height)
        return d.grasps, d.scores


def deploy_metadata(
    ck: dict[str, Any], params: DecodeParams, input_size: int, method: str, checkpoint: str
) -> dict[str, Any]:
    """The ``gknet.json`` stored in a deployed model (``schemas/deployed-model.schema.json``)."""
    from gkdata.rgd import DepthOptions
    from gknet.data import transform_options

    opts = transform_options(ck.get("preprocess"))
    depth = opts.get("depth", DepthOptions())
    border = opts.get("depth_border")
    return {
        "format": DEPLOY_FORMAT,
        "format_version": DEPLOY_FORMAT_VERSION,
        "method": method,
        "torch": torch.__version__,
        "checkpoint": str(checkpoint),
        "arch": ck["arch"],
        "input_size": int(input_size),
        "channels": str(opts.get("channels", "RGD")),
        "mean": [float(v) for v in ck["normalization"]["mean"]],
        "std": [float(v) for v in ck["normalization"]["std"]],
        "depth": {
            "fixed_range": None if depth.fixed_range is None else [float(v) for v in depth.fixed_range],
            "clip": float(depth.clip),
            "fill": int(depth.fill),
            "sample_pixels": int(depth.sample_pixels),
        },
        "depth_border": int(depth.fill if border is None else border),
        "antialias": bool(opts.get("antialias", True)),
        "height": _input_height(ck, input_size),
        "decode": asdict(params),
        "outputs": {
            "grasps": "(B, K, 5) cx, cy, w, h in input pixels (h the fixed jaw size), theta radians; NaN rows: no grasp",
            "scores": "(B, K) (s_lm + s_rm + 0.5 s_ct) / 2.5, best first",
        },
    }


def _input_height(ck: dict[str, Any], input_size: int) -> float:
    """The fixed jaw size in pixels of an input of ``input_size`` (the checkpoint's is in pixels of its own)."""
    from gknet.predict import input_height

    return input_height(ck) * float(input_size) / float(ck["input_size"])


def _same(a: torch.Tensor, b: torch.Tensor) -> float:
    """Max |a - b| over the finite entries; inf when the NaN patterns differ."""
    if not torch.equal(torch.isnan(a), torch.isnan(b)):
        return float("inf")
    return float((torch.nan_to_num(a) - torch.nan_to_num(b)).abs().max()) if a.numel() else 0.0


#: the batch sizes an exported file takes (1 to this). Every network here computes each image of a
#: batch independently of the batch size (dla34's deformable convolution included); a network whose
#: trace does not reproduce another batch size would be exported for batch 1 only (``max_batch``)
MAX_BATCH = 32


class _Maps(torch.nn.Module):
    """The network's output maps as a tuple (sorted keys), for :func:`_trace_takes_any_batch`."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model(x)
        return tuple(out[k] for k in sorted(out))


def _trace_takes_any_batch(model: torch.nn.Module, x1: torch.Tensor, gen: torch.Generator) -> bool:
    """Whether the network traced at batch 1 gives the eager network's maps at batch 3. The raw
    maps are compared, not the decoded grasps: a model with no grasp above the thresholds would
    make the decoded outputs all NaN, and equal, whatever the trace does."""
    maps = _Maps(model).eval()
    traced = torch.jit.trace(maps, (x1,), check_trace=False)
    x = torch.randn(3, *x1.shape[1:], generator=gen)
    try:
        return max(_same(a, b) for a, b in zip(maps(x), traced(x))) <= 1e-4
    except RuntimeError:  # a shape the trace baked in
        return False


def _build(module: DeployedGKNet, method: str, size: int) -> tuple[Any, int]:
    """``(traced or exported module, the largest batch it takes)``.

    TorchScript: traced at batch 1 (the robot's case); a trace replays the Python branches taken
    at batch 1, so a network whose code branched on the batch would give wrong results at other
    batch sizes: the network alone is traced too and its maps at a batch of 3 compared with the
    eager network's; the file is marked batch 1 when they differ (a safeguard: no network here
    branches on the batch). torch.export: a free batch dimension up to :data:`MAX_BATCH` (from an
    example batch of 2: torch.export specialises size 1), or batch 1 where the code specialises the
    batch. The parameters are frozen (``requires_grad`` False) before tracing: the file is for
    inference, and runs the same with or without ``torch.no_grad()``."""
    module.requires_grad_(False)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tracer's notes on Python ints it keeps constant
        if method == "torchscript":
            x1 = torch.randn(1, 3, size, size, generator=gen)
            traced = torch.jit.trace(module, (x1,), check_trace=False)
            return traced, MAX_BATCH if _trace_takes_any_batch(module.model, x1, gen) else 1
        batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
        example = torch.randn(2, 3, size, size, generator=gen)
        try:
            return torch.export.export(module, (example,), dynamic_shapes=({0: batch},)), MAX_BATCH
        except Exception as exc:  # noqa: BLE001 - torch raises UserError (constraint violation) here
            # decided on the error's kind, not its text (torch's UserErrorType.CONSTRAINT_VIOLATION)
            if getattr(getattr(exc, "error_type", None), "name", None) != "CONSTRAINT_VIOLATION":
                raise
        return torch.export.export(module, (example[:1],)), 1


def _save(built: Any, method: str, path: Path, meta: dict[str, Any]) -> None:
    text = json.dumps(meta, indent=1)
    if method == "torchscript":
        torch.jit.save(built, str(path), _extra_files={META_NAME: text})
    else:
        torch.export.save(built, str(path), extra_files={META_NAME: text})


def load_deployed(path: str | os.PathLike[str]) -> tuple[Any, dict[str, Any]]:
    """``(module, metadata)`` of a file :func:`export_model` wrote, either format (what a program
    without gknet does with ``torch.jit.load`` / ``torch.export.load``)."""
    extra = {META_NAME: ""}
    try:
        module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except RuntimeError:
        module = torch.export.load(str(path), extra_files=extra).module()
    return module, json.loads(extra[META_NAME])


def export_model(
    checkpoint: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    input_size: int | None = None,
    method: str = "torchscript",
) -> dict[str, Any]:
    """Write a checkpoint's network and decoder as one file (module docstring).

    Args:
        checkpoint: a gknet checkpoint (``gknet train``, ``gknet import-official``).
        out: the file to write (atomically: nothing half-written on a crash).
        input_size: the square input side ``S`` (a multiple of 32); None: the checkpoint's.
        method: ``torchscript`` or ``export``.

    Returns:
        A report: ``out``, ``method``, ``input_size``, ``seconds``, ``max_abs_diff`` (the written
        file's outputs against the in-package model on random batches of 1 and 3), ``bytes``, ``metadata``.

    Raises:
        CheckpointError: the checkpoint; ValueError: the method or the input size; RuntimeError:
            the written file does not reproduce the in-package model.
    """
    from gkdata.outputs import atomic_path
    from gknet.predict import decode_params, load_model

    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    if method == "export" and not str(out).endswith(".pt2"):
        raise ValueError(f"{out}: a torch.export file's name must end in .pt2 (torch.export.load expects it)")
    t0 = time.perf_counter()
    model, ck = load_model(checkpoint, "cpu")
    size = int(ck["input_size"] if input_size is None else input_size)
    if size < 32 or size % 32:
        raise ValueError(f"input size must be a multiple of 32 (>= 32), got {size}")
    params = decode_params(ck, True)
    module = DeployedGKNet(model, params, _input_height(ck, size)).eval()
    built, max_batch = _build(module, method, size)
    meta = deploy_metadata(ck, params, size, method, str(checkpoint))
    meta["max_batch"] = max_batch
    out = Path(out)
    # torch.export wants a name ending in .pt2, the temporary sibling too
    with atomic_path(out, suffix=".tmp.pt2" if method == "export" else ".tmp") as tmp:
        _save(built, method, Path(tmp), meta)
        loaded, meta_back = load_deployed(tmp)
        gen = torch.Generator().manual_seed(1)
        diff = 0.0
        for batch in (1, min(3, max_batch)):
            x = torch.randn(batch, 3, size, size, generator=gen)
            with torch.no_grad():
                ref, got = module(x), loaded(x)
            diff = max(diff, *(_same(a, b) for a, b in zip(ref, got)))
        if not diff <= 1e-4 or meta_back != meta:
            raise RuntimeError(
                f"{out}: the {method} file does not reproduce the model (max |diff| {diff:.3g})"
            )
    return {
        "out": str(out),
        "method": method,
        "input_size": size,
        "seconds": round(time.perf_counter() - t0, 2),
        "max_abs_diff": diff,
        "bytes": out.stat().st_size,
        "metadata": meta,
    }
