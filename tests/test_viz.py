"""gkdata.viz: the rerun layout, read back from saved .rrd files, and the 127.0.0.1-only web mode.

Recordings are read back with ``rerun.chunk.RrdReader(path).stream()`` (rerun 0.41), each chunk
turned into an Arrow record batch whose columns are ``Archetype:field`` (``LineStrips2D:strips``).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gkdata import viz
from gkdata.geometry import grasps_to_corners, grasps_to_keypoints
from gkdata.sample import Problem, Sample

rr = pytest.importorskip("rerun")

REPO = Path(__file__).resolve().parent.parent
STORE = "teststore"
W, H = 64, 48


# --------------------------------------------------------------------------------------------
# factories and the .rrd reader
# --------------------------------------------------------------------------------------------


def make_sample(*, key: str = "0_abc", neg: bool = True, mask: bool = True) -> Sample:
    """A 64x48 sample: 2 grasps (one tilted), depth with a NaN, a mask, optional negatives."""
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = np.arange(W, dtype=np.uint8)[None, :]
    rgb[..., 1] = np.arange(H, dtype=np.uint8)[:, None]
    rgb[..., 2] = 200
    depth = np.full((H, W), 0.75, np.float32)
    depth[5, 7] = np.nan
    depth[10:12, 20:30] = 0.5
    m = np.zeros((H, W), np.uint8)
    m[10:30, 15:40] = 1
    grasps = np.array([[20.0, 24.0, 12.0, 6.0, 0.0], [40.0, 20.0, 10.0, 4.0, np.pi / 6]], np.float32)
    negs = np.array([[30.0, 30.0, 8.0, 4.0, -np.pi / 4]], np.float32) if neg else None
    return Sample(
        key=key,
        source="jacquard",
        rgb=rgb,
        depth=depth,
        mask=m if mask else None,
        grasps=grasps,
        neg_grasps=negs,
        object_id="abc",
        problems=[Problem("duplicate_line", "0_abc_grasps.txt", "repeated grasp kept", line=3, key=key)],
    )


def read_rrd(path: Path) -> dict[str, dict[str, Any]]:
    """``entity path (no leading /) -> {"static", "timelines", "sample", column: first-row value}``.

    A row's value is the component batch: a list (``[fmt]`` for a single image format).

    Every entity here is logged once, so it lies in one chunk; a second chunk would be an error.
    """
    out: dict[str, dict[str, Any]] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        ent = chunk.entity_path.lstrip("/")
        assert ent not in out, f"{ent} split over several chunks"
        batch = chunk.to_record_batch()
        row: dict[str, Any] = {"static": chunk.is_static, "timelines": chunk.timeline_names}
        for name in batch.schema.names:
            if name in ("log_time", "rerun.controls.RowId"):
                continue
            values = batch.column(name).to_pylist()
            row[name] = values if name == "sample" else values[0]
        out[ent] = row
    return out


def sample_entities(rows: dict[str, dict[str, Any]]) -> set[str]:
    """Entities logged by gkdata (rerun's own ``/__properties`` left out)."""
    return {e for e in rows if not e.startswith("__")}


def save(sample: Sample, tmp_path: Path, name: str = "s.rrd") -> dict[str, dict[str, Any]]:
    out = tmp_path / name
    assert viz.show_sample(sample, store_name=STORE, mode="save", path=out) is None
    assert out.is_file() and out.stat().st_size > 0
    return read_rrd(out)


def rgba_u32(color: tuple[int, int, int, int]) -> int:
    r, g, b, a = color
    return (r << 24) | (g << 16) | (b << 8) | a


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def listeners(port: int) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp{,6}) listening on ``port``."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            addr, hexport = fields[1].rsplit(":", 1)
            if fields[3] == "0A" and int(hexport, 16) == port:  # 0A = LISTEN
                found.append(addr)
    return found


LOOPBACK_V4 = "0100007F"  # 127.0.0.1 in /proc/net/tcp's little-endian hex


# --------------------------------------------------------------------------------------------
# layout
# --------------------------------------------------------------------------------------------


def test_layout_paths_hand_written() -> None:
    assert viz.layout_paths("cornell", "pcd0100") == {
        "rgb": "cornell/pcd0100/rgb",
        "depth": "cornell/pcd0100/depth",
        "mask": "cornell/pcd0100/mask",
        "grasps": "cornell/pcd0100/grasps",
        "neg_grasps": "cornell/pcd0100/neg_grasps",
        "lm": "cornell/pcd0100/keypoints/lm",
        "rm": "cornell/pcd0100/keypoints/rm",
        "ct": "cornell/pcd0100/keypoints/ct",
        "info": "cornell/pcd0100/info",
    }
    assert viz.context_path("cornell") == "cornell"


def test_layout_paths_escape_reserved_characters() -> None:
    p = viz.layout_paths("my store", "a/b")
    assert p["rgb"] == "my\\ store/a\\/b/rgb"
    assert p["lm"].split("/")[-2:] == ["keypoints", "lm"]
    for bad in ("", None):
        with pytest.raises(ValueError, match="store_name"):
            viz.layout_paths(bad, "k")  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="key"):
            viz.layout_paths("s", bad)  # type: ignore[arg-type]


def test_import_does_not_import_rerun() -> None:
    code = "import sys, gkdata.viz; print('rerun' in sys.modules, 'rerun_bindings' in sys.modules)"
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["False", "False"]


# --------------------------------------------------------------------------------------------
# save mode, read back
# --------------------------------------------------------------------------------------------


def test_saved_entities_equal_layout(tmp_path: Path) -> None:
    s = make_sample()
    rows = save(s, tmp_path)
    paths = viz.layout_paths(STORE, s.key)
    assert sample_entities(rows) == set(paths.values()) | {viz.context_path(STORE)}
    for name, ent in paths.items():
        assert not rows[ent]["static"], name
        assert "sample" in rows[ent]["timelines"], name
        assert rows[ent]["sample"] == [0], name


def test_saved_entities_without_optional_parts(tmp_path: Path) -> None:
    s = make_sample(neg=False, mask=False)
    s.depth = None
    rows = save(s, tmp_path)
    paths = viz.layout_paths(STORE, s.key)
    expected = {paths[n] for n in ("rgb", "grasps", "lm", "rm", "ct", "info")} | {STORE}
    assert sample_entities(rows) == expected


def test_grasp_strips_are_closed_rectangles_from_corners(tmp_path: Path) -> None:
    s = make_sample()
    rows = save(s, tmp_path)
    paths = viz.layout_paths(STORE, s.key)
    for name, grasps, cid in (
        ("grasps", s.grasps, viz.CLASS_GRASP),
        ("neg_grasps", s.neg_grasps, viz.CLASS_NEG_GRASP),
    ):
        strips = np.asarray(rows[paths[name]]["LineStrips2D:strips"], dtype=np.float32)
        assert strips.shape == (len(grasps), 5, 2), name
        np.testing.assert_array_equal(strips[:, :4], grasps_to_corners(grasps))
        np.testing.assert_array_equal(strips[:, 4], strips[:, 0])
        assert rows[paths[name]]["LineStrips2D:class_ids"] == [cid]
    # hand-computed: grasp 0 is (20, 24, w=12, h=6, theta=0) -> x in [14, 26], y in [21, 27]
    first = np.asarray(rows[paths["grasps"]]["LineStrips2D:strips"][0])
    np.testing.assert_allclose(first, [[14, 21], [26, 21], [26, 27], [14, 27], [14, 21]])


def test_keypoints_lm_left_of_rm_and_classes(tmp_path: Path) -> None:
    s = make_sample()
    rows = save(s, tmp_path)
    paths = viz.layout_paths(STORE, s.key)
    pts = {n: np.asarray(rows[paths[n]]["Points2D:positions"], dtype=np.float32) for n in ("lm", "rm", "ct")}
    for n, expected in zip(("lm", "rm", "ct"), grasps_to_keypoints(s.grasps)):
        np.testing.assert_array_equal(pts[n], expected)
    assert pts["lm"].shape == (2, 2)
    assert np.all(pts["lm"][:, 0] <= pts["rm"][:, 0])
    assert np.all(pts["lm"][:, 0] < pts["ct"][:, 0])  # neither grasp is vertical
    for n, cid in (("lm", viz.CLASS_LM), ("rm", viz.CLASS_RM), ("ct", viz.CLASS_CT)):
        assert rows[paths[n]]["Points2D:class_ids"] == [cid]


def test_annotation_context_is_static_with_keypoint_colours(tmp_path: Path) -> None:
    rows = save(make_sample(), tmp_path)
    ctx = rows[STORE]
    assert ctx["static"] is True and ctx["timelines"] == []
    classes = {c["class_id"]: c["class_description"]["info"] for c in ctx["AnnotationContext:context"][0]}
    assert set(classes) == set(viz.CLASS_COLORS)
    assert classes[viz.CLASS_LM]["label"] == "lm"
    assert classes[viz.CLASS_LM]["color"] == rgba_u32((0, 0, 255, 255))  # blue
    assert classes[viz.CLASS_RM]["label"] == "rm"
    assert classes[viz.CLASS_RM]["color"] == rgba_u32((255, 0, 0, 255))  # red
    assert classes[viz.CLASS_CT]["label"] == "ct"
    assert classes[viz.CLASS_CT]["color"] == rgba_u32((255, 220, 0, 255))  # yellow
    assert classes[viz.CLASS_BACKGROUND]["color"] & 0xFF == 0  # transparent


def test_images_round_trip(tmp_path: Path) -> None:
    s = make_sample()
    rows = save(s, tmp_path)
    paths = viz.layout_paths(STORE, s.key)
    rgb = rows[paths["rgb"]]
    assert (rgb["Image:format"][0]["width"], rgb["Image:format"][0]["height"]) == (W, H)
    np.testing.assert_array_equal(np.asarray(rgb["Image:buffer"][0], np.uint8).reshape(H, W, 3), s.rgb)
    dep = rows[paths["depth"]]
    assert dep["DepthImage:meter"] == [1.0]
    d = np.frombuffer(bytes(dep["DepthImage:buffer"][0]), np.float32).reshape(H, W)
    assert d[5, 7] == 0.0  # the NaN, logged as rerun's "no depth"
    valid = np.isfinite(s.depth)
    np.testing.assert_array_equal(d[valid], s.depth[valid])
    seg = np.asarray(rows[paths["mask"]]["SegmentationImage:buffer"][0], np.uint8).reshape(H, W)
    np.testing.assert_array_equal(seg, np.where(s.mask > 0, viz.CLASS_OBJECT, viz.CLASS_BACKGROUND))


def test_info_panel_text(tmp_path: Path) -> None:
    s = make_sample()
    rows = save(s, tmp_path)
    info = rows[viz.layout_paths(STORE, s.key)["info"]]
    assert info["TextDocument:media_type"] == ["text/markdown"]
    text = info["TextDocument:text"][0]
    for needle in (
        "`0_abc`",
        "source: `jacquard`",
        "object id: `abc`",
        "grasps: 2",
        "negative grasps: 1",
        "image size: 64 x 48",
        "problems (1)",
        "0_abc_grasps.txt:3: duplicate_line",
    ):
        assert needle in text, needle


def test_zero_grasps_logs_empty_entities(tmp_path: Path) -> None:
    s = make_sample(neg=False)
    s.grasps = np.zeros((0, 5), np.float32)
    rows = save(s, tmp_path)
    paths = viz.layout_paths(STORE, s.key)
    assert rows[paths["grasps"]]["LineStrips2D:strips"] == []
    assert rows[paths["lm"]]["Points2D:positions"] == []
    assert "grasps: 0" in rows[paths["info"]]["TextDocument:text"][0]


def test_several_samples_share_one_recording(tmp_path: Path) -> None:
    out = tmp_path / "two.rrd"
    rec = rr.RecordingStream("gkdata-test", recording_id="two")
    rec.save(str(out))
    samples = [make_sample(key="0_abc"), make_sample(key="1_def", neg=False)]
    logged = [viz.log_sample(rec, s, store_name=STORE, index=i) for i, s in enumerate(samples)]
    rec.flush()
    rec.disconnect()
    rows = read_rrd(out)
    assert sample_entities(rows) == {STORE} | set(logged[0].values()) | set(logged[1].values())
    assert "neg_grasps" in logged[0] and "neg_grasps" not in logged[1]
    assert rows[logged[0]["rgb"]]["sample"] == [0]
    assert rows[logged[1]["rgb"]]["sample"] == [1]
    assert rows[STORE]["static"] is True  # one static context for both samples


def test_show_sample_rejects_bad_arguments(tmp_path: Path) -> None:
    s = make_sample()
    with pytest.raises(ValueError, match="unknown show mode 'browser'"):
        viz.show_sample(s, store_name=STORE, mode="browser")
    with pytest.raises(ValueError, match="needs a path"):
        viz.show_sample(s, store_name=STORE, mode="save")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        viz.show_sample(s, store_name=STORE, mode="save", path=tmp_path / "nope" / "x.rrd")
    assert list(tmp_path.iterdir()) == []


def test_spawn_mode_streams_the_layout_to_the_viewer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No display here: the viewer spawn is replaced by a file sink, which records what it would get."""
    out = tmp_path / "spawned.rrd"
    calls: list[dict[str, Any]] = []

    def fake_spawn(self: Any, **kwargs: Any) -> None:
        calls.append(kwargs)
        self.save(str(out), default_blueprint=kwargs.get("default_blueprint"))

    monkeypatch.setattr(rr.RecordingStream, "spawn", fake_spawn)
    s = make_sample()
    assert viz.show_sample(s, store_name=STORE, mode="spawn") is None
    assert len(calls) == 1 and calls[0]["default_blueprint"] is not None
    rows = read_rrd(out)
    assert sample_entities(rows) == set(viz.layout_paths(STORE, s.key).values()) | {STORE}
    assert len(rr.chunk.RrdReader(out).blueprints()) == 1


# --------------------------------------------------------------------------------------------
# web mode: 127.0.0.1 only
# --------------------------------------------------------------------------------------------


class _FakeViewer:
    """Stands in for the ``rerun --serve-web`` process: Ctrl-C arrives during the first wait()."""

    instances: list[_FakeViewer] = []

    def __init__(self, cmd: list[str], **kwargs: Any) -> None:
        self.cmd = cmd
        self.terminated = False
        self.grpc_listeners: list[str] = []
        _FakeViewer.instances.append(self)

    def wait(self, timeout: float | None = None) -> int:
        if not self.terminated:
            port = int(self.cmd[-1].rsplit(":", 1)[1].split("/")[0])
            if Path("/proc/net/tcp").exists():
                self.grpc_listeners = listeners(port)
            raise KeyboardInterrupt
        return -15

    def poll(self) -> int | None:
        return -15 if self.terminated else None

    def terminate(self) -> None:
        self.terminated = True

    def kill(self) -> None:
        self.terminated = True


def test_web_mode_passes_127_0_0_1_everywhere(monkeypatch: pytest.MonkeyPatch) -> None:
    sinks: list[dict[str, Any]] = []
    uris: list[str] = []
    real_sink = getattr(rr, viz.server_sink_name())

    def spy_sink(*args: Any, **kwargs: Any) -> Any:
        sinks.append(kwargs)
        sink = real_sink(*args, **kwargs)
        uris.append(str(sink.uri))
        return sink

    _FakeViewer.instances = []
    monkeypatch.setattr(rr, viz.server_sink_name(), spy_sink)
    monkeypatch.setattr(viz.subprocess, "Popen", _FakeViewer)
    web, grpc = free_port(), free_port()
    assert viz.show_sample(make_sample(), store_name=STORE, mode="web", web_port=web, grpc_port=grpc) is None

    assert sinks == [{"bind_ip": "127.0.0.1", "port": grpc}]
    (proc,) = _FakeViewer.instances
    args = proc.cmd[1:]
    assert args[:5] == ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web)]
    # the viewer is pointed at the sink's own URI (its path is rerun's: /proxy up to 0.46, /relay from 0.47)
    assert args[5] == uris[0] and args[5].startswith(f"rerun+http://127.0.0.1:{grpc}/")
    assert proc.terminated  # Ctrl-C stops the viewer process
    if Path("/proc/net/tcp").exists():  # the real gRPC sink listened on loopback only
        assert proc.grpc_listeners == [LOOPBACK_V4]


def test_web_mode_refuses_a_taken_port(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_popen(*a: Any, **k: Any) -> None:
        raise AssertionError("the viewer must not start")

    monkeypatch.setattr(viz.subprocess, "Popen", no_popen)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(RuntimeError, match=f"web viewer port 127.0.0.1:{port} is not available"):
            viz.show_sample(make_sample(), store_name=STORE, mode="web", web_port=port, grpc_port=free_port())


@pytest.mark.skipif(
    not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net/tcp to see bound addresses"
)
def test_web_mode_real_servers_listen_on_loopback_only_and_stop_on_ctrl_c(tmp_path: Path) -> None:
    web, grpc = free_port(), free_port()
    script = textwrap.dedent(
        f"""
        import signal, sys
        # as in a terminal: a run started in the background by a non-interactive shell (nohup,
        # `cmd &`) inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.path.insert(0, {str(REPO / "tests")!r})
        from test_viz import make_sample
        from gkdata import viz
        viz.show_sample(make_sample(), store_name="web", mode="web", web_port={web}, grpc_port={grpc})
        print("returned")
        """
    )
    log = tmp_path / "web.log"
    with log.open("w") as fh:
        # own session: SIGINT reaches only this child, which must stop its viewer by itself
        child = subprocess.Popen(
            [sys.executable, "-c", script],
            cwd=REPO,
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (listeners(web) and listeners(grpc)):
            assert child.poll() is None, log.read_text()
            time.sleep(0.1)
        assert listeners(web) == [LOOPBACK_V4], log.read_text()
        assert listeners(grpc) == [LOOPBACK_V4], log.read_text()
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as resp:
            assert resp.status == 200
            assert b"<html" in resp.read(4096).lower()
        child.send_signal(signal.SIGINT)
        try:
            rc = child.wait(timeout=30)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"still running 30 s after SIGINT; its output:\n{log.read_text()}") from None
        assert rc == 0, log.read_text()
        assert "returned" in log.read_text()
        assert (
            "http://127.0.0.1:%d/?url=rerun%%2Bhttp%%3A%%2F%%2F127.0.0.1%%3A%d" % (web, grpc)
            in log.read_text()
        )
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and listeners(web):
            time.sleep(0.1)
        assert listeners(web) == [] and listeners(grpc) == []
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()


# --------------------------------------------------------------------------------------------
# a real Jacquard sample
# --------------------------------------------------------------------------------------------


def test_real_jacquard_sample_saves_one_strip_per_grasp(samples: Path, tmp_path: Path) -> None:
    from gkdata.readers import JacquardReader

    r = JacquardReader(str(samples / "jacquard"))
    refs, _ = r.discover()
    s = r.read(refs[0])
    assert s.grasps is not None and len(s.grasps) > 0
    rows = save(s, tmp_path, "jacquard.rrd")
    paths = viz.layout_paths(STORE, s.key)
    strips = np.asarray(rows[paths["grasps"]]["LineStrips2D:strips"], dtype=np.float32)
    assert strips.shape == (len(s.grasps), 5, 2)
    np.testing.assert_array_equal(strips[:, :4], grasps_to_corners(s.grasps))
    lm = np.asarray(rows[paths["lm"]]["Points2D:positions"])
    rm = np.asarray(rows[paths["rm"]]["Points2D:positions"])
    assert len(lm) == len(s.grasps) and np.all(lm[:, 0] <= rm[:, 0])
    assert sample_entities(rows) == {p for n, p in paths.items() if n != "neg_grasps"} | {STORE}
    h, w = s.rgb.shape[:2]
    assert (
        rows[paths["rgb"]]["Image:format"][0]["width"],
        rows[paths["rgb"]]["Image:format"][0]["height"],
    ) == (w, h)
