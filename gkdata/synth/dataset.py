"""``synth_dataset``: the whole tree, never half-written, in one or several processes."""

from __future__ import annotations

import math
import os
import secrets
import shutil
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from gkdata.outputs import dumps

from .cameras import camera_noise, cornell_points, jacquard_depth
from .cornell import background_of, write_cornell, write_cornell_extras
from .defects import apply_defect, plant_grasp_defects
from .files import SynthWriteError, write_bytes
from .jacquard import write_jacquard
from .options import (
    COMPRESSIONS,
    DEFECTS,
    MANIFEST_VERSION,
    MANIFEST_VERSION_GRASP_DEFECTS,
    OBJECT_KINDS,
    SynthImage,
    SynthOptions,
)
from .scenes import board_image, floor_view, new_object_id, scene_on_table


def synth_dataset(
    opts: SynthOptions,
    *,
    progress: Callable[[int, int], None] | None = None,
    keep: bool = False,
    workers: int = 1,
) -> dict[str, Any]:
    """Write the dataset; returns the manifest (also written as ``manifest.json``). With ``keep``,
    the manifest's ``images`` entries also carry the SynthImage (for tests; memory grows with n).

    ``opts.out`` must be absent or an empty folder. A new folder appears only when its tree is
    complete: the tree is written into a hidden sibling (``.NAME.partial-PID-XXXX``) and renamed at
    the end. A run that fails or is interrupted (an exception, Ctrl-C) leaves no files: it removes
    the sibling, or empties the folder it was given. A killed process leaves the sibling.

    ``workers`` > 1 generates images in that many processes. Every image draws from its own
    random generator (seeded by its object and view), so the files are the same for any number of
    workers. The workers are spawned processes: a script that calls this with ``workers`` > 1
    must do so under ``if __name__ == "__main__":`` (Python's rule for spawned processes).
    """
    if opts.fmt not in ("cornell", "jacquard"):
        raise ValueError(f"unknown format {opts.fmt!r}; expected cornell or jacquard")
    if opts.n < 1:
        raise ValueError(f"-n must be at least 1, got {opts.n}")
    if opts.compression not in COMPRESSIONS:
        raise ValueError(
            f"unknown compression {opts.compression!r}; expected one of {', '.join(COMPRESSIONS)}"
        )
    if workers < 1:
        raise ValueError(f"--workers must be at least 1, got {workers}")
    if opts.views < 1:
        raise ValueError(f"--views must be at least 1, got {opts.views}")
    if opts.fmt == "jacquard" and not 64 <= opts.size <= 4096:
        raise ValueError(f"--size must be within 64..4096 px, got {opts.size}")
    if not 0.0 <= opts.defect_fraction <= 1.0:
        raise ValueError(f"--defects must be a share within 0..1, got {opts.defect_fraction}")
    if not 0.0 <= opts.grasp_defect_rate <= 1.0:
        raise ValueError(f"--grasp-defects must be a share within 0..1, got {opts.grasp_defect_rate}")
    if not 0.0 < opts.max_opening <= 1.0:
        raise ValueError(
            f"max_opening must be a share of the image width within (0, 1], got {opts.max_opening}"
        )
    out = Path(opts.out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: exists and is not empty")
    if out.exists():
        # an empty folder the caller made (perhaps the working directory): written in place; a
        # failed or interrupted run empties it again
        try:
            return _synth_tree(opts, progress, keep, workers)
        except BaseException as exc:
            for child in list(out.iterdir()):
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child, ignore_errors=True)
                else:
                    child.unlink(missing_ok=True)
            if isinstance(exc, OSError):
                raise _as_output(exc, out, out) from None
            raise
    # a new folder: the tree is written into a hidden sibling and renamed to ``out`` once
    # complete, so a failed or interrupted run leaves no tree that looks whole (a killed one
    # leaves the sibling, named as partial)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.parent / f".{out.name}.partial-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        stage.mkdir()  # the permissions of a plain mkdir (tempfile.mkdtemp's would be 0700)
        manifest = _synth_tree(replace(opts, out=str(stage)), progress, keep, workers)
        os.rename(stage, out)
    except OSError as exc:
        shutil.rmtree(stage, ignore_errors=True)
        raise _as_output(exc, stage, out) from None
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return manifest


def _as_output(exc: OSError, stage: Path, out: Path) -> OSError:
    """A write failure inside the hidden ``stage`` sibling, told as one of ``out``'s files
    (:class:`SynthWriteError` naming ``out/...`` and the OS's reason); other errors unchanged."""
    if isinstance(exc, SynthWriteError):
        where, reason = exc.path, exc.reason
    elif exc.filename is not None and exc.strerror:
        where, reason = str(exc.filename), exc.strerror
    else:
        return exc
    if where == str(stage) or where.startswith(str(stage) + os.sep):
        where = str(out) + where[len(str(stage)) :]
    return SynthWriteError(where, reason)


def _synth_tree(
    opts: SynthOptions, progress: Callable[[int, int], None] | None, keep: bool, workers: int
) -> dict[str, Any]:
    """synth_dataset's work, into the (new, empty) folder ``opts.out``."""
    out = Path(opts.out)
    rng = np.random.default_rng(opts.seed)
    n_objects = math.ceil(opts.n / opts.views)
    objects = []
    for o in range(n_objects):
        kind = (
            OBJECT_KINDS[o % len(OBJECT_KINDS)]
            if o < len(OBJECT_KINDS)
            else OBJECT_KINDS[int(rng.integers(len(OBJECT_KINDS)))]
        )
        objects.append((kind, new_object_id(rng, short=rng.random() < 0.1), int(rng.integers(0, 2**31))))
    jobs = [(opts, i, *objects[i // opts.views], keep) for i in range(opts.n)]
    results: list[tuple[dict[str, Any], SynthImage | None]] = []
    if workers == 1 or opts.n < 2:

        def on_image(r: tuple[dict[str, Any], SynthImage | None]) -> None:
            results.append(r)
            if progress:
                progress(len(results), opts.n)

        _generate(jobs, on_image)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # spawn: forked children of a process that has used OpenCV's threads can deadlock in cv2
        # (no writer thread in the workers: with 2 processes on 2 cores it gained nothing, measured:
        # 15.1 against 15.4 ms per 512 px image with --compression format, 6.2 against 5.5 with none)
        with ProcessPoolExecutor(min(workers, opts.n), mp_context=mp.get_context("spawn")) as pool:
            chunk = max(1, min(16, opts.n // (workers * 8)))
            for res in pool.map(_one_image_job, jobs, chunksize=chunk):
                results.append(res)
                if progress:
                    progress(len(results), opts.n)
    images = [entry for entry, _ in results]
    if opts.fmt == "cornell":
        write_cornell_extras(out, images, rng)
    grasp_defects = opts.fmt == "jacquard" and opts.grasp_defect_rate > 0
    manifest = {
        "format": "gkdata-synth-manifest",
        "format_version": MANIFEST_VERSION_GRASP_DEFECTS if grasp_defects else MANIFEST_VERSION,
        "dataset": opts.fmt,
        "seed": opts.seed,
        "size": [640, 480] if opts.fmt == "cornell" else [opts.size, opts.size],
        "views": opts.views,
        "defect_fraction": opts.defect_fraction if opts.fmt == "jacquard" else 0.0,
        "compression": opts.compression,
        **({"grasp_defect_rate": opts.grasp_defect_rate} if grasp_defects else {}),
        "images": images,
    }
    tmp = out / "manifest.json.tmp"
    write_bytes(tmp, dumps(manifest, indent=1).encode())
    os.replace(tmp, out / "manifest.json")
    if keep:
        manifest["truth"] = [img for _, img in results]
    return manifest


#: threads that encode and write the files of the one-process path (each takes one image's files)
WRITE_THREADS = 2


def _generate(
    jobs: list[tuple[Any, ...]], on_image: Callable[[tuple[dict[str, Any], SynthImage | None]], Any]
) -> None:
    """Generate the images of ``jobs`` in order; the files of the last WRITE_THREADS images are
    encoded and written by threads while the next image is generated (OpenCV's encoders and file
    writes release the GIL). Returns when every file is written; a failed write (a full disk) is
    re-raised within the next WRITE_THREADS images."""
    from collections import deque
    from concurrent.futures import Future, ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=WRITE_THREADS, thread_name_prefix="gkdata-synth-write") as writer:
        pending: deque[Future[None]] = deque()
        try:
            for job in jobs:
                entry, img, write = _one_image(*job, write_now=False)
                while len(pending) >= WRITE_THREADS:
                    pending.popleft().result()
                pending.append(writer.submit(write))
                on_image((entry, img))
            while pending:
                pending.popleft().result()
        finally:
            for f in pending:
                f.cancel()


def _one_image_job(job: tuple[Any, ...]) -> tuple[dict[str, Any], SynthImage | None]:
    entry, img, _ = _one_image(*job)  # files written before it returns
    return entry, img


def _one_image(
    opts: SynthOptions, i: int, kind: str, obj: str, oseed: int, keep: bool, *, write_now: bool = True
) -> tuple[dict[str, Any], SynthImage | None, Callable[[], None]]:
    """Generate image ``i`` (of object ``obj``) and write its files; returns its manifest entry,
    the SynthImage (with ``keep``) and the function that writes the files. With ``write_now``
    false the files are not written yet: the caller runs that function (every random draw is
    made before it, so the files do not depend on when it runs)."""
    out = Path(opts.out)
    view = i % opts.views
    srng = np.random.default_rng([oseed, view])
    if opts.fmt == "jacquard":
        size = (opts.size, opts.size)
        rgb, height, mask, good, bad = scene_on_table(
            kind,
            size=size,
            rng=srng,
            table=floor_view(opts.seed, opts.size, srng),
            grasp_count=40,
            max_opening=opts.max_opening,
        )
        depth = jacquard_depth(height)
        defect = DEFECTS[int(srng.integers(len(DEFECTS)))] if srng.random() < opts.defect_fraction else None
        g = apply_defect(defect, good, mask, srng) if defect else good
        plant = None
        if opts.grasp_defect_rate > 0:  # its own stream: srng's draws, and so the files, unchanged

            def plant(lines: list[str], rows: np.ndarray, key: str) -> tuple[list[str], np.ndarray, dict]:
                return plant_grasp_defects(
                    lines,
                    rows,
                    mask,
                    key=key,
                    rate=opts.grasp_defect_rate,
                    rng=np.random.default_rng([oseed, view, 2]),
                )

        img, write = write_jacquard(out, obj, view, rgb, depth, mask, g, srng, opts.compression, plant)
        img.kind, img.defect = kind, defect
    else:
        rgb, height, mask, good, bad = scene_on_table(
            kind,
            size=(640, 480),
            rng=srng,
            table=board_image(background_of(i)).copy(),
            grasp_count=6,
            max_opening=opts.max_opening * 1.6,
        )
        rgb = camera_noise(rgb, np.random.default_rng([oseed, view, 1]))  # own stream: srng's draws unchanged
        z, depth = cornell_points(height)
        img, write = write_cornell(
            out, 100 + i, obj, rgb, z, depth, mask, good[:6], bad[:4], srng, opts.compression
        )
        img.kind = kind
    if write_now:
        write()
    if keep and img.stereo_depth is not None:  # the readers' stereo depth: holes (-1) as NaN
        st = img.stereo_depth.copy()
        st[st <= 0] = np.nan
        img.stereo_depth = st
    entry = {
        "key": img.key,
        "object_id": img.object_id,
        "kind": img.kind,
        "view": view,
        "defect": img.defect,
        "grasps": int(len(img.grasps)),
        "neg_grasps": int(len(img.neg_grasps)),
        **img.meta,
    }
    return entry, (img if keep else None), write
