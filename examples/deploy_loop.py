"""Capture -> predict -> pose with a model from `gknet export`: torch, numpy and OpenCV only.

    python examples/deploy_loop.py MODEL CAMERA.json RGB DEPTH.npy [RGB DEPTH.npy ...]

CAMERA.json is {"fx", "fy", "cx", "cy"} (an undistorted image). Each frame prints one JSON line:
the grasps (cx, cy, w, h, theta) in image pixels, best first, and each one's pose in the camera
frame (x right, y down, z forward, metres): position, rotation (columns: closing x, y, approach z),
opening. Swap the frame loop for your camera driver; tests/test_deploy.py runs this file.
"""

import json
import math
import sys

import cv2
import numpy as np
import torch


def preprocess(rgb, depth, m):  # RG-D image -> normalised (1, 3, S, S) tensor; letterbox matrix
    S, opt = m["input_size"], m["depth"]
    step = max(1, int(math.sqrt(depth.size / opt["sample_pixels"])))  # quantiles on a grid of pixels
    sub = depth[::step, ::step]
    v = np.sort(sub[np.isfinite(sub)])
    lo, hi = opt["fixed_range"] or (
        v[int(opt["clip"] * (v.size - 1))],
        v[math.ceil((1 - opt["clip"]) * (v.size - 1))],
    )
    a = 255.0 / (hi - lo) if hi > lo else 0.0
    blue = cv2.convertScaleAbs(cv2.max(depth, float(lo)), alpha=a, beta=-lo * a)
    blue[~np.isfinite(depth)] = opt["fill"]
    img = np.dstack([rgb[:, :, 0], rgb[:, :, 1], blue])
    h, w = depth.shape
    s = min(S / w, S / h)
    mat = np.array([[s, 0, (S - s * w) / 2], [0, s, (S - s * h) / 2]])
    k = int(1 / s + 1e-9)
    if m["antialias"] and k >= 2:  # integer area reduction first, then a blur for the rest
        img = cv2.resize(img, (w // k, h // k), interpolation=cv2.INTER_AREA)
        fx, fy = w / (w // k), h / (h // k)
        mat = mat @ np.array([[fx, 0, 0.5 * fx - 0.5], [0, fy, 0.5 * fy - 0.5], [0, 0, 1]])
    s2 = math.sqrt(abs(np.linalg.det(mat[:, :2])))
    if m["antialias"] and s2 < 1 - 1e-6:
        img = cv2.GaussianBlur(
            img, (0, 0), sigmaX=(1 / s2 - 1) / 2, sigmaY=(1 / s2 - 1) / 2, borderType=cv2.BORDER_REFLECT
        )
    img = cv2.warpAffine(img, mat, (S, S), flags=cv2.INTER_LINEAR, borderValue=(0, 0, m["depth_border"]))
    order = {"RGD": (0, 1, 2), "DGR": (2, 1, 0)}[m["channels"]]
    lut = ((np.arange(256) / 255.0)[None] - np.array(m["mean"])[:, None]) / np.array(m["std"])[:, None]
    x = np.stack([lut[c].astype(np.float32)[img[:, :, src]] for c, src in enumerate(order)])
    return torch.from_numpy(x)[None], s, (S - s * w) / 2, (S - s * h) / 2


def distinct(g, stride=4):  # indices of the first grasp of each (lm cell, rm cell) pair, best first
    u = np.stack([np.cos(g[:, 4]), np.sin(g[:, 4])], 1) * g[:, 2:3] / 2
    cells = np.floor(np.concatenate([g[:, :2] - u, g[:, :2] + u], 1) / stride).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return np.sort(first)


def pose(g, depth, cam):  # level top surface between the fingers, camera approach
    c, u = np.array(g[:2]), np.array([math.cos(g[4]), math.sin(g[4])])
    v = np.array([-u[1], u[0]])
    pts = [
        c + a * g[2] * u + b * g[3] * v
        for a in np.linspace(-15 / 32, 15 / 32, 16)
        for b in np.linspace(-11 / 24, 11 / 24, 12)
    ] + [c]
    z = [
        depth[int(round(p[1])), int(round(p[0]))]
        for p in pts
        if 0 <= round(p[0]) < depth.shape[1] and 0 <= round(p[1]) < depth.shape[0]
    ]
    z = np.array([d for d in z if np.isfinite(d) and d > 0])
    if z.size == 0 or not (-0.5 <= c[0] < depth.shape[1] - 0.5 and -0.5 <= c[1] < depth.shape[0] - 0.5):
        return None
    top = float(np.median(z[z <= np.percentile(z, 5) + 0.01]))
    ends = [c - g[2] / 2 * u, c + g[2] / 2 * u]
    lm, rm = [
        np.array([(p[0] - cam["cx"]) * top / cam["fx"], (p[1] - cam["cy"]) * top / cam["fy"], top])
        for p in ends
    ]
    x = (rm - lm) / np.linalg.norm(rm - lm)
    rot = np.stack([x, np.cross([0.0, 0.0, 1.0], x), [0.0, 0.0, 1.0]], 1)
    return {
        "position": ((lm + rm) / 2).tolist(),
        "rotation": rot.tolist(),
        "opening_m": float(np.linalg.norm(rm - lm)),
    }


def main(model_path, camera_path, *frames):
    meta = {"gknet.json": ""}
    # a --format export file: model = torch.export.load(model_path, extra_files=meta).module()
    model = torch.jit.load(model_path, _extra_files=meta)
    meta, cam = json.loads(meta["gknet.json"]), json.load(open(camera_path))
    for rgb_path, depth_path in zip(frames[::2], frames[1::2]):  # the "capture"
        rgb = cv2.cvtColor(cv2.imread(rgb_path), cv2.COLOR_BGR2RGB)
        depth = np.load(depth_path).astype(np.float32)
        depth[~(depth > 0)] = np.nan
        x, s, tx, ty = preprocess(rgb, depth, meta)
        with torch.no_grad():
            grasps, scores = model(x)
        ok = torch.isfinite(scores[0])
        g = grasps[0][ok].double().numpy()
        keep = distinct(g)  # one grasp per (lm cell, rm cell) pair, the best-scored, as gknet predict
        g = g[keep]
        # input pixels -> image pixels (theta keeps under a uniform scale)
        g = np.stack([(g[:, 0] - tx) / s, (g[:, 1] - ty) / s, g[:, 2] / s, g[:, 3] / s, g[:, 4]], 1)
        out = {
            "grasps": g.tolist(),
            "scores": scores[0][ok][torch.from_numpy(keep)].tolist(),
            "poses": [pose(r, depth, cam) for r in g],
        }
        print(json.dumps(out))


if __name__ == "__main__":
    main(*sys.argv[1:])
