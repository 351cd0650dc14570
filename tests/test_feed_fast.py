"""The fast paths of the training feed give exactly what the plain paths give.

Byte unshuffle (cv2.merge) against the numpy transpose; ``Store.read`` (partial reads, chunk
locations remembered after the first read) against ``store[key]``; heatmaps drawn into
caller-provided buffers against new ones; the depth scaling against the reference rule; batches
written into batch tensors (``GraspDataset.__getitems__`` + ``collate``) against stacked
per-item examples.
"""

from __future__ import annotations

import math
import pickle
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

from gkdata.ingest import IngestOptions, ingest
from gkdata.render import RenderSettings, render_targets, render_targets_loop
from gkdata.rgd import DepthOptions, depth_to_uint8, rgd_image
from gkdata.store import ARRAYS, deflate, open_store
from gkdata.synth import SynthOptions, synth_dataset
from gknet.data import (
    AugmentOptions,
    BadSampleWarning,
    GraspDataset,
    GraspTransform,
    collate,
    sample_rng,
)

# --------------------------------------------------------------------------------------------
# byte shuffle / deflate
# --------------------------------------------------------------------------------------------


def _unshuffle_reference(buf: bytes, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """The original numpy implementation: byte planes transposed back."""
    dtype = np.dtype(dtype)
    raw = np.frombuffer(buf, np.uint8)
    if dtype.itemsize == 1:
        return raw.view(dtype).reshape(shape).copy()
    return np.ascontiguousarray(raw.reshape(dtype.itemsize, -1).T).view(dtype).reshape(shape)


@pytest.mark.parametrize("dtype", ["<f4", ">f4", "<f8", "<f2", "<i2", "<u2", "<i4", "<i8", "u1", "<c8", "V3"])
@pytest.mark.parametrize(
    "shape", [(1,), (3,), (7, 5), (79, 5), (2, 3, 4), (257, 131), (512, 512), (0,), (0, 5)]
)
def test_unshuffle_equals_the_numpy_reference_bit_for_bit(dtype: str, shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(abs(hash((dtype, shape))) % 2**32)
    dt = np.dtype(dtype)
    a = rng.integers(0, 256, size=math.prod(shape) * dt.itemsize, dtype=np.uint8).view(dt).reshape(shape)
    buf = deflate.shuffle(a)
    got = deflate.unshuffle(buf, dt, shape)
    assert got.dtype == dt and got.shape == shape and got.flags.c_contiguous and got.flags.writeable
    assert got.tobytes() == a.tobytes() == _unshuffle_reference(buf, dt, shape).tobytes()
    if a.size:
        got.reshape(-1).view(np.uint8)[0] ^= 1  # writable, and not a view of the caller's buffer
        assert deflate.shuffle(a) == buf


def test_unshuffle_of_real_floats_with_nan_and_a_large_map() -> None:
    rng = np.random.default_rng(0)
    d = rng.uniform(0.5, 2.0, (1024, 1024)).astype(np.float32)
    d[rng.random(d.shape) < 0.05] = np.nan
    buf = deflate.shuffle(d)
    assert (
        deflate.unshuffle(buf, d.dtype, d.shape).tobytes()
        == d.tobytes()
        == _unshuffle_reference(buf, d.dtype, d.shape).tobytes()
    )
    with pytest.raises(ValueError, match="whole number"):
        deflate.unshuffle(buf[:-1], d.dtype, (d.size,))


@pytest.mark.parametrize("n", [0, 1, 1000, 1 << 20])
def test_decompress_with_a_size_hint_gives_the_stream(n: int) -> None:
    data = np.random.default_rng(n).integers(0, 8, n, dtype=np.uint8).tobytes()
    z = deflate.compress(data, 1)
    assert deflate.decompress(z) == deflate.decompress(z, n) == data == zlib.decompress(z)
    assert deflate.decompress(z, max(0, n // 2)) == data  # a wrong hint only costs time


# --------------------------------------------------------------------------------------------
# Store.read
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def jacquard_src(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("feed_fast")
    synth_dataset(
        SynthOptions("jacquard", 4, str(root / "src"), seed=5, size=128, views=1, defect_fraction=0.0)
    )
    return root / "src"


@pytest.fixture(scope="module")
def stores(jacquard_src: Path, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("feed_fast_stores")
    codecs = ["gzip", "gzip-9", "png"]
    try:
        import hdf5plugin  # noqa: F401

        codecs.append("lz4")
    except ImportError:
        pass
    out = {}
    for codec in codecs:
        ingest(IngestOptions("jacquard", str(jacquard_src), str(root / f"{codec}.h5"), codec=codec))
        out[codec] = root / f"{codec}.h5"
    return out


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("codec", ["gzip", "gzip-9", "png", "lz4"])
def test_partial_read_gives_exactly_the_arrays_of_the_sample(stores: dict[str, Path], codec: str) -> None:
    if codec not in stores:
        pytest.skip("lz4 needs hdf5plugin")
    full = open_store(stores[codec])
    samples = {k: full[k] for k in full.keys}
    full.close()
    st = open_store(stores[codec])
    for rounds in range(
        3
    ):  # first reads (through HDF5), then the remembered chunk locations, then after reopening
        if rounds == 2:
            st.close()
        for i, k in enumerate(st.keys):
            got = st.read(k, ARRAYS)
            assert list(got) == list(ARRAYS)
            for name in ARRAYS:
                assert _same(got[name], getattr(samples[k], name)), (codec, k, name)
                if got[name] is not None:
                    assert got[name].flags.writeable
            some = st.read(
                i, ("grasps", "rgb"), writeable=False
            )  # by index, in the order asked, read-only allowed
            assert (
                list(some) == ["grasps", "rgb"]
                and _same(some["rgb"], samples[k].rgb)
                and _same(some["grasps"], samples[k].grasps)
            )
            assert _same(st.read(k, "depth")["depth"], samples[k].depth)
            assert st.read(k, "neg_grasps") == {"neg_grasps": None}  # Jacquard has none
            assert _same(st[k].rgb, samples[k].rgb)
    with pytest.raises(ValueError, match="unknown sample arrays"):
        st.read(st.keys[0], ("rgb", "colour"))
    with pytest.raises(KeyError):
        st.read("no-such-key")
    with pytest.raises(IndexError):
        st.read(len(st))


def test_chunk_locations_are_remembered_only_for_plain_deflate_arrays(stores: dict[str, Path]) -> None:
    st = open_store(stores["gzip"])
    k = st.keys[1]
    st.read(k, ARRAYS)
    locs = st._handle.locations
    i = st.keys.index(k)
    table = {name: int(locs.table[i, j, 0]) for j, name in enumerate(ARRAYS)}
    assert (
        all(table[n] >= 0 for n in ("rgb", "depth", "stereo_depth", "mask", "grasps"))
        and table["neg_grasps"] == -2
    )
    png = open_store(stores["png"])
    png.read(k, ARRAYS)
    t = {name: int(png._handle.locations.table[png.keys.index(k), j, 0]) for j, name in enumerate(ARRAYS)}
    assert t["rgb"] == t["mask"] == -3 and t["depth"] >= 0  # PNG-encoded arrays keep going through HDF5
    # a copy pickled to a worker starts without the parent's handle or locations
    clone = pickle.loads(pickle.dumps(st))
    assert clone._handle is None and _same(clone.read(k, "depth")["depth"], st.read(k, "depth")["depth"])


# --------------------------------------------------------------------------------------------
# heatmaps into caller-provided buffers
# --------------------------------------------------------------------------------------------


def _grasps(n: int, seed: int, size: int = 128) -> np.ndarray:
    rng = np.random.default_rng(seed)
    g = np.column_stack(
        [
            rng.uniform(-10, size + 10, n),
            rng.uniform(-10, size + 10, n),
            rng.uniform(4, 60, n),
            rng.uniform(2, 30, n),
            rng.uniform(-np.pi / 2, np.pi / 2, n),
        ]
    ).astype(np.float32)
    g[: n // 4] = g[n // 2 : n // 2 + n // 4]  # repeated grasps: collisions
    return g


def _targets_equal(a, b) -> None:
    for name in (
        "lm",
        "rm",
        "ct",
        "lm_offset",
        "rm_offset",
        "ct_offset",
        "lm_index",
        "rm_index",
        "ct_index",
        "classes",
        "radius",
        "grasp_index",
        "kept",
    ):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
    assert (a.dropped_collision, a.dropped_outside, a.settings) == (
        b.dropped_collision,
        b.dropped_outside,
        b.settings,
    )


@pytest.mark.parametrize("radius", ["corrected", "legacy", "fixed:0", "fixed:3"])
@pytest.mark.parametrize("n", [0, 1, 40, 200])
def test_render_into_buffers_equals_render_into_new_arrays(radius: str, n: int) -> None:
    s = RenderSettings((128, 96), 18, 4, radius)
    g = _grasps(n, n + len(radius), 128)
    want = render_targets(g, s)
    C, (Wo, Ho) = s.num_classes, s.output_size
    rng = np.random.default_rng(1)
    dirty = (
        rng.random((C, Ho, Wo), dtype=np.float32),
        rng.random((C, Ho, Wo), dtype=np.float32),
        rng.random((1, Ho, Wo), dtype=np.float32),
    )
    got = render_targets(g, s, out=dirty)  # cleared first
    _targets_equal(got, want)
    assert got.lm is dirty[0] and got.rm is dirty[1] and got.ct is dirty[2]
    zero = {
        "lm": np.zeros((C, Ho, Wo), np.float32),
        "rm": np.zeros((C, Ho, Wo), np.float32),
        "ct": np.zeros((1, Ho, Wo), np.float32),
    }
    _targets_equal(render_targets(g, s, out=zero, clear=False), want)
    batch = torch.zeros(3, C, Ho, Wo)  # slots of a batch tensor, as GraspDataset.__getitems__ passes them
    ct = torch.zeros(3, 1, Ho, Wo)
    _targets_equal(
        render_targets(g, s, out=(batch[1].numpy(), batch[2].numpy(), ct[1].numpy()), clear=False), want
    )
    assert torch.equal(batch[1], torch.from_numpy(want.lm)) and torch.equal(
        batch[2], torch.from_numpy(want.rm)
    )
    assert not batch[0].any() and not ct[0].any() and not ct[2].any()
    if radius in ("fixed:0", "fixed:3"):
        _targets_equal(render_targets_loop(g, s), want)


def test_render_refuses_unusable_buffers() -> None:
    s = RenderSettings((64, 64), 18, 4)
    g = _grasps(5, 0, 64)
    ok = [
        np.zeros((18, 16, 16), np.float32),
        np.zeros((18, 16, 16), np.float32),
        np.zeros((1, 16, 16), np.float32),
    ]
    for bad in (
        np.zeros((18, 16, 16), np.float64),
        np.zeros((18, 16, 17), np.float32),
        np.zeros((18, 16, 32), np.float32)[:, :, ::2],
    ):
        with pytest.raises(ValueError, match="out lm"):
            render_targets(g, s, out=(bad, ok[1], ok[2]))
    ro = np.zeros((1, 16, 16), np.float32)
    ro.flags.writeable = False
    with pytest.raises(ValueError, match="out ct"):
        render_targets(g, s, out=(ok[0], ok[1], ro))
    with pytest.raises(ValueError, match="lm, rm, ct"):
        render_targets(g, s, out=ok[:2])


# --------------------------------------------------------------------------------------------
# depth scaling, RG-D, whitening
# --------------------------------------------------------------------------------------------


def _depth_reference(depth: np.ndarray, opts: DepthOptions) -> np.ndarray:
    """The original depth_to_uint8 (np.partition on both order statistics)."""
    import cv2

    d = np.asarray(depth, np.float32)
    invalid = ~np.isfinite(d)
    if opts.fixed_range is not None:
        lo, hi = float(opts.fixed_range[0]), float(opts.fixed_range[1])
    else:
        step = max(1, int(math.sqrt(d.size / opts.sample_pixels)))
        sub = d[::step, ::step]
        v = sub[np.isfinite(sub)]
        if v.size == 0:
            return np.full(d.shape, opts.fill, np.uint8)
        if opts.clip > 0:
            k1 = int(opts.clip * (v.size - 1))
            k2 = int(math.ceil((1 - opts.clip) * (v.size - 1)))
            p = np.partition(v, (k1, k2))
            lo, hi = float(p[k1]), float(p[k2])
        else:
            lo, hi = float(v.min()), float(v.max())
    if hi > lo:
        a = 255.0 / (hi - lo)
        out = cv2.convertScaleAbs(cv2.max(d, lo), alpha=a, beta=-lo * a)
    else:
        out = np.zeros(d.shape, np.uint8)
    if invalid.any():
        np.copyto(out, np.uint8(opts.fill), where=invalid)
    return out


@pytest.mark.parametrize(
    "opts",
    [
        DepthOptions(),
        DepthOptions(clip=0.0),
        DepthOptions(clip=0.2, fill=7, sample_pixels=100),
        DepthOptions(fixed_range=(1.0, 1.6)),
        DepthOptions(sample_pixels=1),
    ],
)
def test_depth_scaling_equals_the_reference(opts: DepthOptions) -> None:
    rng = np.random.default_rng(3)
    maps = [
        rng.uniform(1.2, 1.7, (97, 131)).astype(np.float32),
        np.full((8, 8), 1.5, np.float32),
        np.full((5, 6), np.nan, np.float32),
        np.full((1, 1), 2.0, np.float32),
        np.round(rng.uniform(1.2, 1.7, (300, 200)), 2).astype(np.float32),
    ]
    holes = rng.uniform(1.2, 1.7, (120, 90)).astype(np.float32)
    holes[rng.random(holes.shape) < 0.3] = np.nan
    holes[0, :5] = np.inf
    holes[1, :5] = -np.inf
    maps.append(holes)
    for d in maps:
        got, ref = depth_to_uint8(d, opts), _depth_reference(d, opts)
        assert got.shape == d.shape and got.dtype == np.uint8
        if ref.shape != d.shape:  # the reference's OpenCV call takes a 1 x 1 map for a scalar
            assert d.size == 1 and got[0, 0] == ref[0, 0]
            continue
        assert np.array_equal(got, ref)
        rgb = rng.integers(0, 256, d.shape + (3,), dtype=np.uint8)
        want = rgb.copy()
        want[:, :, 2] = ref
        assert np.array_equal(rgd_image(rgb, d, opts), want)


def test_transform_into_buffers_equals_the_plain_transform(stores: dict[str, Path]) -> None:
    st = open_store(stores["gzip"])
    tf = GraspTransform(
        input_size=96,
        num_classes=18,
        augment=True,
        aug=AugmentOptions(rotation=(-30, 30), flip=0.5),
        norm="paper-ajd",
        max_grasps=16,
    )
    for i, k in enumerate(st.keys):
        s = st[k]
        want = tf(s.rgb, s.depth, s.grasps, rng=sample_rng(0, 0, i))
        # the public pieces agree with the example
        m = want["matrix"].numpy()
        assert np.array_equal(tf.whiten(tf.rgd_input(s.rgb, s.depth, m)), want["input"].numpy())
        out = {
            "input": torch.full((3, 96, 96), 7.0),
            "lm": torch.ones(18, 24, 24),
            "rm": torch.ones(18, 24, 24),
            "ct": torch.ones(1, 24, 24),
        }
        got = tf(s.rgb, s.depth, s.grasps, rng=sample_rng(0, 0, i), out=out)
        assert list(got) == list(want)
        for name, v in want.items():
            if isinstance(v, torch.Tensor):
                assert v.dtype == got[name].dtype and torch.equal(v, got[name]), name
            else:
                assert v == got[name], name
        assert all(got[n] is out[n] for n in out)
        flat = np.empty((3, 96, 96), np.float32)
        assert tf.whiten(tf.rgd_input(s.rgb, s.depth, m), out=flat) is flat and np.array_equal(
            flat, want["input"].numpy()
        )
    clone = pickle.loads(pickle.dumps(tf))  # the per-thread work arrays stay behind
    s = st[st.keys[0]]
    assert torch.equal(
        clone(s.rgb, s.depth, s.grasps, rng=sample_rng(0, 0, 0))["input"],
        tf(s.rgb, s.depth, s.grasps, rng=sample_rng(0, 0, 0))["input"],
    )


# --------------------------------------------------------------------------------------------
# batches written into batch tensors
# --------------------------------------------------------------------------------------------


def _batches_equal(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for k in a:
        if isinstance(a[k], torch.Tensor):
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and torch.equal(a[k], b[k]), k
        elif k == "grasps":
            assert all(torch.equal(x, y) for x, y in zip(a[k], b[k])) and len(a[k]) == len(b[k])
        else:
            assert a[k] == b[k], k


def test_getitems_and_collate_equal_stacked_items(stores: dict[str, Path]) -> None:
    ds = GraspDataset(
        stores["gzip"],
        input_size=96,
        num_classes=18,
        augment=True,
        aug=AugmentOptions(rotation=(-30, 30)),
        seed=2,
        max_grasps=16,
    )
    items = [(1, 3), (1, 0), (1, 2)]
    exs = ds.__getitems__(items)
    plain = [ds[it] for it in items]
    for e, p in zip(exs, plain):
        _batches_equal(dict(e), dict(p))
    b = collate(exs)
    _batches_equal(b, collate(plain))
    for name in ("input", "lm", "rm", "ct"):  # handed out without a copy
        assert b[name].data_ptr() == exs[0][name].data_ptr() and b[name].shape[0] == 3
    assert b["lm_offset"].data_ptr() != exs[0]["lm_offset"].data_ptr()
    # a reordered, partial or edited list is stacked as usual
    _batches_equal(collate(exs[::-1]), collate(plain[::-1]))
    _batches_equal(collate(exs[:2]), collate(plain[:2]))
    edited = [dict(e) for e in exs]
    edited[1]["lm"] = torch.zeros_like(edited[1]["lm"])
    assert collate(edited)["lm"][1].sum() == 0 and collate(exs)["lm"][1].sum() == plain[1]["lm"].sum()
    ds.set_epoch(1)
    _batches_equal(collate(ds.__getitems__([3, 0])), collate([ds[3], ds[0]]))


def test_getitems_clears_what_a_failed_attempt_drew(
    stores: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    ds = GraspDataset(stores["gzip"], input_size=96, num_classes=18, augment=True, seed=4, max_grasps=16)
    calls = {"n": 0}
    whiten = GraspTransform.whiten

    def flaky(self, img, out=None):  # fails after the heatmaps of the first example are drawn
        calls["n"] += 1
        if calls["n"] == 1:
            raise ValueError("boom")
        return whiten(self, img, out)

    monkeypatch.setattr(GraspTransform, "whiten", flaky)
    with pytest.warns(BadSampleWarning, match="boom"):
        exs = ds.__getitems__([(0, 0), (0, 2)])
    monkeypatch.undo()
    assert [e["index"] for e in exs] == [1, 2]
    want = ds.load(1, epoch=0, attempt=1, rng_index=0)  # what replaced item 0
    for name in ("input", "lm", "rm", "ct", "mask", "matrix"):
        assert torch.equal(exs[0][name], want[name]), name
    assert torch.equal(collate(exs)["lm"][1], ds[(0, 2)]["lm"])
