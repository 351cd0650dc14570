"""``gknet suggest``: a trained GKNet's grasps for every image of a store, matched against the
annotations, stored in the store for the per-grasp review (Jacquard V2's human-in-the-loop).

Per image: the checkpoint's top-K distinct grasps through gknet's own prediction path
(:func:`gknet.predict.predict`: the evaluation letterbox, the checkpoint's normalisation, the
decoder, duplicates of one keypoint pair removed, every value in the image's pixels, ``h`` the
checkpoint's fixed jaw size), then the match of :func:`gkdata.curation.suggestions.match_image`
(angle-gated exact IoU, CONVENTIONS.md). The result goes into ``/derived/suggestions``
(:func:`gkdata.curation.suggestions.write_suggestions`), which gkdata reads without torch.

Bad samples: an image the network cannot take as it was trained (no rgb, no depth, depth and rgb
of different sizes, an array that cannot be read, a grasp that is not finite) is skipped, its
reason recorded in its ``status`` and counted; the run goes on.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gkdata.curation.suggestions import (
    ANGLE_THRESHOLD,
    DEFAULT_IOU,
    DEFAULT_MIN_SCORE,
    DEFAULT_TOP,
    Suggestions,
    match_image,
    write_suggestions,
)

__all__ = ["checkpoint_identity", "suggest_store", "run_suggest"]


def _sample_errors() -> tuple[type[BaseException], ...]:
    """The errors that make one sample bad (any other stops the run): a store array that cannot be
    read, a sample the network cannot take, OpenCV or torch failing on its arrays."""
    import cv2

    from gkdata.store import StoreError

    return (StoreError, KeyError, ValueError, OSError, RuntimeError, cv2.error)


def _sha256(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def checkpoint_identity(path: str | os.PathLike[str], ck: dict[str, Any]) -> dict[str, Any]:
    """What names the model behind suggestions: the file's sha256 and path, the architecture,
    classes, input size (px) and fixed jaw size (input px), the preset, the store it was trained
    on (its training config's ``store``; None for an imported release checkpoint) and its epoch."""
    from gknet.predict import input_height

    arch = ck.get("arch") or {}
    cfg = ck.get("config") or {}
    return {
        "path": str(path),
        "sha256": _sha256(path),
        "arch": str(arch.get("arch", "")),
        "num_classes": int(ck["num_classes"]),
        "input_size": int(ck["input_size"]),
        "input_height": round(float(input_height(ck)), 4),
        "preset": str(ck.get("preset") or "ajd"),
        "store": cfg.get("store") if isinstance(cfg.get("store"), str) else None,
        "epoch": int(ck["epoch"]) if isinstance(ck.get("epoch"), int) else None,
    }


def _sample(store: Any, key: str, depth_array: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb, depth, grasps) of a sample the network can take (gknet.data's rule), else ValueError."""
    a = store.read(key, ("rgb", depth_array, "grasps"), writeable=False)
    rgb, depth, grasps = a["rgb"], a[depth_array], a["grasps"]
    if rgb is None:
        raise ValueError("no rgb image")
    if depth is None:
        raise ValueError(f"no {depth_array!r} (the network's RG-D input needs depth)")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"depth {depth.shape} and rgb {rgb.shape[:2]} differ in size")
    g = np.zeros((0, 5), np.float32) if grasps is None else np.asarray(grasps, np.float32).reshape(-1, 5)
    if not np.all(np.isfinite(g)):
        raise ValueError("a grasp with a non-finite value")
    return rgb, depth, g


def suggest_store(
    model: Any,
    ck: dict[str, Any],
    store: Any,
    *,
    identity: dict[str, Any],
    top: int = DEFAULT_TOP,
    iou: float = DEFAULT_IOU,
    min_score: float = DEFAULT_MIN_SCORE,
    device: Any = "cpu",
    progress: Callable[[int, int], None] | None = None,
) -> Suggestions:
    """Suggestions for every image of ``store`` (a :class:`gkdata.store.Store`, store order) from
    ``model`` / ``ck`` (:func:`gknet.predict.load_model`); nothing written. ``identity``:
    :func:`checkpoint_identity`. ``top``: predictions per image (>= 1)."""
    from gknet.predict import predict

    if int(top) < 1:
        raise ValueError(f"--top must be at least 1; got {top}")
    depth_array = str((ck.get("config") or {}).get("depth_array") or "depth")
    keys = list(store.keys)
    bad = _sample_errors()
    images = []
    t0 = time.perf_counter()
    net = 0.0
    for i, key in enumerate(keys):
        grasps: np.ndarray = np.zeros((0, 5), np.float32)
        try:
            rgb, depth, grasps = _sample(store, key, depth_array)
            t1 = time.perf_counter()
            res = predict(model, ck, rgb, depth, top=int(top), device=device)
            net += time.perf_counter() - t1
            images.append(
                match_image(key, grasps, np.asarray(res["grasps"], np.float32).reshape(-1, 5), res["scores"])
            )
        except bad as exc:
            reason = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
            try:
                g = store.read(key, "grasps", writeable=False)["grasps"]
                grasps = np.zeros((0, 5), np.float32) if g is None else np.asarray(g, np.float32)
            except bad:
                grasps = np.zeros((0, 5), np.float32)
            images.append(match_image(key, grasps, None, None, status=reason))
        if progress:
            progress(i + 1, len(keys))
    return Suggestions(
        images=images,
        checkpoint=identity,
        settings={
            "iou": float(iou),
            "top": int(top),
            "min_score": float(min_score),
            "angle_deg": round(float(np.degrees(ANGLE_THRESHOLD)), 4),
        },
        store=str(getattr(store, "path", "")),
        seconds=time.perf_counter() - t0,
        network_seconds=net,
    )


def run_suggest(
    checkpoint: str | os.PathLike[str],
    store_path: str | os.PathLike[str],
    *,
    top: int = DEFAULT_TOP,
    iou: float = DEFAULT_IOU,
    min_score: float = DEFAULT_MIN_SCORE,
    device: Any = "cpu",
    progress: Callable[[int, int], None] | None = None,
) -> Suggestions:
    """``gknet suggest`` as one call: load the checkpoint, suggest over the store
    (:func:`suggest_store`), store the result in it (one atomic rewrite). Returns the suggestions.

    Raises:
        CheckpointError: the checkpoint; StoreError: the store (read or rewritten); ValueError: ``top``.
    """
    from gkdata.store import open_store
    from gknet.predict import load_model

    identity_path = Path(checkpoint)
    model, ck = load_model(checkpoint, device)
    identity = checkpoint_identity(identity_path, ck)
    store = open_store(store_path)
    try:
        s = suggest_store(
            model,
            ck,
            store,
            identity=identity,
            top=top,
            iou=iou,
            min_score=min_score,
            device=device,
            progress=progress,
        )
    finally:
        store.close()
    write_suggestions(store_path, s)
    return s
