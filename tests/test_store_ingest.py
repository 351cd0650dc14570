"""Ingest into the store and read back: content, layout, validation, workers, strict, resume."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest
from factories import write_cornell, write_jacquard

import gkdata
from gkdata.ingest import IngestError, IngestOptions, StrictError, ingest
from gkdata.schemas import load_schema, validate
from gkdata.store import StoreError, describe_store, validate_store


def _store_content(path: Path) -> dict:
    """Everything a store holds except timing and paths: for equality between runs."""
    s = gkdata.open_store(path)
    out = {
        "keys": s.keys,
        "source": s.source,
        "backgrounds": {n: s.background(n).tobytes() for n in s.background_names},
    }
    for smp in s:
        d = {}
        for name in ("rgb", "depth", "stereo_depth", "mask", "grasps", "neg_grasps"):
            a = getattr(smp, name)
            d[name] = None if a is None else (a.dtype.str, a.shape, np.nan_to_num(a, nan=-7).tobytes())
        d["meta"] = (
            smp.object_id,
            smp.background,
            [f.__dict__ for f in smp.files],
            [p.to_dict() for p in smp.problems],
        )
        out[smp.key] = d
    rep = dict(s.ingest_report)
    for k in ("seconds", "finished", "output", "workers", "bytes_out", "resumed_shards"):
        rep.pop(k, None)
    out["report"] = rep
    out["problems"] = [p.to_dict() for p in s.problems]
    return out


@pytest.fixture()
def jac(tmp_path: Path):
    src = tmp_path / "jac"
    return src, write_jacquard(src, 3, 3, seed=11)


def test_ingest_jacquard_content_matches_truth(jac, tmp_path: Path) -> None:
    src, truth = jac
    rep = ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5"), shard_size=2))
    assert rep["samples"] == rep["found"] == 9 and rep["skipped"] == 0 and rep["problems"] == 0
    assert rep["grasps"] == sum(len(g) for g in truth.grasps.values())
    assert validate(rep, load_schema("ingest-report")) == []
    s = gkdata.open_store(tmp_path / "j.h5")
    assert len(s) == 9 and s.keys == truth.keys and s.source == "jacquard"
    for i, key in enumerate(truth.keys):
        smp = s[key]
        assert s[i].key == key
        assert np.array_equal(smp.rgb, truth.rgb[key]) and np.array_equal(smp.mask, truth.mask[key])
        assert np.array_equal(smp.depth, truth.depth[key])
        assert np.array_equal(smp.stereo_depth, truth.stereo_depth[key], equal_nan=True)
        assert smp.grasps.dtype == np.float32 and smp.grasps.shape == truth.grasps[key].shape
        assert smp.object_id == truth.object_id[key] and smp.neg_grasps is None
    assert validate_store(tmp_path / "j.h5") == []
    assert not (tmp_path / "j.h5.partial").exists() and not (tmp_path / "j.h5.tmp").exists()


def test_store_is_plain_hdf5(jac, tmp_path: Path) -> None:
    """Readable with h5py + numpy alone: layout, dtypes and the default codec need no plugin."""
    src, truth = jac
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5")))
    key = truth.keys[0]
    with h5py.File(tmp_path / "j.h5", "r") as h:
        assert h.attrs["format"] == "gkdata-store" and h.attrs["format_version"] == "1.0"
        assert list(h["index/keys"].asstr()[()]) == truth.keys
        g = h["samples"][key]
        assert (
            g["rgb"].dtype == np.uint8
            and g["rgb"].compression == "gzip"
            and g["rgb"].chunks == g["rgb"].shape
        )
        assert g["depth"].dtype == np.float32 and g["depth"].shuffle
        assert np.array_equal(g["rgb"][()], truth.rgb[key])
        files = json.loads(g.attrs["files"])
        assert {f["role"] for f in files} == {"rgb", "mask", "depth", "stereo_depth", "grasps"}


def test_ingest_cornell_with_object_map_and_backgrounds(tmp_path: Path) -> None:
    src = tmp_path / "cor"
    truth = write_cornell(src, 3, seed=12)
    import cv2

    cv2.imwrite(str(src / "pcdb0001r.png"), np.full((480, 640, 3), 9, np.uint8))
    (src / "backgroundMapping.txt").write_text("pcd0100r.png pcdb0001r.png\r\npcd0101r.png pcdb0001r.png\r\n")
    omap = tmp_path / "objects.txt"
    omap.write_text("100 mug\n101 mug\n102 shoe\n")
    rep = ingest(IngestOptions("cornell", str(src), str(tmp_path / "c.h5"), object_map=str(omap)))
    assert rep["samples"] == 3 and rep["backgrounds"] == 1
    s = gkdata.open_store(tmp_path / "c.h5")
    assert [x.object_id for x in s] == ["mug", "mug", "shoe"]
    assert [x.background for x in s] == ["pcdb0001", "pcdb0001", None]
    assert s.background_names == ["pcdb0001"] and int(s.background("pcdb0001")[0, 0, 0]) == 9
    for key in truth.keys:
        d = s[key].depth
        assert np.array_equal(np.isnan(d), np.isnan(truth.depth[key]))
        assert s[key].neg_grasps.shape == truth.neg_grasps[key].shape
    assert validate_store(tmp_path / "c.h5") == []


def test_workers_give_the_same_store(jac, tmp_path: Path) -> None:
    src, _ = jac
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "a.h5"), shard_size=2))
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "b.h5"), shard_size=2, workers=2))
    assert _store_content(tmp_path / "a.h5") == _store_content(tmp_path / "b.h5")


def test_bad_sample_recorded_and_strict_fails(jac, tmp_path: Path) -> None:
    src, truth = jac
    key = truth.keys[4]
    (src / truth.object_id[key] / f"{key}_RGB.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    rep = ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5")))
    assert rep["samples"] == 8 and rep["skipped"] == 1 and rep["errors"] == 1
    assert rep["problems_by_kind"] == {"unreadable_image": 1}
    s = gkdata.open_store(tmp_path / "j.h5")
    assert key not in s and [p.key for p in s.problems] == [key]
    for shard_size in (32, 1):  # one shard: merged at the end; nine: assembled ahead by a second process
        with pytest.raises(StrictError, match="unreadable"):
            ingest(
                IngestOptions(
                    "jacquard",
                    str(src),
                    str(tmp_path / "strict.h5"),
                    strict=True,
                    workers=2,
                    shard_size=shard_size,
                )
            )
        assert not list(tmp_path.glob("strict.h5*"))  # no store, .partial, .tmp or .tmp-PID


def test_existing_output_and_mismatched_resume(jac, tmp_path: Path) -> None:
    src, _ = jac
    out = tmp_path / "j.h5"
    ingest(IngestOptions("jacquard", str(src), str(out)))
    with pytest.raises(IngestError, match="already exists"):
        ingest(IngestOptions("jacquard", str(src), str(out)))
    rep = ingest(IngestOptions("jacquard", str(src), str(out), overwrite=True, codec="gzip-4"))
    assert rep["codec"] == "gzip-4" and gkdata.open_store(out).h5.attrs["codec"] == "gzip-4"
    (tmp_path / "k.h5.partial").mkdir()
    (tmp_path / "k.h5.partial" / "job.json").write_text('{"job_version": 1, "keys_sha256": "another job"}')
    with pytest.raises(IngestError, match="different ingest job"):
        ingest(IngestOptions("jacquard", str(src), str(tmp_path / "k.h5"), resume=True))
    with pytest.raises(IngestError, match="no jacquard samples"):
        ingest(IngestOptions("jacquard", str(tmp_path / "k.h5.partial"), str(tmp_path / "z.h5")))
    # without --resume, the interrupted ingest's stage (no live holder) is removed and said (issue 25)
    rep = ingest(IngestOptions("jacquard", str(src), str(tmp_path / "k.h5")))
    assert "interrupted ingest" in rep["note"] and not (tmp_path / "k.h5.partial").exists()


def test_resume_keeps_committed_shards(jac, tmp_path: Path, monkeypatch) -> None:
    """A crash after some shards: resume redoes only the rest and gives the same content."""
    src, _ = jac
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "ref.h5"), shard_size=2))
    import gkdata.ingest.driver as ing

    real = ing.run_shard
    calls = []

    def crash_on_third(opts, index, refs, workdir, tick=None, committer=None, sink=None):
        calls.append(index)
        if len(calls) == 3:
            raise KeyboardInterrupt("simulated crash")
        return real(opts, index, refs, workdir, tick, committer, sink)

    monkeypatch.setattr(ing, "run_shard", crash_on_third)
    opts = IngestOptions("jacquard", str(src), str(tmp_path / "j.h5"), shard_size=2)
    with pytest.raises(KeyboardInterrupt):
        ingest(opts)
    assert not (tmp_path / "j.h5").exists()
    assert sorted(p.name for p in (tmp_path / "j.h5.partial").glob("shard-*")) == [
        "shard-000000.shard",
        "shard-000001.shard",
    ]
    monkeypatch.setattr(ing, "run_shard", real)
    rep = ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5"), shard_size=2, resume=True))
    assert rep["resumed_shards"] == 2
    assert _store_content(tmp_path / "j.h5") == _store_content(tmp_path / "ref.h5")
    again = ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5"), shard_size=2, resume=True))
    assert again["note"].startswith("already complete")


def test_the_same_job_without_resume_continues_the_stage(jac, tmp_path: Path, monkeypatch) -> None:
    """An interrupted ingest run again without --resume: its stage recorded the same job, so its
    committed shards are kept (nothing is lost) and the note says it was continued."""
    src, _ = jac
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "ref.h5"), shard_size=2))
    import gkdata.ingest.driver as ing

    real = ing.run_shard
    calls = []

    def crash_on_third(opts, index, refs, workdir, tick=None, committer=None, sink=None):
        calls.append(index)
        if len(calls) == 3:
            raise KeyboardInterrupt("simulated crash")
        return real(opts, index, refs, workdir, tick, committer, sink)

    monkeypatch.setattr(ing, "run_shard", crash_on_third)
    with pytest.raises(KeyboardInterrupt):
        ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5"), shard_size=2))
    monkeypatch.setattr(ing, "run_shard", real)
    rep = ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5"), shard_size=2))
    assert rep["resumed_shards"] == 2
    assert "continued" in rep["note"] and "2 committed shards" in rep["note"]
    assert _store_content(tmp_path / "j.h5") == _store_content(tmp_path / "ref.h5")


def test_shards_are_published_off_the_reading_thread(jac, tmp_path: Path, monkeypatch) -> None:
    """In-process ingest (jobs too small for the assembler process): each shard's fsync + rename
    runs in the commit thread while the next shard is read; every shard is published before the
    store is assembled; a failing publish fails the ingest and leaves no store."""
    import threading

    import gkdata.ingest.driver as gi
    from gkdata.store.shard import ShardWriter

    monkeypatch.setattr(gi, "ASSEMBLE_AHEAD_SHARDS", 10**9)
    src, _ = jac
    real = ShardWriter.publish
    seen = []

    def publish(self):
        seen.append((threading.current_thread().name, self.path.name))
        real(self)

    monkeypatch.setattr(ShardWriter, "publish", publish)
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5"), shard_size=2))
    assert sorted(n for _, n in seen) == [f"shard-{i:06d}.shard" for i in range(5)]
    assert all(t.startswith("gkdata-commit") for t, _ in seen)
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "ref.h5"), shard_size=2, workers=2))
    assert _store_content(tmp_path / "j.h5") == _store_content(tmp_path / "ref.h5")

    def broken(self):
        raise OSError(28, "No space left on device", str(self.tmp))

    import time

    import gkdata.ingest.driver as ing

    real_run, calls = ing.run_shard, []

    def slow_run(*a, **kw):  # give the commit thread time to fail before the next shard ends
        calls.append(a[1])
        time.sleep(0.3)
        return real_run(*a, **kw)

    monkeypatch.setattr(ShardWriter, "publish", broken)
    monkeypatch.setattr(ing, "run_shard", slow_run)
    with pytest.raises(OSError, match="No space left"):
        ingest(IngestOptions("jacquard", str(src), str(tmp_path / "k.h5"), shard_size=2))
    assert not (tmp_path / "k.h5").exists()
    assert len(calls) <= 3  # stopped at the next shard or the one after, not after all 5


def test_store_open_errors(tmp_path: Path, jac) -> None:
    with pytest.raises(StoreError, match="no such store"):
        gkdata.open_store(tmp_path / "none.h5")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(StoreError, match="not a readable HDF5"):
        gkdata.open_store(tmp_path / "junk.h5")
    src, _ = jac
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5")))
    with h5py.File(tmp_path / "j.h5", "a") as h:
        h.attrs["format_version"] = "2.0"
    with pytest.raises(StoreError, match="newer than this gkdata reads"):
        gkdata.open_store(tmp_path / "j.h5")
    assert any("format_version" in e for e in validate_store(tmp_path / "j.h5"))


def test_validate_catches_broken_store(jac, tmp_path: Path) -> None:
    src, truth = jac
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5")))
    with h5py.File(tmp_path / "j.h5", "a") as h:
        g = h["samples"][truth.keys[0]]
        del g["grasps"]
        g["grasps"] = np.array([[1, 2, 3, 4, 9.0]], np.float32)  # theta out of range
        del h["samples"][truth.keys[1]]["rgb"]
    errors = validate_store(tmp_path / "j.h5")
    assert any("theta" in e for e in errors) and any("rgb" in e for e in errors)
    doc = describe_store(tmp_path / "j.h5")
    assert doc["attrs"]["format"] == "gkdata-store"


def _read_in_child(store, key, q):
    q.put((key, int(store[key].grasps.shape[0])))


def test_store_handle_works_across_processes(jac, tmp_path: Path) -> None:
    """A pickled store (as a DataLoader worker gets it) opens its own file in the child."""
    src, truth = jac
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5")))
    s = gkdata.open_store(tmp_path / "j.h5")
    assert len(s) == 9  # the parent has an open handle
    s2 = pickle.loads(pickle.dumps(s))
    assert s2[truth.keys[0]].key == truth.keys[0]
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    procs = [ctx.Process(target=_read_in_child, args=(s, k, q)) for k in truth.keys[:3]]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
    got = dict(q.get(timeout=5) for _ in procs)
    assert got == {k: len(truth.grasps[k]) for k in truth.keys[:3]}


def test_the_store_package_loads_h5py_only_when_its_api_is_used() -> None:
    """The reading process of an ingest imports the shard writer (gkdata.store.shard) and never
    h5py; the store's names load their module (and h5py) on first use."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import gkdata.store, gkdata.store.shard, gkdata.ingest\n"
        "print('h5py' in sys.modules)\n"
        "from gkdata.store import Store\n"
        "print('h5py' in sys.modules, Store.__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True", "Store"]


def test_gkdata_imports_without_torch() -> None:
    import subprocess
    import sys

    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'torch' or name.startswith('torch.'):\n"
        "            raise ImportError('torch is blocked')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import gkdata, gkdata.store, gkdata.ingest, gkdata.readers, gkdata.geometry, gkdata.viz, gkdata.schemas, gkcli.gkdata_cli\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_fast_deflate_path_is_standard_hdf5(jac, tmp_path: Path, monkeypatch) -> None:
    """Chunks written by our shuffle + deflate path decode with HDF5's own filters, and the
    zlib fallback (no isal) writes stores with the same content."""
    from gkdata.store import deflate

    src, truth = jac
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "fast.h5")))
    monkeypatch.setattr(deflate, "_isal", None)
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "zlib.h5")))
    key = truth.keys[2]
    for name in ("fast.h5", "zlib.h5"):
        with h5py.File(tmp_path / name, "r") as h:
            g = h["samples"][key]
            assert np.array_equal(g["depth"][()], truth.depth[key])  # HDF5's filters, not ours
            assert np.array_equal(g["stereo_depth"][()], truth.stereo_depth[key], equal_nan=True)
            assert np.array_equal(g["mask"][()], truth.mask[key])
    assert _store_content(tmp_path / "fast.h5") == _store_content(tmp_path / "zlib.h5")


def test_shuffle_round_trip() -> None:
    from gkdata.store.deflate import shuffle, unshuffle

    a = np.arange(24, dtype=np.float32).reshape(4, 6) * 1.5
    b = shuffle(a)
    assert b[:6] == a.reshape(-1).view(np.uint8)[0::4][:6].tobytes()  # byte 0 of each element first
    assert np.array_equal(unshuffle(b, a.dtype, a.shape), a)
    m = np.array([[0, 1], [1, 0]], np.uint8)
    assert shuffle(m) == m.tobytes() and np.array_equal(unshuffle(shuffle(m), m.dtype, m.shape), m)


@pytest.mark.parametrize("codec", ["gzip-4", "png", "lz4", "zstd"])
def test_codecs_round_trip(jac, tmp_path: Path, codec: str) -> None:
    if codec in ("lz4", "zstd"):
        pytest.importorskip("hdf5plugin", reason="the opt-in codecs need hdf5plugin ('.[codecs]' extra)")
    src, _ = jac
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "ref.h5")))
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / f"{codec}.h5"), codec=codec))
    assert validate_store(tmp_path / f"{codec}.h5") == []
    a, b = _store_content(tmp_path / "ref.h5"), _store_content(tmp_path / f"{codec}.h5")
    a.pop("report"), b.pop("report")
    assert a == b
    # five shards: the assembler process compresses and stores; the same store, layout included
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / f"{codec}-fed.h5"), codec=codec, shard_size=2))
    c = _store_content(tmp_path / f"{codec}-fed.h5")
    c.pop("report")
    assert c == b and _layout(tmp_path / f"{codec}-fed.h5") == _layout(tmp_path / f"{codec}.h5")
    from gkdata.store.shard import prepare_array

    depth = gkdata.open_store(tmp_path / "ref.h5")[0].depth
    prepared = prepare_array("depth", depth, codec)  # what a shard holds: compressed, as the store
    assert prepared.kind == {"gzip-4": "chunk", "png": "chunk", "lz4": "filtered", "zstd": "filtered"}[codec]
    assert len(prepared.data) < depth.nbytes


@pytest.mark.parametrize("codec", ["lz4", "zstd"])
def test_plugin_codec_store_opens_with_gkdata_alone(jac, tmp_path: Path, codec: str) -> None:
    """A fresh process that imports only gkdata reads an lz4 / zstd store (open_store registers
    hdf5plugin's filters); without hdf5plugin it gets a StoreError naming the file and the fix,
    not HDF5's "can't open directory /usr/local/lib/plugin"."""
    import subprocess
    import sys

    pytest.importorskip("hdf5plugin", reason="the opt-in codecs need hdf5plugin ('.[codecs]' extra)")
    src, _ = jac
    path = tmp_path / f"{codec}.h5"
    ingest(IngestOptions("jacquard", str(src), str(path), codec=codec))
    ref = gkdata.open_store(path)[1]
    code = (
        "import sys, json, gkdata\n"
        "s = gkdata.open_store(sys.argv[1])[1]\n"
        "print(json.dumps([float(s.rgb.astype('f8').sum()), float(s.mask.sum()), float(s.depth.sum())]))"
    )
    env = {k: v for k, v in os.environ.items() if k != "HDF5_PLUGIN_PATH"}
    run = subprocess.run(
        [sys.executable, "-c", code, str(path)], capture_output=True, text=True, env=env, timeout=120
    )
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout) == [
        float(ref.rgb.astype("f8").sum()),
        float(ref.mask.sum()),
        float(ref.depth.sum()),
    ]
    # a pickled Store, as a spawned DataLoader worker receives it (no open_store in that process)
    spawned = (
        "import sys, json, pickle\n"
        "s = pickle.loads(bytes.fromhex(sys.argv[2]))[1]\n"
        "print(json.dumps([float(s.rgb.astype('f8').sum()), float(s.mask.sum()), float(s.depth.sum())]))"
    )
    run = subprocess.run(
        [sys.executable, "-c", spawned, str(path), pickle.dumps(gkdata.open_store(path)).hex()],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout) == [
        float(ref.rgb.astype("f8").sum()),
        float(ref.mask.sum()),
        float(ref.depth.sum()),
    ]
    blocked = "import sys; sys.modules['hdf5plugin'] = None\n" + code
    run = subprocess.run(
        [sys.executable, "-c", blocked, str(path)], capture_output=True, text=True, env=env, timeout=120
    )
    assert run.returncode == 1
    assert (
        f"gkdata.store.StoreError: {path}: its arrays are compressed with the {codec!r} codec" in run.stderr
    )
    assert "pip install 'gkdata-gknet[codecs]'" in run.stderr


def test_unexpected_reader_error_is_recorded_not_fatal(jac, tmp_path: Path, monkeypatch) -> None:
    from gkdata.readers.jacquard import JacquardReader

    src, truth = jac
    real = JacquardReader.read
    bad = truth.keys[1]

    def flaky(self, ref):
        if ref.key == bad:
            raise ZeroDivisionError("boom")
        return real(self, ref)

    monkeypatch.setattr(JacquardReader, "read", flaky)
    rep = ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5")))
    assert rep["samples"] == 8 and rep["problems_by_kind"] == {"internal_error": 1}
    p = gkdata.open_store(tmp_path / "j.h5").problems[0]
    assert (
        p.key == bad and "ZeroDivisionError while reading: boom" in p.message and p.file.endswith("_RGB.png")
    )


def test_store_builder_copies_adds_and_is_atomic(jac, tmp_path: Path) -> None:
    from gkdata.store import StoreBuilder, read_derived

    src, truth = jac
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5")))
    s = gkdata.open_store(tmp_path / "j.h5")
    k0, k1 = truth.keys[:2]
    with StoreBuilder(tmp_path / "b.h5", source="ajd") as b:
        b.copy_sample(s, k0, extra={"ratio": 0.9, "decision": "keep"})
        smp = s[k1]
        for name in ("rgb", "depth", "stereo_depth", "mask"):
            setattr(smp, name, getattr(smp, name)[::2, ::2].copy())
        b.add_sample(smp, extra={"ratio": 0.5})
        b.set_derived("example", {"ratio": np.array([0.9, 0.5])}, {"params": {"keep_above": 0.8}})
        with pytest.raises(StoreError, match="added twice"):
            b.add_sample(smp)
        b.set_report({"finished": "2026-12-13T00:00:00+00:00"})
    t = gkdata.open_store(tmp_path / "b.h5")
    assert t.keys == [k0, k1] and t.source == "ajd"
    assert np.array_equal(t[k0].rgb, truth.rgb[k0]) and t[k1].rgb.shape == (64, 64, 3)
    assert t.extra(k0) == {"ratio": 0.9, "decision": "keep"} and t.extra(k1) == {"ratio": 0.5}
    assert read_derived(t, "example")[1] == {"params": {"keep_above": 0.8}}
    assert validate_store(tmp_path / "b.h5") == []
    with pytest.raises(RuntimeError):
        with StoreBuilder(tmp_path / "c.h5", source="ajd") as b:
            b.copy_sample(s, k0)
            raise RuntimeError("crash while building")
    assert not (tmp_path / "c.h5").exists() and not (tmp_path / "c.h5.tmp").exists()


def _layout(path: Path) -> dict:
    """Every sample dataset's storage (dtype, shape, chunks, filters, attributes) and group attributes."""
    out = {}
    with h5py.File(path, "r") as h:
        for key, g in h["samples"].items():
            out[key] = {
                "attrs": dict(g.attrs),
                **{
                    n: (
                        d.dtype.str,
                        d.shape,
                        d.chunks,
                        d.compression,
                        d.compression_opts,
                        d.shuffle,
                        dict(d.attrs).get("encoding"),
                    )
                    for n, d in g.items()
                },
            }
    return out


def test_store_assembled_ahead_equals_the_merge_at_the_end(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Jobs of ASSEMBLE_AHEAD_SHARDS shards or more build the store in a second process while
    reading: fed by the one reading process (through shared memory, or inside the messages where
    there is no memfd), or storing the shards that worker processes commit. Each way gives the
    same store, layout included, as the in-process merge at the end, for a Cornell tree with
    backgrounds and problems too, and leaves no temporary file. Fed, the reading process neither
    compresses nor opens an HDF5 file."""
    import os

    import gkdata.ingest.driver as gi
    import gkdata.store.shard as gs
    from gkdata.synth import SynthOptions, synth_dataset

    src = tmp_path / "cor"
    synth_dataset(
        SynthOptions("cornell", 5, str(src), seed=5)
    )  # backgrounds, a NaN rectangle, an empty cneg file
    stores, layouts = {}, {}
    for mode, threshold, workers in (("fed", 1, 1), ("inline", 1, 1), ("polled", 1, 2), ("merge", 10**9, 1)):
        with monkeypatch.context() as m:
            m.setattr(gi, "ASSEMBLE_AHEAD_SHARDS", threshold)
            if mode == "inline" and hasattr(os, "memfd_create"):
                m.delattr(os, "memfd_create")
            if mode in ("fed", "inline"):

                def forbidden(*a, **kw):
                    raise AssertionError("the reading process compressed or opened an HDF5 file")

                m.setattr(gs, "prepare_array", forbidden)
                m.setattr(h5py, "File", forbidden)
            out = tmp_path / f"{mode}.h5"
            seen: list[tuple[str, int, int]] = []
            rep = ingest(
                IngestOptions("cornell", str(src), str(out), shard_size=1, workers=workers),
                progress=lambda *a: seen.append(a),  # noqa: B023 - called within this iteration
            )
        assert validate_store(out) == [] and rep["samples"] == 5
        assert ("assemble", 5, 5) in seen  # the progress bar ends full either way
        stores[mode], layouts[mode] = _store_content(out), _layout(out)
        assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(mode)) == [f"{mode}.h5"]
    for mode in ("fed", "inline", "polled"):
        assert stores[mode] == stores["merge"], mode
        assert layouts[mode] == layouts["merge"], mode
    assert len(stores["fed"]["backgrounds"]) == 2 and stores["fed"]["problems"]
    assert layouts["fed"]["pcd0100"]["rgb"][3:6] == ("gzip", 1, False)
    assert layouts["fed"]["pcd0100"]["depth"][3:6] == ("gzip", 1, True)


def test_fed_samples_of_growing_size(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Images of different sizes through one shared-memory slot: it grows when a sample needs
    more than it held so far, and the store equals the in-process merge."""
    import gkdata.ingest.driver as gi

    src = tmp_path / "jac"
    write_jacquard(src, 2, 2, size=48, seed=3)
    write_jacquard(src, 2, 2, size=96, seed=4)
    write_jacquard(src, 1, 2, size=160, seed=5)
    monkeypatch.setattr(gi, "FEED_SLOTS", 1)
    monkeypatch.setattr(gi, "ASSEMBLE_AHEAD_SHARDS", 1)
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "fed.h5"), shard_size=2))
    monkeypatch.setattr(gi, "ASSEMBLE_AHEAD_SHARDS", 10**9)
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "merge.h5"), shard_size=2))
    sizes = [smp.rgb.shape[0] for smp in gkdata.open_store(tmp_path / "fed.h5")]
    assert any(b > a for a, b in zip(sizes, sizes[1:])) and sorted(set(sizes)) == [48, 96, 160]
    assert _store_content(tmp_path / "fed.h5") == _store_content(tmp_path / "merge.h5")


def test_fed_slot_grows_within_a_sample(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """One slot: a small sample (RGB only), then one whose RGB still fits the old slot but whose
    depth does not (Cornell frames with and without depth): both sides remap, the store holds
    the arrays sent."""
    import gkdata.ingest.driver as gi
    from gkdata.sample import Sample

    monkeypatch.setattr(gi, "FEED_SLOTS", 1)
    work = tmp_path / "work"
    work.mkdir()
    rng = np.random.default_rng(0)
    small = Sample(
        "a",
        "cornell",
        rgb=rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
        grasps=np.ones((2, 5), np.float32),
    )
    big = Sample(
        "b",
        "cornell",
        rgb=rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
        depth=rng.random((64, 64), dtype=np.float32),
        grasps=np.zeros((0, 5), np.float32),
    )
    asm = gi._AheadAssembler(tmp_path / "s.h5", work, 1, "cornell", "gzip", feed=True)
    try:
        results = []
        for smp in (small, big):
            asm.send_sample(0, smp)
            results.append(
                {"key": smp.key, "status": "ok", "problems": [], "bytes_in": 0, "grasps": 0, "neg_grasps": 0}
            )
        asm.close_shard(0, results)
        asm.finish({"finished": ""}, [], [], lambda n: None)
        store = gkdata.open_store(asm.tmp)
        assert store.keys == ["a", "b"] and store["a"].depth is None
        for smp in (small, big):
            got = store[smp.key]
            assert np.array_equal(got.rgb, smp.rgb) and np.array_equal(got.grasps, smp.grasps)
        assert np.array_equal(store["b"].depth, big.depth)
        assert (work / "shard-000000.shard").exists()
    finally:
        asm.close()


def test_fed_assembler_error_is_reported(tmp_path: Path) -> None:
    """The assembler cannot write a shard (here its file name is taken by a folder; a full disk
    takes the same path): it exits 1, and the driver raises an IngestError that names the error;
    nothing is left at the store's temporary path."""
    import gkdata.ingest.driver as gi
    from gkdata.sample import Sample

    work = tmp_path / "work"
    work.mkdir()
    smp = Sample("a", "cornell", rgb=np.zeros((32, 32, 3), np.uint8), grasps=np.ones((1, 5), np.float32))
    asm = gi._AheadAssembler(tmp_path / "s.h5", work, 1, "cornell", "gzip", feed=True)
    (work / f"shard-000000.shard.tmp-{asm._proc.pid}").mkdir()
    try:
        with pytest.raises(IngestError, match=r"exit code 1\): IsADirectoryError"):
            for _ in range(20):  # the first sample kills it; a later send or the wait for a slot reports it
                asm.send_sample(0, smp)
        assert not asm.tmp.exists()
    finally:
        asm.close()


def test_fed_assembler_killed_then_resumed(jac, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The assembler process dies mid-run (the OOM killer, say): the ingest stops with a clear
    error and no store; --resume keeps the shards it had committed and gives the same store."""
    import os
    import signal
    import time

    import gkdata.ingest.driver as gi

    src, _ = jac
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "ref.h5"), shard_size=2))
    real, sent = gi._AheadAssembler.send_sample, []

    def send(self, index, sample):
        sent.append(index)
        if len(sent) == 7:  # three shards handed over and closed: wait for their commit, then kill
            deadline = time.monotonic() + 30
            while (
                len(list((tmp_path / "j.h5.partial").glob("shard-*.shard"))) < 3
                and time.monotonic() < deadline
            ):
                time.sleep(0.02)
            os.kill(self._proc.pid, signal.SIGKILL)
            self._proc.wait()
        return real(self, index, sample)

    monkeypatch.setattr(gi._AheadAssembler, "send_sample", send)
    with pytest.raises(IngestError, match=r"assembling the store failed \(exit code -9\)"):
        ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5"), shard_size=2))
    assert not (tmp_path / "j.h5").exists()
    assert sorted(p.name for p in (tmp_path / "j.h5.partial").glob("shard-*.shard")) == [
        f"shard-{i:06d}.shard" for i in range(3)
    ]
    monkeypatch.setattr(gi._AheadAssembler, "send_sample", real)
    rep = ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5"), shard_size=2, resume=True))
    assert rep["resumed_shards"] == 3
    assert _store_content(tmp_path / "j.h5") == _store_content(tmp_path / "ref.h5")
    assert not list(tmp_path.glob("j.h5.tmp-*"))


def test_resume_with_a_hole_stores_the_shards_in_order(
    jac, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Committed shards before, between and after the ones read again (as a killed 2-worker run
    leaves them): the fed assembler stores them from their files in shard order."""
    import shutil

    src, _ = jac
    ingest(IngestOptions("jacquard", str(src), str(tmp_path / "ref.h5"), shard_size=2))
    import gkdata.ingest.driver as ing

    real = ing.run_shard

    def crash_on_fifth(opts, index, refs, workdir, tick=None, committer=None, sink=None):
        if index == 4:
            raise KeyboardInterrupt("simulated crash")
        return real(opts, index, refs, workdir, tick, committer, sink)

    monkeypatch.setattr(ing, "run_shard", crash_on_fifth)
    with pytest.raises(KeyboardInterrupt):
        ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5"), shard_size=2))
    work = tmp_path / "j.h5.partial"
    assert sorted(p.name for p in work.glob("shard-*")) == [f"shard-{i:06d}.shard" for i in range(4)]
    (work / "shard-000001.shard").unlink()
    monkeypatch.setattr(ing, "run_shard", real)
    rep = ingest(IngestOptions("jacquard", str(src), str(tmp_path / "j.h5"), shard_size=2, resume=True))
    assert rep["resumed_shards"] == 3 and rep["samples"] == 9
    assert _store_content(tmp_path / "j.h5") == _store_content(tmp_path / "ref.h5")
    shutil.rmtree(tmp_path / "j.h5", ignore_errors=True)


def test_assembler_process_gives_up_when_its_driver_is_gone(tmp_path: Path) -> None:
    """An assembler orphaned by a killed driver (or whose stdin closes before the finish message)
    removes its file and exits 3; it never renames anything."""
    import subprocess
    import sys

    (tmp_path / "work").mkdir()
    for parent, stdin in ((1, subprocess.PIPE), (None, subprocess.PIPE)):
        tmp = tmp_path / "s.h5.tmp-1"
        cmd = [
            sys.executable,
            "-m",
            "gkdata.store.assembler",
            str(tmp),
            str(tmp_path / "work"),
            "3",
            "jacquard",
            "gzip",
            str(parent if parent is not None else __import__("os").getpid()),
        ]
        p = subprocess.Popen(cmd, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        if parent is None:
            p.stdin.close()  # the driver's end of the pipe goes away before any finish message
        assert p.wait(timeout=60) == 3
        assert not tmp.exists() and list((tmp_path / "work").iterdir()) == []
