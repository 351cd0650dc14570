"""A .tar.gz is indexed in bounded memory whatever its members' inflated size
(gkdata.readers.archive): the inflater checkpoints are capped in number (every other one dropped
and the spacing doubled beyond the cap) and hold zlib's state only, never unconsumed input.

The archives are built here without compressing gigabytes: one deflate segment of 1 MiB of zeros,
ended by a full flush (so that it depends on nothing before it), repeated, between a gzip header
and trailer whose CRC-32 and size are computed over the bytes the stream stands for."""

from __future__ import annotations

import json
import random
import struct
import subprocess
import sys
import tarfile
import tracemalloc
import zlib
from pathlib import Path

import pytest

from gkdata.readers.archive import MAX_CHECKPOINTS, _Inflater

MIB = 1 << 20


def zero_stream_gzip(path: Path, parts: list[bytes | int]) -> int:
    """Write a gzip file of ``parts``: bytes as they are, an int ``n`` as n MiB of zeros (each MiB
    one repeated, precompressed deflate segment). Returns the inflated size."""
    c = zlib.compressobj(6, zlib.DEFLATED, -15)
    zero = bytes(MIB)
    crc, size = 0, 0
    with open(path, "wb") as f:
        f.write(b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\xff")  # gzip header: deflate, no name, mtime 0
        for part in parts:
            if isinstance(part, bytes):
                f.write(c.compress(part) + c.flush(zlib.Z_FULL_FLUSH))
                crc, size = zlib.crc32(part, crc), size + len(part)
                continue
            segment = c.compress(zero) + c.flush(zlib.Z_FULL_FLUSH)
            assert c.compress(zero) + c.flush(zlib.Z_FULL_FLUSH) == segment  # independent of what precedes
            for _ in range(part):
                f.write(segment)
                crc = zlib.crc32(zero, crc)
            size += part * MIB
        f.write(c.flush(zlib.Z_FINISH) + struct.pack("<II", crc, size & 0xFFFFFFFF))
    return size


def _read_all(inf: _Inflater) -> int:
    n = 0
    while block := inf.read(1 << 16):
        n += len(block)
    return n


def _markers(mib: int) -> tuple[list[bytes | int], dict[int, bytes]]:
    """A stream of ``mib`` MiB of zeros with a 17-byte marker after every 4 MiB: (parts, {offset: marker})."""
    parts: list[bytes | int] = []
    where: dict[int, bytes] = {}
    offset = 0
    for i in range(mib // 4):
        parts.append(4)
        offset += 4 * MIB
        marker = f"marker {i:09d}\n".encode()
        where[offset] = marker
        parts.append(marker)
        offset += len(marker)
    return parts, where


def test_checkpoints_and_memory_stay_constant_as_a_zero_member_grows(tmp_path: Path) -> None:
    """16 MiB and 64 MiB of zeros (about 16 and 64 KB of gzip) with a checkpoint spacing of
    64 KiB: unbounded, 256 and 1,024 checkpoints of 40 KB or more (10 and 40 MB); here at most the
    cap (4) each, the same traced peak within 256 KB, and random reads still exact."""
    peaks, counts = {}, {}
    for mib in (16, 64):
        parts, where = _markers(mib)
        path = tmp_path / f"z{mib}.gz"
        size = zero_stream_gzip(path, parts)
        inf = _Inflater(str(path), 1 << 16, max_checkpoints=4)
        tracemalloc.start()
        try:
            assert _read_all(inf) == size
            peaks[mib] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        counts[mib] = len(inf._checkpoints)
        # no checkpoint keeps compressed input it has not consumed (a copy of zlib's object would)
        assert all(state is None or state.unconsumed_tail == b"" for _, _, state in inf._checkpoints)
        offsets = random.Random(mib).sample(list(where), 4)
        for off in offsets:  # backwards and forwards, from the thinned checkpoints
            assert inf.seek(off) == off and inf.read(len(where[off])) == where[off]
            assert inf.seek(off - 5) == off - 5 and inf.read(5) == bytes(5)
        inf.close()
    assert 1 < counts[16] <= 4 and 1 < counts[64] <= 4, counts
    assert peaks[64] < peaks[16] + 256 * 1024 and peaks[64] < 2 * MIB, peaks


def test_thinned_checkpoints_keep_random_access_exact(tmp_path: Path) -> None:
    """Mixed data (random and run-length stretches, two gzip members with zero padding between
    them) through a cap of 6 checkpoints: thinned several times, every read still exact."""
    rng = random.Random(5)
    raw = b"".join(
        rng.randbytes(rng.randint(1, 40_000))
        if rng.random() < 0.5
        else bytes([rng.randint(0, 3)]) * rng.randint(1, 200_000)
        for _ in range(60)
    )
    half = len(raw) // 2
    (tmp_path / "x.gz").write_bytes(gzip_compress(raw[:half]) + b"\0" * 100 + gzip_compress(raw[half:]))
    inf = _Inflater(str(tmp_path / "x.gz"), 1 << 14, max_checkpoints=6)
    assert inf.read() == raw
    assert len(inf._checkpoints) <= 6 and inf._spacing >= 1 << 17  # doubled at least 3 times
    starts = [cp[0] for cp in inf._checkpoints]
    assert starts[0] == 0 and starts == sorted(starts)
    for _ in range(150):
        off, n = rng.randint(0, len(raw)), rng.randint(0, 300_000)
        assert inf.seek(off) == off and inf.read(n) == raw[off : off + n]
    inf.close()
    with pytest.raises(ValueError, match="at least 2"):
        _Inflater(str(tmp_path / "x.gz"), 1 << 14, max_checkpoints=1)


def gzip_compress(data: bytes) -> bytes:
    import gzip

    return gzip.compress(data, mtime=0)


def _tar_with_a_zero_member(path: Path, gib: int) -> None:
    """A tar.gz: before.txt, zeros.bin (``gib`` GiB of zeros), after.txt."""

    def header(name: str, size: int) -> bytes:
        info = tarfile.TarInfo(name)
        info.size, info.mode = size, 0o644
        return info.tobuf(format=tarfile.PAX_FORMAT)

    def padded(data: bytes) -> bytes:
        return data + bytes(-len(data) % 512)

    zero_stream_gzip(
        path,
        [
            header("before.txt", 5) + padded(b"hello") + header("zeros.bin", gib << 30),
            gib << 10,
            header("after.txt", 5) + padded(b"world") + bytes(10240),
        ],
    )


CHILD = """
import json, resource, sys
from gkdata.readers.archive import open_member, tar_index
idx = tar_index(sys.argv[1])
with open_member(sys.argv[1], "after.txt") as f:
    after = f.read()
with open_member(sys.argv[1], "before.txt") as f:
    before = f.read()
with open_member(sys.argv[1], "zeros.bin") as f:
    zeros = f.read(1 << 20)
def peak_kb():
    # VmHWM: this process's own peak (ru_maxrss survives execve on Linux: it would count the
    # forked copy of a large parent, such as a pytest that has imported the whole suite)
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"maxrss_kb": peak_kb(), "ok": after == b"world"
    and before == b"hello" and zeros == bytes(1 << 20), "checkpoints": len(idx._inflater._checkpoints),
    "members": sorted(idx.members)}))
"""


@pytest.mark.slow
def test_an_8_gib_member_of_zeros_is_indexed_in_bounded_memory(tmp_path: Path) -> None:
    """Issue 25: an 8 GiB member of zeros (8 MB of gzip) took 761 MB-1.4 GB to index (~90+ MB per
    inflated GiB). Now the whole process, interpreter included, stays under 120 MB (measured ~58
    MB for 8 and for 16 GiB; the interpreter with gkdata imported is ~14 MB)."""
    path = tmp_path / "zeros8.tar.gz"
    _tar_with_a_zero_member(path, 8)
    res = subprocess.run(
        [sys.executable, "-c", CHILD, str(path)], capture_output=True, text=True, timeout=1800
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["ok"] and out["members"] == ["after.txt", "before.txt", "zeros.bin"]
    assert out["checkpoints"] <= MAX_CHECKPOINTS and out["maxrss_kb"] < 120 * 1024, out
