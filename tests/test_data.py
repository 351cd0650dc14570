"""gknet.data: the training feed (RG-D input, one affine for image and grasps, targets, loaders)."""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from gkdata.geometry import affine_grasps, grasps_to_keypoints, letterbox_matrix
from gkdata.ingest import IngestOptions, ingest
from gkdata.rgd import DepthOptions, depth_to_uint8
from gkdata.sample import Sample
from gkdata.splits import split_of
from gkdata.store import StoreBuilder, open_store
from gkdata.synth import SynthOptions, synth_dataset
from gknet.data import (
    AugmentOptions,
    BadSampleWarning,
    EpochSampler,
    GraspDataset,
    Normalization,
    SampleError,
    augment_matrix,
    collate,
    compute_normalization,
    make_loader,
    set_epoch,
)

SIZE = 128  # network input in these tests (source images are 256 px)
STRIDE = 4


@pytest.fixture(scope="module")
def synth_store(tmp_path_factory) -> Path:
    """12 synthetic Jacquard images of 12 objects, 256 px, ingested into a store."""
    root = tmp_path_factory.mktemp("data_synth")
    synth_dataset(
        SynthOptions("jacquard", 12, str(root / "src"), seed=11, size=256, views=1, defect_fraction=0.0)
    )
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "j.h5")))
    return root / "j.h5"


def build_store(path: Path, samples: list[Sample], source: str = "jacquard") -> Path:
    with StoreBuilder(path, source=source) as b:
        for s in samples:
            b.add_sample(s)
    return path


def dataset(path: Path, **kw) -> GraspDataset:
    kw.setdefault("input_size", SIZE)
    return GraspDataset(path, **kw)


def peak_points(item: dict, name: str) -> np.ndarray:
    """(K, 2) input-pixel keypoints of the kept grasps from a flat index + offset target."""
    k = int(item["mask"].sum())
    wo = SIZE // STRIDE
    idx = item[f"{name}_index"][:k].numpy()
    off = item[f"{name}_offset"][:k].numpy().astype(np.float64)
    return (np.stack([idx % wo, idx // wo], 1) + off) * STRIDE


# --------------------------------------------------------------------------------------------


def test_example_shapes_dtypes_and_values(synth_store: Path) -> None:
    ds = dataset(synth_store, num_classes=36, max_grasps=128)
    store = open_store(synth_store)
    i = next(j for j, k in enumerate(ds.keys) if len(store[k].grasps) > 0)
    x = ds[i]
    C, Ho = 36, SIZE // STRIDE
    assert x["input"].shape == (3, SIZE, SIZE) and x["input"].dtype == torch.float32
    assert x["lm"].shape == x["rm"].shape == (C, Ho, Ho) and x["ct"].shape == (1, Ho, Ho)
    assert x["lm"].dtype == torch.float32
    for n in ("lm_offset", "rm_offset", "ct_offset"):
        assert x[n].shape == (128, 2) and x[n].dtype == torch.float32
    for n in ("lm_index", "rm_index", "ct_index", "classes"):
        assert x[n].shape == (128,) and x[n].dtype == torch.int64
    assert x["mask"].dtype == torch.bool and int(x["mask"].sum()) == min(x["num_kept"], 128) > 0
    s = store[x["key"]]
    m = letterbox_matrix((256, 256), (SIZE, SIZE))
    assert x["matrix"].dtype == torch.float64 and np.array_equal(x["matrix"].numpy(), m)
    assert x["grasps"].dtype == torch.float32 and np.array_equal(
        x["grasps"].numpy(), affine_grasps(s.grasps, m)
    )
    # a kept grasp's lm peak is 1 in its class channel, and decodes back to its keypoint
    k = int(x["mask"].sum())
    lm_pts = peak_points(x, "lm")
    cls = x["classes"][:k].numpy()
    for j in range(k):
        px, py = int(x["lm_index"][j]) % Ho, int(x["lm_index"][j]) // Ho
        assert float(x["lm"][cls[j], py, px]) == 1.0
    lm_all, _, _ = grasps_to_keypoints(x["grasps"].numpy())
    assert min(np.abs(lm_all - lm_pts[0]).sum(1)) < 1e-3
    b = collate([ds[0], ds[1], ds[2]])
    assert b["input"].shape == (3, 3, SIZE, SIZE) and b["lm"].shape == (3, C, Ho, Ho)
    assert isinstance(b["grasps"], list) and len(b["grasps"]) == 3 and isinstance(b["key"], list)
    assert b["num_kept"].dtype == torch.int64 and b["matrix"].shape == (3, 2, 3)


def test_depth_lands_in_blue_scaled_to_0_255(tmp_path: Path) -> None:
    h = w = 64
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 10, 20, 200  # blue of the RGB image must not reach the input
    depth = np.tile(np.linspace(1.0, 2.0, w, dtype=np.float32), (h, 1))
    depth[5:9, 20:30] = np.nan
    depth[40, 40] = np.inf
    g = np.array([[32, 32, 20, 10, 0.0]], np.float32)
    path = build_store(
        tmp_path / "d.h5",
        [Sample(key="0_a", source="jacquard", rgb=rgb, depth=depth, grasps=g, object_id="a")],
    )
    x = (
        GraspDataset(path, input_size=64, depth=DepthOptions(clip=0.0))[0]["input"].numpy() * 255
    )  # norm None: v / 255
    assert np.allclose(x[0], 10, atol=1e-3) and np.allclose(x[1], 20, atol=1e-3)
    blue = np.rint(x[2]).astype(int)
    valid = np.isfinite(depth)
    expected = (depth - 1.0) / 1.0 * 255
    assert np.abs(blue[valid] - expected[valid]).max() <= 0.5 + 1e-3  # rounded to the nearest level
    assert blue[valid].min() == 0 and blue[valid].max() == 255  # nearest valid -> 0, farthest -> 255
    assert (blue[~valid] == 255).all()  # invalid -> fill (far)
    # the default robust range (0.5 % / 99.5 % quantiles) still spans 0..255, monotonically in depth
    xd = GraspDataset(path, input_size=64)[0]["input"].numpy()[2] * 255
    row = np.rint(xd[20])
    assert row[0] == 0 and row[-1] == 255 and (np.diff(row) >= 0).all()
    # fixed range: 1.5 m in a 1-3 m range is a quarter of the way
    fixed = depth_to_uint8(depth, DepthOptions(fixed_range=(1.0, 3.0)))
    assert (
        abs(int(fixed[0, 32]) - round((float(depth[0, 32]) - 1.0) / 2.0 * 255)) <= 1 and fixed[6, 25] == 255
    )
    assert (depth_to_uint8(np.full((4, 4), np.nan, np.float32)) == 255).all()
    assert (depth_to_uint8(np.full((4, 4), 1.5, np.float32)) == 0).all()


def test_identity_augmentation_gives_the_unaugmented_sample(synth_store: Path) -> None:
    plain = dataset(synth_store, augment=False)
    ident = dataset(synth_store, augment=True, aug=AugmentOptions.identity(), seed=3)
    assert np.array_equal(
        augment_matrix(np.random.default_rng(0), AugmentOptions.identity(), (SIZE, SIZE)), np.eye(3)[:2]
    )
    for i in (0, 5):
        a, b = plain[(0, i)], ident[(7, i)]
        assert a.keys() == b.keys()
        for k, v in a.items():
            if isinstance(v, torch.Tensor):
                assert torch.equal(v, b[k]), k
            else:
                assert v == b[k], k


def _dot_sample(key: str) -> tuple[Sample, np.ndarray]:
    """A black 96 px image with a red 5x5 dot at each grasp's lm and a green one at its rm."""
    g = np.array([[30, 30, 24, 10, 0.0], [60, 64, 20, 8, 0.0], [48, 48, 16, 8, -np.pi / 2]], np.float32)
    rgb = np.zeros((96, 96, 3), np.uint8)
    lm, rm, _ = grasps_to_keypoints(g)
    for p in lm:
        x, y = np.rint(p).astype(int)
        rgb[y - 2 : y + 3, x - 2 : x + 3, 0] = 255
    for p in rm:
        x, y = np.rint(p).astype(int)
        rgb[y - 2 : y + 3, x - 2 : x + 3, 1] = 255
    depth = np.full((96, 96), 1.5, np.float32)
    return Sample(key=key, source="jacquard", rgb=rgb, depth=depth, grasps=g, object_id=key), g


def test_rotation_moves_keypoint_targets_with_the_image(tmp_path: Path) -> None:
    s, g = _dot_sample("0_dots")
    path = build_store(tmp_path / "dots.h5", [s])
    ds = GraspDataset(
        path, input_size=96, augment=True, aug=AugmentOptions(scale=(1, 1), rotation=(40, 40), shift=0.0)
    )
    x = ds[0]
    m = x["matrix"].numpy()
    assert abs(math.degrees(math.atan2(m[1, 0], m[0, 0])) - 40) < 1e-9  # a 40 degree clockwise turn
    lm_src, rm_src, _ = grasps_to_keypoints(g)
    moved = {"red": lm_src @ m[:, :2].T + m[:, 2], "green": rm_src @ m[:, :2].T + m[:, 2]}
    k = int(x["mask"].sum())
    assert k == 3
    img = x["input"].numpy()  # norm None: v / 255
    wo = 96 // STRIDE
    for name in ("lm", "rm"):
        idx = x[f"{name}_index"][:k].numpy()
        pts = (np.stack([idx % wo, idx // wo], 1) + x[f"{name}_offset"][:k].numpy()) * STRIDE
        for p in pts:
            # the keypoint target is a mapped source keypoint (lm and rm may swap under a turn) ...
            d = {c: np.abs(q - p).sum(1).min() for c, q in moved.items()}
            colour = min(d, key=d.get)
            assert d[colour] < 1e-3
            # ... and the image content moved there too: the dot's colour under the keypoint pixel
            px, py = np.rint(p).astype(int)
            ch = 0 if colour == "red" else 1
            assert img[ch, py, px] > 0.99 and img[1 - ch, py, px] < 0.01
            # and the heatmap peak of that keypoint sits at floor(point / stride)
            heat = x[name][:, int(p[1] // STRIDE), int(p[0] // STRIDE)]
            assert float(heat.max()) == 1.0


@pytest.mark.parametrize("antialias", [True, False])
def test_downscaled_content_lands_where_the_matrix_says(tmp_path: Path, antialias: bool) -> None:
    # 203 px source -> 96 px input, zoom 0.9, 30 degrees: total scale ~0.43, the box + Gaussian path
    rgb = np.zeros((203, 203, 3), np.uint8)
    rgb[117:126, 59:68, 0] = 255  # a 9x9 dot centred on (63, 121)
    depth = np.full((203, 203), 1.0, np.float32)
    path = build_store(
        tmp_path / "big.h5",
        [
            Sample(
                key="0_b",
                source="jacquard",
                rgb=rgb,
                depth=depth,
                grasps=np.zeros((0, 5), np.float32),
                object_id="b",
            )
        ],
    )
    ds = GraspDataset(
        path,
        input_size=96,
        augment=True,
        aug=AugmentOptions(scale=(0.9, 0.9), rotation=(30, 30), shift=0.05),
        antialias=antialias,
    )
    x = ds[0]
    m = x["matrix"].numpy()
    red = x["input"][0].numpy().astype(np.float64)
    yy, xx = np.mgrid[0:96, 0:96]
    centroid = np.array([(red * xx).sum(), (red * yy).sum()]) / red.sum()
    assert np.abs(centroid - (m[:, :2] @ [63.0, 121.0] + m[:, 2])).max() < 0.2
    assert abs(red.sum() - 81 * abs(np.linalg.det(m[:, :2]))) < 0.1 * 81 * abs(
        np.linalg.det(m[:, :2])
    )  # the dot's mass scales with the area


def test_rotation_keeps_grasp_centres_on_the_warped_object_mask(synth_store: Path) -> None:
    ds = dataset(
        synth_store, augment=True, aug=AugmentOptions(scale=(0.8, 1.1), rotation=(-60, 60), shift=0.1), seed=1
    )
    store = open_store(synth_store)
    checked = 0
    for i in range(len(ds)):
        x = ds[i]
        s = store[x["key"]]
        k = int(x["mask"].sum())
        if k == 0:
            continue
        m = x["matrix"].numpy()
        warped = cv2.warpAffine(s.mask, m, (SIZE, SIZE), flags=cv2.INTER_NEAREST)
        interior = cv2.erode(s.mask, np.ones((7, 7), np.uint8))
        src_g = s.grasps
        ct = peak_points(x, "ct")
        # kept grasp j is source grasp grasp_index[j]; its centre target is the mapped centre
        mapped = affine_grasps(src_g, m)
        for j in range(k):
            p = ct[j]
            jj = int(np.argmin(np.abs(mapped[:, :2] - p).sum(1)))
            assert np.abs(mapped[jj, :2] - p).sum() < 1e-3
            cx, cy = np.rint(src_g[jj, :2]).astype(int)
            if interior[cy, cx]:
                px, py = np.floor(p).astype(int)
                assert warped[py, px] == 1 or warped[min(py + 1, SIZE - 1), min(px + 1, SIZE - 1)] == 1
                checked += 1
    assert checked >= 10


def test_same_seed_epoch_index_same_sample(synth_store: Path) -> None:
    aug = AugmentOptions(rotation=(-45, 45), flip=0.5)
    a = dataset(synth_store, augment=True, aug=aug, seed=4)
    b = dataset(synth_store, augment=True, aug=aug, seed=4)
    x, y = a[(2, 3)], b[(2, 3)]
    assert (
        torch.equal(x["input"], y["input"])
        and torch.equal(x["lm"], y["lm"])
        and torch.equal(x["matrix"], y["matrix"])
    )
    a.set_epoch(2)
    assert torch.equal(a[3]["input"], x["input"])
    assert not torch.equal(a[(3, 3)]["matrix"], x["matrix"])  # another epoch, another draw
    c = dataset(synth_store, augment=True, aug=aug, seed=5)
    assert not torch.equal(c[(2, 3)]["matrix"], x["matrix"])  # another seed


def test_loader_same_batches_with_0_and_2_workers(synth_store: Path) -> None:
    ds = dataset(synth_store, augment=True, aug=AugmentOptions(rotation=(-30, 30)), seed=9)

    def run(workers: int, epoch: int) -> list[dict]:
        loader = make_loader(ds, 4, shuffle=True, workers=workers, seed=9)
        set_epoch(loader, epoch)
        return list(loader)

    b0, b2 = run(0, 1), run(2, 1)
    assert len(b0) == len(b2) == 3
    for u, v in zip(b0, b2):
        assert u["key"] == v["key"]
        assert (
            torch.equal(u["input"], v["input"])
            and torch.equal(u["rm"], v["rm"])
            and torch.equal(u["matrix"], v["matrix"])
        )
        assert all(torch.equal(p, q) for p, q in zip(u["grasps"], v["grasps"]))
    keys = [k for b in b0 for k in b["key"]]
    assert sorted(keys) == sorted(ds.keys)  # an epoch is a permutation
    assert [k for b in run(0, 2) for k in b["key"]] != keys  # reshuffled in the next epoch


def test_distributed_sampler_shares_are_disjoint(synth_store: Path) -> None:
    ds = dataset(synth_store)
    parts = []
    for rank in (0, 1):
        s = EpochSampler(ds, shuffle=True, seed=2, distributed=True, num_replicas=2, rank=rank)
        s.set_epoch(3)
        items = list(s)
        assert all(e == 3 for e, _ in items)
        parts.append({i for _, i in items})
    assert not parts[0] & parts[1] and parts[0] | parts[1] == set(range(len(ds)))


def test_splits_are_disjoint_by_object(synth_store: Path) -> None:
    fr = (0.5, 0.25, 0.25)
    store = open_store(synth_store)
    obj = {k: store[k].object_id for k in store.keys}
    parts = {sp: dataset(synth_store, split=sp, split_fractions=fr) for sp in ("train", "val", "test")}
    assert sorted(k for d in parts.values() for k in d.keys) == sorted(store.keys)
    objs = {sp: {obj[k] for k in d.keys} for sp, d in parts.items()}
    assert (
        not objs["train"] & objs["val"]
        and not objs["train"] & objs["test"]
        and not objs["val"] & objs["test"]
    )
    for sp, d in parts.items():
        assert all(split_of(k, obj[k], fr) == sp for k in d.keys)


def test_split_refuses_samples_without_object_id(tmp_path: Path) -> None:
    s, _ = _dot_sample("pcd0100")
    s.object_id, s.source = None, "cornell"
    path = build_store(tmp_path / "c.h5", [s], source="cornell")
    with pytest.raises(ValueError, match="no object id"):
        GraspDataset(path, split="train", input_size=96)
    assert len(GraspDataset(path, split=split_of("pcd0100", None), input_size=96, image_wise_split=True)) == 1


def test_normalization_matches_direct_numpy(synth_store: Path) -> None:
    store = open_store(synth_store)
    keys = store.keys
    norm = compute_normalization(synth_store, keys, input_size=SIZE, pixels_per_image=4096)
    ds = dataset(synth_store, keys=keys)  # norm None: input = v / 255
    allpix = np.concatenate([ds[i]["input"].numpy().reshape(3, -1) for i in range(len(ds))], axis=1)
    mean, std = norm
    assert np.allclose(mean, allpix.mean(1), atol=0.01) and np.allclose(std, allpix.std(1), atol=0.01)
    assert all(0 < s < 1 for s in std)
    train = dataset(synth_store, split="train").keys
    assert compute_normalization(synth_store, None, input_size=SIZE) == compute_normalization(
        synth_store, train, input_size=SIZE
    )
    # on every pixel the statistics are exact, and whitening with them gives zero mean, unit std
    # (the default grid of ~4096 pixels is within 0.01 above, but on a grey floor the R and G
    # std is carried by the few object pixels, so its relative error is ~7 % for 12 images)
    full = compute_normalization(synth_store, keys, input_size=SIZE, pixels_per_image=SIZE * SIZE)
    assert np.allclose(full.mean, allpix.mean(1), atol=1e-4) and np.allclose(
        full.std, allpix.std(1), atol=1e-4
    )
    w = dataset(synth_store, norm=full)
    z = np.concatenate([w[i]["input"].numpy().reshape(3, -1) for i in range(len(w))], axis=1)
    assert np.allclose(z.mean(1), 0, atol=0.01) and np.allclose(z.std(1), 1, atol=0.01)
    assert Normalization.from_dict(norm.to_dict()) == norm


def test_normalization_excludes_letterbox_padding(tmp_path: Path) -> None:
    rgb = np.zeros((32, 64, 3), np.uint8)
    rgb[...] = (51, 102, 0)
    depth = np.full((32, 64), 1.2, np.float32)
    path = build_store(
        tmp_path / "wide.h5",
        [
            Sample(
                key="0_w",
                source="jacquard",
                rgb=rgb,
                depth=depth,
                grasps=np.zeros((0, 5), np.float32),
                object_id="w",
            )
        ],
    )
    mean, std = compute_normalization(path, ["0_w"], input_size=64)
    assert (
        np.allclose(mean, (0.2, 0.4, 0.0), atol=1e-6) and max(std) < 1e-3
    )  # padding rows (0, 0, 255) not counted


def test_bad_sample_is_skipped_with_a_warning(tmp_path: Path) -> None:
    good, _ = _dot_sample("0_good")
    bad, _ = _dot_sample("0_bad")
    bad.depth = None
    path = build_store(tmp_path / "bad.h5", [bad, good])
    ds = GraspDataset(path, input_size=96)
    with pytest.warns(BadSampleWarning, match="0_bad"):
        x = ds[0]
    assert x["key"] == "0_good" and x["index"] == 1 and list(ds.bad_samples) == ["0_bad"]
    only_bad = GraspDataset(build_store(tmp_path / "allbad.h5", [bad]), input_size=96, max_skips=2)
    with pytest.warns(BadSampleWarning), pytest.raises(SampleError, match="consecutive bad samples"):
        only_bad[0]


def test_dataset_pickles_without_an_open_handle(synth_store: Path) -> None:
    ds = dataset(synth_store)
    x = ds[1]
    assert ds._store is not None
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._store is None and torch.equal(clone[1]["input"], x["input"])


def test_options_validate_and_collate_refuses_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="scale"):
        AugmentOptions(scale=(1.2, 0.8))
    with pytest.raises(ValueError, match="flip"):
        AugmentOptions(flip=2.0)
    with pytest.raises(ValueError, match="depth range"):
        DepthOptions(fixed_range=(2.0, 1.0))
    with pytest.raises(ValueError, match="unknown normalization"):
        Normalization.coerce("imagenet")
    assert Normalization.coerce("paper-ajd").mean == (0.711, 0.709, 0.197)
    with pytest.raises(ValueError, match="'input' has shapes"):
        collate([{"input": torch.zeros(3, 4, 4)}, {"input": torch.zeros(3, 8, 8)}])
    b = collate([{"grasps": torch.zeros(2, 5), "key": "a"}, {"grasps": torch.zeros(2, 5), "key": "b"}])
    assert isinstance(b["grasps"], list) and b["key"] == [
        "a",
        "b",
    ]  # grasps stay a list even when sizes agree
