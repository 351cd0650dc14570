"""Run the GKNet release's own Cornell dataset class on a gknet-cornell export and compare the
training targets it builds with ours (a local check, not a test: it needs a checkout of the release,
which never enters this tree).

    gkdata export STORE -o EXPORT --format gknet-cornell
    PYTHONPATH=REL:STUBS python tests/release_cornell_check.py --release-src REL EXPORT STORE

``REL`` is a checkout of ivalab/GraspKpNet (its ``gknet`` package must come first on the path, before
ours); ``STUBS`` a folder with a ``tqdm.py`` that passes the iterable through (``def tqdm(it, *a,
**k): return it``): ``cornell.py`` imports tqdm at its top but uses it only in its evaluation.
Nothing else is replaced. The release's class is built as its ``dataset_factory.get_dataset`` builds
it (``class Dataset(CORNELL, DbMCTDet_CornellDataset)``), with its ``dbmctdet_cornell`` options
(input 256, down ratio 4) and the train split's augmentation off (``not_rand_crop`` with scale =
shift = 0, no colour augmentation), so every split is deterministic. For every image of every split
file, each target it marks (``reg_mask``) is compared with our grasp: lm / rm / centre from
``*_tag`` + ``*_reg`` against our keypoints through the same letterbox, the angle of rm - lm against
our theta, the heatmap channel at lm against ``17 - c`` and its decoder angle ``10 (j + 1) - 90``
degrees counter-clockwise against our theta. Prints the counts and the largest differences; exit 1
when a target is missing, extra or in the wrong channel.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from types import SimpleNamespace


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--release-src", required=True, type=Path, help="the checkout of ivalab/GraspKpNet")
    ap.add_argument("export", help="the gknet-cornell export (the release's --dataset_dir)")
    ap.add_argument("store", help="the store it was exported from")
    args = ap.parse_args()

    import numpy as np

    import gknet.datasets.dataset.cornell as release_cornell
    from gknet.datasets.sample.dbmctdet_cornell import DbMCTDet_CornellDataset

    if not Path(release_cornell.__file__).resolve().is_relative_to(args.release_src.resolve()):
        sys.exit(
            f"gknet.datasets comes from {release_cornell.__file__}, not {args.release_src}: put it first"
        )
    from gkdata.export.gknet_coco import distinct_first
    from gkdata.geometry import angle_to_class, grasps_to_keypoints, letterbox_matrix
    from gkdata.splits import split_of
    from gkdata.store import open_store

    class Dataset(release_cornell.CORNELL, DbMCTDet_CornellDataset):
        pass

    opt = SimpleNamespace(
        data_dir=args.export, keep_res=False, pad=31, input_h=256, input_w=256, down_ratio=4,
        not_rand_crop=True, scale=0.0, shift=0.0, no_color_aug=True, mse_loss=False, hm_gauss=4,
    )  # fmt: skip
    store = open_store(args.store)
    split_of_key = {k: split_of(k, store.object_id(k)) for k in store.keys}
    side = 64  # the output map: 256 / 4
    n = {"images": 0, "targets": 0, "expected": 0, "wrong_channel": 0}
    worst = {"keypoint_px": 0.0, "centre_px": 0.0, "angle_rad": 0.0, "class_deg": 0.0}
    for split in ("train", "val", "test"):
        ds = Dataset(opt, split)
        if sorted(ds.images) != sorted(k for k, s in split_of_key.items() if s == split):
            sys.exit(f"ImageSets/{split}.txt does not list the store's {split} split")
        for i, key in enumerate(ds.images):
            ret = ds[i]
            smp = store[key]
            g = smp.grasps[distinct_first(smp.grasps)[0]][: ds.max_objs]
            h, w = smp.rgb.shape[:2]
            m = letterbox_matrix(
                (w, h), (side, side)
            )  # = its get_affine_transform(c, max(h, w), 0, [64, 64])
            lm, rm, ct = (p @ m[:, :2].T + m[:, 2] for p in grasps_to_keypoints(g))
            inside = ((lm >= 0) & (lm <= side - 1) & (rm >= 0) & (rm <= side - 1)).all(axis=1)
            mask = ret["reg_mask"].astype(bool)
            n["images"] += 1
            n["targets"] += int(mask.sum())
            n["expected"] += int(inside.sum())
            if not (np.array_equal(mask[: len(g)], inside) and not mask[len(g) :].any()):
                sys.exit(
                    f"{key}: the release marks targets {np.flatnonzero(mask)}, we expect {np.flatnonzero(inside)}"
                )
            cls = angle_to_class(g[:, 4], 18)
            for k in np.flatnonzero(mask):

                def point(name: str, k: int = k, ret: dict = ret) -> np.ndarray:
                    tag = int(ret[f"{name}_tag"][k])
                    return np.array([tag % side, tag // side], np.float64) + ret[f"{name}_reg"][k]

                rl, rr, rc = point("lm"), point("rm"), point("ct")
                worst["keypoint_px"] = max(
                    worst["keypoint_px"], float(np.abs(rl - lm[k]).max()), float(np.abs(rr - rm[k]).max())
                )
                worst["centre_px"] = max(worst["centre_px"], float(np.abs(rc - ct[k]).max()))
                theta = math.atan2(rr[1] - rl[1], rr[0] - rl[0])
                worst["angle_rad"] = max(
                    worst["angle_rad"], abs((theta - float(g[k, 4]) + math.pi / 2) % math.pi - math.pi / 2)
                )
                x, y = int(ret["lm_tag"][k] % side), int(ret["lm_tag"][k] // side)
                channels = np.flatnonzero(ret["lm"][:, y, x] == 1.0)
                if 17 - int(cls[k]) not in channels:
                    n["wrong_channel"] += 1
                    continue
                dec = -math.radians(10 * (17 - int(cls[k]) + 1) - 90)
                d = abs((dec - float(g[k, 4]) + math.pi / 2) % math.pi - math.pi / 2)
                worst["class_deg"] = max(worst["class_deg"], math.degrees(d))
    print(n)
    print(
        f"largest differences: lm / rm {worst['keypoint_px']:.3g} output px ({4 * worst['keypoint_px']:.3g} input px), "
        f"centre {worst['centre_px']:.3g} output px, angle {worst['angle_rad']:.3g} rad; "
        f"class channel's decoder angle within {worst['class_deg']:.3g} degrees of ours"
    )  # fmt: skip
    return 1 if n["wrong_channel"] or n["targets"] != n["expected"] else 0


if __name__ == "__main__":
    sys.exit(main())
