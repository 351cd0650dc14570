"""The release's colour augmentation (gknet.data.color): each operation by hand, what it does to
the depth channel, its determinism per sample, and that it never moves the geometry."""

from __future__ import annotations

import numpy as np
import pytest

from gknet.data import AugmentOptions, ColorOptions, GraspTransform, color_augment, sample_rng
from gknet.data.color import IMAGENET_EIGVAL, IMAGENET_EIGVEC, luma

OFF = dict(brightness=0.0, contrast=0.0, saturation=0.0, lighting=0.0)


def _image(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0, 1, (16, 16, 3)).astype(np.float32)


class _Fixed:
    """A generator stand-in returning chosen draws (the order of the operations, their factors,
    the lighting normals), to check each formula by hand."""

    def __init__(self, order, uniforms, normals):
        self.order, self.uniforms, self.normals = np.array(order), list(uniforms), np.array(normals, float)

    def permutation(self, n):
        return self.order

    def uniform(self, lo, hi):
        return self.uniforms.pop(0)

    def normal(self, mu, sd, n):
        return self.normals


def test_each_operation_by_hand_depth_included_as_the_release() -> None:
    v = _image()
    g = luma(v)
    assert np.allclose(g, 0.299 * v[..., 0] + 0.587 * v[..., 1] + 0.114 * v[..., 2])
    # brightness 1.2 then contrast 0.9 then saturation 1.1, lighting zero
    out = color_augment(v.copy(), _Fixed([0, 1, 2], [0.2, -0.1, 0.1], [0, 0, 0]), ColorOptions())
    want = v * 1.2
    want = 0.9 * want + 0.1 * g.mean()
    want = 1.1 * want + (1 - 1.1) * g[..., None]  # the luma of the original image, as the release
    assert np.allclose(out, want, atol=1e-6)
    # lighting alone: eigvec @ (eigval * alpha), the release's (D, G, R) order mapped to ours
    alpha = np.array([1.0, -2.0, 0.5])
    out = color_augment(
        v.copy(), _Fixed([0, 1, 2], [0, 0, 0], alpha / 0.1), ColorOptions(**{**OFF, "lighting": 0.1})
    )
    shift = IMAGENET_EIGVEC @ (IMAGENET_EIGVAL * alpha)
    assert np.allclose(out - v, shift[::-1][None, None, :], atol=1e-6)
    assert abs((out - v)[0, 0, 2] - shift[0]) < 1e-6  # the first PCA component lands on depth


def test_depth_false_leaves_the_depth_plane_exactly() -> None:
    v = _image(1)
    rng = np.random.default_rng(5)
    out = color_augment(v.copy(), rng, ColorOptions(depth=False))
    assert np.array_equal(out[..., 2], v[..., 2])
    assert not np.allclose(out[..., :2], v[..., :2])
    with_depth = color_augment(v.copy(), np.random.default_rng(5), ColorOptions())
    assert np.array_equal(with_depth[..., :2], out[..., :2])  # same draws: R and G alike
    assert not np.allclose(with_depth[..., 2], v[..., 2])  # the release changes depth too


def test_zero_ranges_are_the_identity() -> None:
    v = _image(2)
    assert np.array_equal(color_augment(v.copy(), np.random.default_rng(0), ColorOptions(**OFF)), v)
    with pytest.raises(ValueError, match="brightness"):
        ColorOptions(brightness=1.5)


def test_in_the_transform_colour_changes_the_input_but_never_the_geometry() -> None:
    rng_img = np.random.default_rng(3)
    rgb = rng_img.integers(0, 255, (96, 128, 3), dtype=np.uint8)
    depth = rng_img.uniform(0.5, 1.0, (96, 128)).astype(np.float32)
    grasps = np.array([[60, 40, 0.3, 10, 20], [30, 50, -0.7, 8, 16]], np.float32)
    kw = dict(input_size=64, num_classes=18, augment=True, aug=AugmentOptions(scale=(0.8, 1.2), shift=0.1))
    plain = GraspTransform(**kw)(rgb, depth, grasps, rng=sample_rng(0, 1, 2))
    tf = GraspTransform(**kw, color=ColorOptions())
    a = tf(rgb, depth, grasps, rng=sample_rng(0, 1, 2))
    b = tf(rgb, depth, grasps, rng=sample_rng(0, 1, 2))
    assert np.array_equal(a["input"].numpy(), b["input"].numpy())  # a function of (seed, epoch, index)
    assert not np.allclose(a["input"].numpy(), plain["input"].numpy())
    for k in ("matrix", "grasps", "lm", "rm", "ct", "lm_index"):
        assert np.array_equal(a[k].numpy(), plain[k].numpy()), k
    # with colour off the whitened-float path equals the lookup table's
    tf_off = GraspTransform(**kw, color=ColorOptions(**OFF))
    c = tf_off(rgb, depth, grasps, rng=sample_rng(0, 1, 2))
    assert np.allclose(c["input"].numpy(), plain["input"].numpy(), atol=1e-5)
    # without augment (evaluation) colour is never applied
    ev = GraspTransform(**{**kw, "augment": False}, color=ColorOptions())(rgb, depth, grasps)
    ev0 = GraspTransform(**{**kw, "augment": False})(rgb, depth, grasps)
    assert np.array_equal(ev["input"].numpy(), ev0["input"].numpy())
