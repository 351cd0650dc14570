"""Small generated datasets in the real on-disk formats, with their ground truth, for tests.

Each writer returns the truth it wrote (keys, grasps in CONVENTIONS form, depth in metres...) so
that tests can compare what the readers and the store give back.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from gkdata.geometry import grasps_to_corners, normalize_angle

PCD_HEADER = (
    "# .PCD v.7 - Point Cloud Data file format\n"
    "VERSION .7\n"
    "FIELDS x y z rgb index\n"
    "SIZE 4 4 4 4 4\n"
    "TYPE F F F F U\n"
    "COUNT 1 1 1 1 1\n"
    "WIDTH {n}\n"
    "HEIGHT 1\n"
    "VIEWPOINT 0 0 0 1 0 0 0\n"
    "POINTS {n}\n"
    "DATA ascii\n"
)


@dataclass
class Truth:
    """What a factory wrote, per key."""

    grasps: dict[str, np.ndarray] = field(default_factory=dict)
    neg_grasps: dict[str, np.ndarray] = field(default_factory=dict)
    rgb: dict[str, np.ndarray] = field(default_factory=dict)
    depth: dict[str, np.ndarray] = field(default_factory=dict)
    stereo_depth: dict[str, np.ndarray] = field(default_factory=dict)
    mask: dict[str, np.ndarray] = field(default_factory=dict)
    object_id: dict[str, str | None] = field(default_factory=dict)

    @property
    def keys(self) -> list[str]:
        return sorted(self.grasps)


def random_grasps(rng: np.random.Generator, n: int, width: int, height: int) -> np.ndarray:
    g = np.empty((n, 5), np.float32)
    g[:, 0] = rng.uniform(0.3 * width, 0.7 * width, n)
    g[:, 1] = rng.uniform(0.3 * height, 0.7 * height, n)
    g[:, 2] = rng.uniform(15, 60, n)
    g[:, 3] = rng.uniform(8, 30, n)
    g[:, 4] = normalize_angle(rng.uniform(-np.pi, np.pi, n).astype(np.float32))
    return g


def corners_text(grasps: np.ndarray, rng: np.random.Generator, *, crlf: bool = True) -> str:
    """Cornell rectangle text: 4 corner lines per grasp, random winding, CRLF, trailing spaces."""
    lines = []
    for c in grasps_to_corners(grasps):
        if rng.random() < 0.5:  # reverse the winding but keep p0->p1 the opening edge
            c = c[[1, 0, 3, 2]]
        for j, (x, y) in enumerate(c):
            lines.append(f"{x:.3f} {y:.3f}" + (" " if j < 3 else ""))
    nl = "\r\n" if crlf else "\n"
    return nl.join(lines) + (nl if lines else "")


def pcd_text(depth_m: np.ndarray, rng: np.random.Generator) -> str:
    """A PCD v0.7 ASCII cloud whose points have the given Euclidean range (mm = depth * 1000)."""
    h, w = depth_m.shape
    idx = np.flatnonzero(np.isfinite(depth_m.reshape(-1)))
    r = depth_m.reshape(-1)[idx].astype(np.float64) * 1000.0
    d = rng.normal(size=(len(idx), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    xyz = d * r[:, None]
    rows = [f"{x:.6f} {y:.6f} {z:.6f} 4.2108e+06 {i}" for (x, y, z), i in zip(xyz, idx)]
    return PCD_HEADER.format(n=len(idx)) + "\n".join(rows) + "\n"


def write_cornell(root: Path, n: int = 4, *, seed: int = 0, pcd: bool = True, start: int = 100) -> Truth:
    """Cornell frames pcdNNNN in root/01: RGB, cpos, cneg, a point cloud (or none)."""
    rng = np.random.default_rng(seed)
    truth = Truth()
    folder = root / "01"
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        num = start + k
        key = f"pcd{num:04d}"
        rgb = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / f"{key}r.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        pos = random_grasps(rng, int(rng.integers(1, 6)), 640, 480)
        neg = random_grasps(rng, int(rng.integers(0, 4)), 640, 480)
        (folder / f"{key}cpos.txt").write_bytes(corners_text(pos, rng).encode())
        (folder / f"{key}cneg.txt").write_bytes(corners_text(neg, rng).encode())
        truth.rgb[key] = rgb
        truth.grasps[key] = pos
        truth.neg_grasps[key] = neg
        truth.object_id[key] = None
        if pcd:
            depth = np.full((480, 640), np.nan, np.float32)
            yy, xx = np.mgrid[100:300, 200:500]
            depth[yy, xx] = (0.6 + 0.001 * (xx - 200)).astype(np.float32)
            (folder / f"{key}.txt").write_text(pcd_text(depth, rng))
            truth.depth[key] = depth
    return truth


def write_jacquard(
    root: Path, objects: int = 2, views: int = 2, *, size: int = 128, seed: int = 0, smooth: bool = False
) -> Truth:
    """Jacquard images <n>_<id>_* in root/<id>/: RGB, mask, both depths, grasps with jaw repeats.

    ``smooth``: gradient images that compress like real ones (default: noise, the worst case).
    """
    rng = np.random.default_rng(seed)
    truth = Truth()
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    for o in range(objects):
        obj = f"{rng.integers(0, 2**62):016x}{o:016x}"[:32]
        folder = root / obj
        folder.mkdir(parents=True, exist_ok=True)
        for v in range(views):
            key = f"{v}_{obj}"
            mask = np.zeros((size, size), np.uint8)
            mask[size // 4 : 3 * size // 4, size // 3 : 2 * size // 3] = 1
            if smooth:
                rgb = np.stack([xx * 200, yy * 200, mask * 150.0 + 50], axis=2).astype(np.uint8)
                depth = (1.5 - 0.05 * mask - 0.01 * yy).astype(np.float32)
            else:
                rgb = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
                depth = rng.uniform(1.4, 1.6, (size, size)).astype(np.float32)
            stereo = depth.copy() if smooth else depth + rng.normal(0, 0.002, depth.shape).astype(np.float32)
            stereo[rng.random(depth.shape) < 0.05] = -1.0
            base = random_grasps(rng, int(rng.integers(2, 6)), size, size)
            lines, gs = [], []
            for g in base:
                theta_deg = float(np.degrees(g[4]))
                for jaw in rng.uniform(5, 30, int(rng.integers(1, 4))):
                    lines.append(f"{g[0]:.5f};{g[1]:.5f};{theta_deg:.4f};{g[2]:.1f};{jaw:.4f}")
                    gs.append(
                        (
                            float(f"{g[0]:.5f}"),
                            float(f"{g[1]:.5f}"),
                            float(f"{g[2]:.1f}"),
                            float(f"{jaw:.4f}"),
                            float(np.radians(float(f"{theta_deg:.4f}"))),
                        )
                    )
            g = np.asarray(gs, np.float32)
            g[:, 4] = normalize_angle(g[:, 4])
            p = folder / key
            cv2.imwrite(f"{p}_RGB.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            cv2.imwrite(f"{p}_mask.png", mask * 255)
            cv2.imwrite(f"{p}_perfect_depth.tiff", depth)
            cv2.imwrite(f"{p}_stereo_depth.tiff", stereo)
            Path(f"{p}_grasps.txt").write_bytes(("\r\n".join(lines) + "\r\n").encode())
            st = stereo.copy()
            st[st <= 0] = np.nan
            truth.rgb[key], truth.mask[key], truth.depth[key], truth.stereo_depth[key] = rgb, mask, depth, st
            truth.grasps[key] = g
            truth.object_id[key] = obj
    return truth
