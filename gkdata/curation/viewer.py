"""The review's pictures: each pending image logged to rerun (RGB, mask, rectangles, covered and
uncovered parts, a text panel), and the viewer a session shows them in (file, native, web)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gkdata.geometry import as_grasps, grasps_to_corners
from gkdata.sample import Sample

from .decisions import CurationError, Decision
from .ratio import grasp_union_mask

if TYPE_CHECKING:  # pragma: no cover
    import rerun as rr

_CLASS_OBJECT, _CLASS_COVERED, _CLASS_UNCOVERED, _CLASS_GRASP = 1, 2, 3, 4
_REVIEW_CLASSES = {
    0: ("background", (0, 0, 0, 0)),
    _CLASS_OBJECT: ("object", (0, 255, 255, 80)),
    _CLASS_COVERED: ("covered", (0, 200, 0, 110)),
    _CLASS_UNCOVERED: ("uncovered", (255, 0, 0, 140)),
    _CLASS_GRASP: ("grasp", (255, 220, 0, 255)),
}


def review_paths(key: str) -> dict[str, str]:
    """Entity paths of one review item, all under ``review/<key>/``: ``rgb``, ``mask``, ``grasps``,
    ``covered``, ``uncovered`` (``review/<key>/coverage/...``) and ``info``. The key is escaped as
    ``rerun.escape_entity_path_part`` does."""
    import rerun as rr

    root = f"review/{rr.escape_entity_path_part(key)}"
    return {
        "rgb": f"{root}/rgb",
        "mask": f"{root}/mask",
        "grasps": f"{root}/grasps",
        "covered": f"{root}/coverage/covered",
        "uncovered": f"{root}/coverage/uncovered",
        "info": f"{root}/info",
    }


def log_review_context(rec: rr.RecordingStream) -> None:
    """The static AnnotationContext of the review classes at ``review``."""
    import rerun as rr

    classes = [
        rr.ClassDescription(info=rr.AnnotationInfo(id=i, label=label, color=color))
        for i, (label, color) in _REVIEW_CLASSES.items()
    ]
    rec.log("review", rr.AnnotationContext(classes), static=True)


def review_info_markdown(d: Decision, *, position: int, total: int) -> str:
    """Text panel of a review item: key, ratio, grasp count, queue position."""
    ratio = "none" if d.ratio is None else f"{d.ratio:.3f}"
    lines = [
        f"## `{d.key}`",
        "",
        f"- ratio: {ratio}",
        f"- grasps: {d.grasps}",
        f"- queue: {position} of {total}",
        f"- rule: {d.rule}",
    ]
    if d.reviewed:
        lines.append(f"- previously: {d.reviewed} ({d.origin if d.origin != 'rule' else 'a reviewer'})")
    return "\n".join(lines) + "\n"


def log_review_item(
    rec: rr.RecordingStream, sample: Sample, d: Decision, *, position: int, total: int
) -> dict[str, str]:
    """Log one pending image for review at ``position`` of the ``queue`` timeline.

    RGB; the object mask as an overlay; every grasp rectangle (closed line strips); the covered
    (object AND union of rectangles) and uncovered (object minus union) parts; a markdown panel
    with key, ratio, grasp count and queue position. Returns ``name -> entity path`` logged.
    """
    import rerun as rr

    paths = review_paths(sample.key)
    rec.set_time("queue", sequence=int(position))
    logged: dict[str, str] = {}

    def put(name: str, archetype: Any) -> None:
        rec.log(paths[name], archetype)
        logged[name] = paths[name]

    if sample.rgb is not None:
        put("rgb", rr.Image(np.asarray(sample.rgb), color_model="RGB"))
    grasps = np.zeros((0, 5), np.float32) if sample.grasps is None else as_grasps(sample.grasps)
    if sample.mask is not None:
        obj = np.asarray(sample.mask) > 0
        put("mask", rr.SegmentationImage(np.where(obj, _CLASS_OBJECT, 0).astype(np.uint8), draw_order=1.0))
        union = grasp_union_mask(grasps, obj.shape)
        put(
            "covered",
            rr.SegmentationImage(np.where(obj & union, _CLASS_COVERED, 0).astype(np.uint8), draw_order=2.0),
        )
        put(
            "uncovered",
            rr.SegmentationImage(
                np.where(obj & ~union, _CLASS_UNCOVERED, 0).astype(np.uint8), draw_order=2.0
            ),
        )
    corners = grasps_to_corners(grasps)
    strips = np.concatenate([corners, corners[:, :1]], axis=1)
    put(
        "grasps",
        rr.LineStrips2D(strips, class_ids=_CLASS_GRASP, radii=rr.Radius.ui_points(1.0), draw_order=10.0),
    )
    put(
        "info",
        rr.TextDocument(
            review_info_markdown(d, position=position, total=total), media_type=rr.MediaType.MARKDOWN
        ),
    )
    return logged


@dataclass
class ReviewViewer:
    """Where a review session's recording goes. ``rec`` is the stream; :meth:`close` flushes it,
    closes an .rrd file and stops a web viewer process this session started."""

    rec: Any
    mode: str
    path: Path | None = None
    url: str | None = None
    process: Any = None
    _closed: bool = field(default=False, repr=False)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()
            if self.process is not None and self.process.poll() is None:
                self.process.terminate()
                try:
                    self.process.wait(timeout=5)
                except Exception:
                    self.process.kill()
                    self.process.wait()


def open_review_viewer(
    mode: str,
    *,
    path: str | os.PathLike[str] | None = None,
    web_port: int = 9090,
    grpc_port: int = 9876,
    recording_id: str = "review",
) -> ReviewViewer:
    """Start the recording of a review session.

    Args:
        mode: ``save`` (write the .rrd ``path``; headless), ``spawn`` (a native viewer; needs a
            display) or ``web`` (a gRPC server bound to 127.0.0.1 and the bundled viewer binary
            run with ``--serve-web --bind 127.0.0.1``; nothing listens on other interfaces).
        path: the .rrd file for ``save`` (overwritten; its folder must exist).

    Raises:
        ValueError: unknown mode or missing path; RuntimeError: the viewer could not be started.
    """
    import subprocess

    import rerun as rr
    import rerun.blueprint as rrb

    blueprint = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="image", origin="/review"),
            rrb.TextDocumentView(name="info", origin="/review"),
            column_shares=[3, 1],
        )
    )
    rec = rr.RecordingStream("gkdata-review", recording_id=recording_id)
    if mode == "save":
        if path is None:
            raise ValueError("review viewer 'save' needs a path for the .rrd file")
        p = Path(path)
        if not p.parent.is_dir():
            raise FileNotFoundError(f"{p}: folder {p.parent} does not exist")
        rec.save(str(p), default_blueprint=blueprint)
        viewer = ReviewViewer(rec, mode, path=p)
    elif mode == "spawn":
        rec.spawn(default_blueprint=blueprint)
        viewer = ReviewViewer(rec, mode)
    elif mode == "web":
        from gkdata import viz

        viz.check_port_free(int(grpc_port), "gRPC data port")
        viz.check_port_free(int(web_port), "web viewer port")
        sink = viz.server_sink(bind_ip=viz.LOCALHOST, port=int(grpc_port))
        rec.set_sinks(sink, default_blueprint=blueprint)
        uri = str(sink.uri)
        cmd = [
            viz.rerun_executable(),
            "--serve-web",
            "--bind",
            viz.LOCALHOST,
            "--web-viewer-port",
            str(int(web_port)),
            uri,
        ]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        from urllib.parse import quote

        url = f"http://{viz.LOCALHOST}:{int(web_port)}/?url={quote(uri, safe='')}"
        viewer = ReviewViewer(rec, mode, url=url, process=proc)
    else:
        raise ValueError(f"unknown review viewer {mode!r}; expected save, spawn or web")
    log_review_context(rec)
    return viewer


def start_review_viewer(
    store: Any,
    mode: str,
    *,
    path: str | os.PathLike[str] | None,
    web_port: int,
    grpc_port: int,
    recording_id: str,
    say: Any,
) -> ReviewViewer:
    """:func:`open_review_viewer` for a session over the open ``store``: a viewer that cannot start
    closes the store and raises :class:`CurationError`; a web viewer's address is said
    (``say(line, err=True)``)."""
    try:
        v = open_review_viewer(
            mode, path=path, web_port=web_port, grpc_port=grpc_port, recording_id=recording_id
        )
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        store.close()
        raise CurationError(f"cannot start the viewer: {exc}") from None
    if v.url:
        say(f"rerun web viewer (this machine only): {v.url}", True)
    return v
