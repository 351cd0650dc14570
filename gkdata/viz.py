"""Show samples in rerun: RGB, depth, mask, grasp rectangles and the lm / rm / ct keypoints.

rerun is imported inside the functions that need it, never when this module is imported, so the
rest of gkdata works (and imports fast) without touching it.

Entity layout (one definition, :func:`layout_paths`)::

    {store}                         AnnotationContext, static: the keypoint / rectangle classes
    {store}/{key}/rgb               Image, (H, W, 3) uint8 RGB
    {store}/{key}/depth             DepthImage, metres (meter=1.0); invalid (NaN) pixels logged as 0
    {store}/{key}/mask              SegmentationImage, 0 = background (transparent), object class
    {store}/{key}/grasps            LineStrips2D, one closed strip p0 p1 p2 p3 p0 per positive grasp
    {store}/{key}/neg_grasps        LineStrips2D, the same for negative grasps (Cornell only)
    {store}/{key}/keypoints/lm      Points2D, left-middle points   (class lm, BLUE)
    {store}/{key}/keypoints/rm      Points2D, right-middle points  (class rm, RED)
    {store}/{key}/keypoints/ct      Points2D, centre points        (class ct, YELLOW)
    {store}/{key}/info              TextDocument (markdown): key, source, object id, counts, problems

Everything but the annotation context is logged on the sequence timeline ``"sample"`` at the
sample's index, so several samples can share one recording. Coordinates are image pixels,
``x`` right and ``y`` down (../shared/CONVENTIONS.md), which is rerun's 2D convention as well.

Colours (left-middle blue and right-middle red as in GKNet's Fig. 1; the centre is our choice, yellow):

======================  ==========  =================
class                   id          colour (RGBA)
======================  ==========  =================
background (mask 0)     0           transparent
left-middle ``lm``      1           blue (0, 0, 255)
right-middle ``rm``     2           red (255, 0, 0)
centre ``ct``           3           yellow (255, 220, 0)
positive grasp          4           green (0, 200, 0)
negative grasp          5           magenta (255, 0, 255)
object (mask 1)         6           cyan, 40% opaque
======================  ==========  =================

Rectangles are line strips because rerun's Boxes2D are axis-aligned and cannot rotate.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

import numpy as np

from gkdata.geometry import grasps_to_corners, grasps_to_keypoints
from gkdata.sample import Sample

if TYPE_CHECKING:  # pragma: no cover - typing only, rerun is imported lazily
    import rerun as rr

__all__ = [
    "MODES",
    "CLASS_BACKGROUND",
    "CLASS_LM",
    "CLASS_RM",
    "CLASS_CT",
    "CLASS_GRASP",
    "CLASS_NEG_GRASP",
    "CLASS_OBJECT",
    "CLASS_COLORS",
    "LOCALHOST",
    "DEFAULT_GRPC_PORT",
    "layout_paths",
    "context_path",
    "log_annotation_context",
    "log_sample",
    "show_sample",
    "sample_info_markdown",
    "check_port_free",
    "rerun_executable",
]

#: Modes of :func:`show_sample`.
MODES = ("save", "web", "spawn")

#: Class ids of the static AnnotationContext logged at ``{store}``.
CLASS_BACKGROUND = 0
CLASS_LM = 1
CLASS_RM = 2
CLASS_CT = 3
CLASS_GRASP = 4
CLASS_NEG_GRASP = 5
CLASS_OBJECT = 6

#: ``class id -> (label, RGBA colour)``; the single source of the colours described above.
CLASS_COLORS: dict[int, tuple[str, tuple[int, int, int, int]]] = {
    CLASS_BACKGROUND: ("background", (0, 0, 0, 0)),
    CLASS_LM: ("lm", (0, 0, 255, 255)),
    CLASS_RM: ("rm", (255, 0, 0, 255)),
    CLASS_CT: ("ct", (255, 220, 0, 255)),
    CLASS_GRASP: ("grasp", (0, 200, 0, 255)),
    CLASS_NEG_GRASP: ("neg_grasp", (255, 0, 255, 255)),
    CLASS_OBJECT: ("object", (0, 255, 255, 102)),
}

#: The only address the web viewer and its gRPC server listen on.
LOCALHOST = "127.0.0.1"

#: Default gRPC port of the data server behind the web viewer (rerun's own default).
DEFAULT_GRPC_PORT = 9876

_APPLICATION_ID = "gkdata"
_KEYPOINT_RADIUS_UI = 3.5  # points on screen, independent of the zoom
_LINE_RADIUS_UI = 1.0


# --------------------------------------------------------------------------------------------
# layout
# --------------------------------------------------------------------------------------------


def _path_part(part: str, what: str) -> str:
    """One entity-path part, escaped the way rerun escapes it (``a b`` -> ``a\\ b``)."""
    if not isinstance(part, str) or not part:
        raise ValueError(f"{what} must be a non-empty string; got {part!r}")
    import rerun as rr

    return str(rr.escape_entity_path_part(part))


def layout_paths(store_name: str, key: str) -> dict[str, str]:
    """The entity paths of one sample, the single definition the logger and its readers share.

    Args:
        store_name: the store's name (the CLI passes the store file's stem), first path part.
        key: the sample key, second path part.

    Returns:
        ``name -> entity path`` for ``rgb``, ``depth``, ``mask``, ``grasps``, ``neg_grasps``,
        ``lm``, ``rm``, ``ct`` and ``info``, e.g. ``"grasps" -> "cornell/pcd0100/grasps"``.
        Paths carry no leading ``/``; parts holding characters rerun reserves (space, ``/``...)
        are backslash-escaped exactly as ``rerun.escape_entity_path_part`` does. The static
        annotation context lives at :func:`context_path` (``{store_name}``).

    Raises:
        ValueError: ``store_name`` or ``key`` is empty or not a string.
    """
    root = f"{_path_part(store_name, 'store_name')}/{_path_part(key, 'key')}"
    return {
        "rgb": f"{root}/rgb",
        "depth": f"{root}/depth",
        "mask": f"{root}/mask",
        "grasps": f"{root}/grasps",
        "neg_grasps": f"{root}/neg_grasps",
        "lm": f"{root}/keypoints/lm",
        "rm": f"{root}/keypoints/rm",
        "ct": f"{root}/keypoints/ct",
        "info": f"{root}/info",
    }


def gt_paths(store_name: str, key: str) -> dict[str, str]:
    """Entity paths of the rendered ground truth of one sample (``gkdata show --gt``):
    ``gt_heatmaps`` (RGBA overlay in store pixels) and ``gt_kept`` (the grasps the collision-free
    mapping kept), under ``{store_name}/{key}/gt/``."""
    root = f"{_path_part(store_name, 'store_name')}/{_path_part(key, 'key')}"
    return {"gt_heatmaps": f"{root}/gt/heatmaps", "gt_kept": f"{root}/gt/kept_grasps"}


def context_path(store_name: str) -> str:
    """Entity path of the static AnnotationContext shared by all samples of ``store_name``."""
    return _path_part(store_name, "store_name")


# --------------------------------------------------------------------------------------------
# logging
# --------------------------------------------------------------------------------------------


def log_annotation_context(rec: rr.RecordingStream, *, store_name: str) -> None:
    """Log the static AnnotationContext of :data:`CLASS_COLORS` at ``{store_name}``.

    Static data replaces itself, so logging it again (one call per sample) keeps one context.
    """
    import rerun as rr

    classes = [
        rr.ClassDescription(info=rr.AnnotationInfo(id=cid, label=label, color=color))
        for cid, (label, color) in CLASS_COLORS.items()
    ]
    rec.log(context_path(store_name), rr.AnnotationContext(classes), static=True)


def _closed_strips(grasps: np.ndarray) -> np.ndarray:
    """(N, 5, 2) float32: each rectangle's corners p0..p3 followed by p0 again."""
    corners = grasps_to_corners(grasps)
    return np.concatenate([corners, corners[:, :1]], axis=1)


def _depth_for_log(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 metres with non-finite (invalid) pixels set to 0, rerun's "no depth"."""
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W); got shape {d.shape}")
    return np.where(np.isfinite(d), d, np.float32(0.0)).astype(np.float32)


def _md_code(value: object) -> str:
    """``value`` as an inline markdown code span (a backtick in it becomes an apostrophe)."""
    return "`" + str(value).replace("`", "'") + "`"


def sample_info_markdown(sample: Sample) -> str:
    """The markdown text of the ``info`` panel: key, source, object id, size, counts, problems."""
    n_pos = 0 if sample.grasps is None else len(sample.grasps)
    size = sample.image_size
    lines = [
        f"## {_md_code(sample.key)}",
        "",
        f"- source: {_md_code(sample.source)}",
        f"- object id: {_md_code(sample.object_id) if sample.object_id is not None else 'unknown'}",
        f"- image size: {f'{size[0]} x {size[1]}' if size is not None else 'no image'}",
        f"- grasps: {n_pos}",
    ]
    if sample.neg_grasps is not None:
        lines.append(f"- negative grasps: {len(sample.neg_grasps)}")
    if sample.background is not None:
        lines.append(f"- background: {_md_code(sample.background)}")
    lines += ["", f"### problems ({len(sample.problems)})", ""]
    if sample.problems:
        lines.append("```")
        lines += [f"[{p.severity}] {p}".replace("```", "'''") for p in sample.problems]
        lines.append("```")
    else:
        lines.append("none")
    return "\n".join(lines) + "\n"


def log_sample(
    rec: rr.RecordingStream,
    sample: Sample,
    *,
    store_name: str,
    index: int = 0,
    gt: tuple[Any, np.ndarray] | None = None,
) -> dict[str, str]:
    """Log one sample to ``rec`` under the fixed layout of :func:`layout_paths`.

    The static AnnotationContext is (re)logged at ``{store_name}``; everything else is logged at
    ``index`` on the sequence timeline ``"sample"``. Parts the sample lacks (no mask for Cornell,
    no negative grasps for Jacquard, ``None`` images) are not logged; ``grasps`` and the three
    keypoint entities are always logged, empty when the sample has no grasp.

    Args:
        rec: the recording to log to (its sinks are the caller's business).
        sample: the sample; ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres with NaN
            for invalid pixels, ``mask`` (H, W) uint8 0/1, ``grasps`` / ``neg_grasps`` (N, 5).
        store_name: first entity-path part, normally the store file's stem.
        index: position of the sample on the ``"sample"`` timeline.

    Returns:
        The entity paths that were logged, ``name -> path`` (a subset of :func:`layout_paths`).
    """
    paths = layout_paths(store_name, sample.key)
    logged: dict[str, str] = {}

    def put(name: str, archetype: Any) -> None:
        rec.log(paths[name], archetype)
        logged[name] = paths[name]

    log_annotation_context(rec, store_name=store_name)
    rec.set_time("sample", sequence=int(index))
    _log_images(put, sample)
    grasps = np.zeros((0, 5), np.float32) if sample.grasps is None else sample.grasps
    _log_grasps(put, grasps, sample.neg_grasps)
    _log_info(put, sample)
    if gt is not None and sample.rgb is not None:
        paths.update(gt_paths(store_name, sample.key))
        _log_ground_truth(put, sample.rgb.shape[:2], grasps, *gt)
    return logged


#: ``put(name, archetype)``: log ``archetype`` at the sample's entity path ``name``
_Put = Callable[[str, Any], None]


def _log_images(put: _Put, sample: Sample) -> None:
    """The sample's rgb, depth (metres) and mask (a segmentation image), those it has."""
    import rerun as rr

    if sample.rgb is not None:
        rgb = np.asarray(sample.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"{sample.key}: rgb must be (H, W, 3); got shape {rgb.shape}")
        put("rgb", rr.Image(rgb, color_model="RGB"))
    if sample.depth is not None:
        put("depth", rr.DepthImage(_depth_for_log(sample.depth), meter=1.0))
    if sample.mask is not None:
        mask = np.asarray(sample.mask)
        if mask.ndim != 2:
            raise ValueError(f"{sample.key}: mask must be (H, W); got shape {mask.shape}")
        seg = np.where(mask > 0, CLASS_OBJECT, CLASS_BACKGROUND).astype(np.uint8)
        put("mask", rr.SegmentationImage(seg, draw_order=1.0))


def _log_grasps(put: _Put, grasps: np.ndarray, neg_grasps: np.ndarray | None) -> None:
    """The grasp rectangles (always, maybe empty), the negative ones when the sample has them,
    and the lm / rm / ct keypoints of the grasps."""
    import rerun as rr

    lines = rr.Radius.ui_points(_LINE_RADIUS_UI)
    put(
        "grasps", rr.LineStrips2D(_closed_strips(grasps), class_ids=CLASS_GRASP, radii=lines, draw_order=10.0)
    )
    if neg_grasps is not None:
        put(
            "neg_grasps",
            rr.LineStrips2D(
                _closed_strips(neg_grasps), class_ids=CLASS_NEG_GRASP, radii=lines, draw_order=9.0
            ),
        )
    lm, rm, ct = grasps_to_keypoints(grasps)
    dots = rr.Radius.ui_points(_KEYPOINT_RADIUS_UI)
    for name, pts, cid in (("lm", lm, CLASS_LM), ("rm", rm, CLASS_RM), ("ct", ct, CLASS_CT)):
        put(name, rr.Points2D(pts, class_ids=cid, radii=dots, draw_order=20.0, show_labels=False))


def _log_info(put: _Put, sample: Sample) -> None:
    """The markdown ``info`` panel (:func:`sample_info_markdown`)."""
    import rerun as rr

    put("info", rr.TextDocument(sample_info_markdown(sample), media_type=rr.MediaType.MARKDOWN))


def _log_ground_truth(
    put: _Put, shape: tuple[int, int], grasps: np.ndarray, targets: Any, matrix: np.ndarray
) -> None:
    """The rendered ground truth over the (H, W) image: the heatmap overlay (:func:`gt_overlay`)
    and the grasps the collision-free mapping kept, in white."""
    import rerun as rr

    put("gt_heatmaps", rr.Image(gt_overlay(shape, targets, matrix), color_model="RGBA", draw_order=5.0))
    kept = grasps[targets.grasp_index] if len(grasps) else grasps
    lines = rr.Radius.ui_points(_LINE_RADIUS_UI)
    put(
        "gt_kept",
        rr.LineStrips2D(_closed_strips(kept), colors=[255, 255, 255], radii=lines, draw_order=11.0),
    )


def gt_overlay(shape: tuple[int, int], targets: Any, matrix: np.ndarray) -> np.ndarray:
    """(H, W, 4) uint8 RGBA picture of rendered ground truth in store pixels: the lm heatmap
    (max over classes) in blue, rm in red, ct in yellow, alpha = the strongest of them.
    ``matrix`` maps store pixels to network-input pixels (the heatmaps are at 1 / stride)."""
    import cv2

    from gkdata.geometry import invert_affine

    h, w = shape
    stride = int(targets.settings.get("stride", 4))
    inv = invert_affine(matrix)

    def back(heat: np.ndarray) -> np.ndarray:
        up = np.kron(heat, np.ones((stride, stride), np.float32))  # heatmap pixel j covers input [jR, (j+1)R)
        return cv2.warpAffine(up, inv, (w, h), flags=cv2.INTER_NEAREST, borderValue=0)

    lm, rm, ct = back(targets.lm.max(axis=0)), back(targets.rm.max(axis=0)), back(targets.ct[0])
    rgba = np.zeros((h, w, 4), np.float32)
    rgba[..., 0] = np.maximum(rm, ct)
    rgba[..., 1] = ct * 220 / 255
    rgba[..., 2] = lm
    rgba[..., 3] = np.maximum(np.maximum(lm, rm), ct) * 0.8
    return (np.clip(rgba, 0, 1) * 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# showing
# --------------------------------------------------------------------------------------------


def _blueprint(paths: dict[str, str]) -> Any:
    """A default layout: RGB with overlays | depth with rectangles and keypoints | info text."""
    import rerun.blueprint as rrb

    marks = [paths[n] for n in ("grasps", "neg_grasps", "lm", "rm", "ct")]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="rgb", origin="/", contents=[paths["rgb"], paths["mask"], *marks]),
            rrb.Spatial2DView(
                name="depth / ground truth",
                origin="/",
                contents=[paths["depth"], paths["rgb"].rsplit("/", 1)[0] + "/gt/**", *marks],
            ),
            rrb.TextDocumentView(name="info", origin=paths["info"]),
            column_shares=[2, 2, 1],
        ),
    )


def rerun_executable() -> str:
    """Path of the rerun viewer binary shipped with rerun-sdk (``$RERUN_CLI_PATH`` wins)."""
    env = os.environ.get("RERUN_CLI_PATH")
    if env:
        return env
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found:
        return found
    raise RuntimeError("the rerun viewer binary was not found (install rerun-sdk, or set RERUN_CLI_PATH)")


def _serve_web(
    rec: rr.RecordingStream,
    sample: Sample,
    *,
    store_name: str,
    blueprint: Any,
    web_port: int,
    grpc_port: int,
    gt: Any = None,
) -> None:
    """Serve the web viewer and its data on 127.0.0.1 only, blocking until Ctrl-C.

    * Data: ``rr.RelayServerSink(bind_ip="127.0.0.1", port=grpc_port)`` (:func:`server_sink`) attached with
      ``rec.set_sinks`` (``rr.serve_grpc`` has no address argument and binds all interfaces).
    * Viewer: the bundled ``rerun`` binary, ``rerun --serve-web --bind 127.0.0.1
      --web-viewer-port PORT <grpc url>``, which hosts only the web viewer's files on
      127.0.0.1 and points it at the gRPC url. ``rr.serve_web_viewer`` is not used: in rerun 0.41
      it has no address argument and listens on 0.0.0.0.
    """

    for port, what in ((grpc_port, "gRPC data port"), (web_port, "web viewer port")):
        check_port_free(int(port), what)
    sink = server_sink(bind_ip=LOCALHOST, port=int(grpc_port))
    rec.set_sinks(sink, default_blueprint=blueprint)
    log_sample(rec, sample, store_name=store_name, gt=gt)
    try:
        rec.flush()
    except RuntimeError as exc:
        rec.disconnect()
        raise RuntimeError(f"could not serve the data on {LOCALHOST}:{grpc_port}: {exc}") from exc
    uri = str(sink.uri)
    cmd = [
        rerun_executable(),
        "--serve-web",
        "--bind",
        LOCALHOST,
        "--web-viewer-port",
        str(int(web_port)),
        uri,
    ]
    # Ctrl-C must reach Python as KeyboardInterrupt: re-install Python's handler with sigaction in
    # case a native library (rerun's server threads) took SIGINT over; restored below
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGINT, signal.getsignal(signal.SIGINT) or signal.default_int_handler)
    proc = subprocess.Popen(cmd)
    try:  # from here on a Ctrl-C, wherever it lands, stops the viewer process too
        print(
            f"rerun web viewer (this machine only): http://{LOCALHOST}:{int(web_port)}/?url={quote(uri, safe='')}"
            " - press Ctrl-C to stop",
            file=sys.stderr,
            flush=True,
        )
        rc = proc.wait()
    except KeyboardInterrupt:
        rc = None
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        rec.disconnect()
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    # 0, or stopped by the same Ctrl-C (SIGINT: -2 as a signal, 130 as a shell-style code)
    if rc not in (None, 0, -signal.SIGINT, 128 + signal.SIGINT):
        how = f"was stopped by signal {-rc}" if rc < 0 else f"exited with code {rc}"
        raise RuntimeError(f"the rerun web viewer on {LOCALHOST}:{web_port} {how}")


def check_port_free(port: int, what: str) -> None:
    """Raise RuntimeError when nothing can listen on ``127.0.0.1:port`` (already taken, say)."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        probe.bind((LOCALHOST, port))
    except OSError as exc:
        raise RuntimeError(
            f"{what} {LOCALHOST}:{port} is not available ({exc.strerror or exc}); choose another port"
        ) from exc
    finally:
        probe.close()


def server_sink_name() -> str:
    """The name of rerun's server sink class: ``RelayServerSink`` from rerun 0.47, ``GrpcServerSink``
    before (0.47 keeps that name as a deprecated alias)."""
    import rerun as rr

    return "RelayServerSink" if hasattr(rr, "RelayServerSink") else "GrpcServerSink"


def server_sink(**kwargs: Any) -> Any:
    """rerun's server sink (:func:`server_sink_name`) made with ``kwargs``."""
    import rerun as rr

    return getattr(rr, server_sink_name())(**kwargs)


def show_sample(
    sample: Sample,
    *,
    store_name: str,
    mode: str,
    path: str | os.PathLike[str] | None = None,
    web_port: int = 9090,
    grpc_port: int = DEFAULT_GRPC_PORT,
    gt: Any = None,
) -> None:
    """Show one sample in rerun, with the layout of :func:`layout_paths` and a default blueprint.

    Args:
        sample: the sample to show.
        store_name: first entity-path part (the CLI passes the store file's stem).
        mode: ``"save"`` writes an .rrd recording to ``path`` (headless: no display, no viewer;
            open it later with ``rerun FILE``); ``"web"`` serves the web viewer and the data on
            127.0.0.1 only (``http://127.0.0.1:{web_port}``, data on ``grpc_port``) and blocks
            until Ctrl-C; ``"spawn"`` starts a native viewer (needs a display) and streams to it.
        path: the .rrd file to write, required with ``mode="save"`` (overwritten).
        web_port: HTTP port of the web viewer with ``mode="web"``.
        grpc_port: port of the gRPC data server behind the web viewer with ``mode="web"``.
        gt: optional ``(Targets, matrix)``: rendered ground truth to overlay (``gkdata show --gt``),
            logged at ``gt_heatmaps`` and ``gt_kept`` of :func:`layout_paths`.

    Raises:
        ValueError: unknown ``mode``, or ``mode="save"`` without ``path``.
        FileNotFoundError: the folder of ``path`` does not exist.
        RuntimeError: the web viewer could not be started or exited with an error.
    """
    if mode not in MODES:
        raise ValueError(f"unknown show mode {mode!r}; expected one of {', '.join(repr(m) for m in MODES)}")
    if mode == "save":
        if path is None:
            raise ValueError("show mode 'save' needs a path for the .rrd file")
        out = Path(path)
        if not out.parent.is_dir():
            raise FileNotFoundError(f"{out}: folder {out.parent} does not exist")

    import rerun as rr

    paths = layout_paths(store_name, sample.key)
    blueprint = _blueprint(paths)
    rec = rr.RecordingStream(_APPLICATION_ID, recording_id=f"{store_name}/{sample.key}")
    if mode == "save":
        rec.save(str(out), default_blueprint=blueprint)
        try:
            log_sample(rec, sample, store_name=store_name, gt=gt)
            rec.flush()
        finally:
            rec.disconnect()  # closes the file and writes its footer
    elif mode == "spawn":
        rec.spawn(default_blueprint=blueprint)
        try:
            log_sample(rec, sample, store_name=store_name, gt=gt)
            rec.flush()
        finally:
            rec.disconnect()
    else:
        _serve_web(
            rec,
            sample,
            store_name=store_name,
            blueprint=blueprint,
            web_port=web_port,
            grpc_port=grpc_port,
            gt=gt,
        )
