"""DCNv2 (gknet.models.dcn) against a brute-force reference written here: explicit loops over
pixels, taps and channels with a scalar bilinear sampler (the border rule stated once, below), at
tiny sizes, plus hand-computed cases, the DCN module's wiring and state dict, gradients and autocast."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gknet.models import dcn as dcn_module
from gknet.models.dcn import DCN, deform_conv2d, select_implementation


def bilinear_reference(image: np.ndarray, y: float, x: float) -> float:
    """One channel (H, W) sampled at (y, x): the four corners around it, a corner outside the image
    counting 0; a point at y <= -1, y >= H, x <= -1 or x >= W is 0."""
    height, width = image.shape
    if not (-1 < y < height and -1 < x < width):
        return 0.0
    y0, x0 = math.floor(y), math.floor(x)
    total = 0.0
    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= yy < height and 0 <= xx < width:
                total += wy * wx * image[yy, xx]
    return total


def deform_conv2d_reference(input, offset, mask, weight, bias=None, padding=1) -> torch.Tensor:
    """Brute force, float64: out[b, o, y, x] = bias[o] + sum over taps k = kw*i + j and channels c
    of weight[o, c, i, j] * mask[b, k, y, x] * bilinear(input[b, c], y - p + i + dy, x - p + j + dx)."""
    x_np, off, m, w = (t.detach().double().numpy() for t in (input, offset, mask, weight))
    batch, channels, _, _ = x_np.shape
    out_channels, _, kh, kw = w.shape
    out_h, out_w = off.shape[2:]
    out = np.zeros((batch, out_channels, out_h, out_w))
    for b in range(batch):
        for y in range(out_h):
            for x in range(out_w):
                for i in range(kh):
                    for j in range(kw):
                        k = kw * i + j
                        sy = y - padding + i + off[b, 2 * k, y, x]
                        sx = x - padding + j + off[b, 2 * k + 1, y, x]
                        samples = np.array([bilinear_reference(x_np[b, c], sy, sx) for c in range(channels)])
                        out[b, :, y, x] += m[b, k, y, x] * (w[:, :, i, j] @ samples)
    if bias is not None:
        out += bias.detach().double().numpy()[None, :, None, None]
    return torch.from_numpy(out)


def random_case(
    seed: int, *, batch=2, channels=3, out_channels=4, size=(5, 6), kernel=3, spread=2.5, dtype=torch.float64
):
    g = torch.Generator().manual_seed(seed)
    height, width = size
    taps = kernel * kernel
    x = torch.randn(batch, channels, height, width, generator=g, dtype=dtype)
    offset = (torch.rand(batch, 2 * taps, height, width, generator=g, dtype=dtype) * 2 - 1) * spread
    mask = torch.rand(batch, taps, height, width, generator=g, dtype=dtype)
    weight = torch.randn(out_channels, channels, kernel, kernel, generator=g, dtype=dtype)
    bias = torch.randn(out_channels, generator=g, dtype=dtype)
    return x, offset, mask, weight, bias


@pytest.fixture(params=["inference", "training"])
def evaluation(request, monkeypatch):
    """Run a test through both evaluations: without gradients (the chunked column form, with chunks
    made tiny so that chunk edges are crossed) and with gradients (the weight-first form)."""
    if request.param == "inference":
        monkeypatch.setattr(dcn_module, "_CPU_CHUNK_BYTES", 64)

        def run(*args, **kwargs):
            with torch.no_grad():
                return deform_conv2d(*args, **kwargs)
    else:

        def run(x, *args, **kwargs):
            return deform_conv2d(x.clone().requires_grad_(True), *args, **kwargs).detach()

    return run


@pytest.mark.parametrize("seed", [0, 1])
def test_random_offsets_match_the_reference(evaluation, seed):
    x, offset, mask, weight, bias = random_case(seed)
    got = evaluation(x, offset, mask, weight, bias)
    assert got.shape == (2, 4, 5, 6) and got.dtype == torch.float64
    torch.testing.assert_close(
        got, deform_conv2d_reference(x, offset, mask, weight, bias), rtol=0, atol=1e-10
    )


@pytest.mark.parametrize(
    "kernel, padding, size", [(1, 0, (4, 5)), (5, 2, (6, 5)), (3, 0, (5, 6)), (3, 1, (1, 4)), (3, 1, (4, 1))]
)
def test_other_kernels_paddings_and_one_pixel_images(evaluation, kernel, padding, size):
    x, _, _, weight, bias = random_case(2, kernel=kernel, size=size)
    out_h, out_w = size[0] + 2 * padding - kernel + 1, size[1] + 2 * padding - kernel + 1
    g = torch.Generator().manual_seed(3)
    offset = (
        torch.rand(2, 2 * kernel * kernel, out_h, out_w, generator=g, dtype=torch.float64) * 2 - 1
    ) * 1.5
    mask = torch.rand(2, kernel * kernel, out_h, out_w, generator=g, dtype=torch.float64)
    got = evaluation(x, offset, mask, weight, bias, padding=padding)
    assert got.shape == (2, 4, out_h, out_w)
    torch.testing.assert_close(
        got, deform_conv2d_reference(x, offset, mask, weight, bias, padding), rtol=0, atol=1e-10
    )


def test_zero_offsets_and_mask_one_equal_conv2d(evaluation):
    x, offset, mask, weight, bias = random_case(4, size=(7, 6))
    got = evaluation(x, torch.zeros_like(offset), torch.ones_like(mask), weight, bias)
    torch.testing.assert_close(got, F.conv2d(x, weight, bias, padding=1), rtol=0, atol=1e-12)


def test_integer_offsets_equal_a_shifted_convolution_away_from_the_border(evaluation):
    x, offset, mask, weight, bias = random_case(5, size=(9, 10))
    offset = torch.zeros_like(offset)
    offset[:, 0::2] = 2.0  # every tap 2 rows down
    offset[:, 1::2] = -1.0  # and 1 column left
    got = evaluation(x, offset, torch.ones_like(mask), weight, bias)
    conv = F.conv2d(x, weight, bias, padding=1)
    # output (y, x) is the plain convolution at (y + 2, x - 1) wherever that needs no padding
    torch.testing.assert_close(got[:, :, 1:6, 2:9], conv[:, :, 3:8, 1:8], rtol=0, atol=1e-12)
    assert not torch.allclose(got[:, :, -1], conv[:, :, -1])  # the border differs: rows 9, 10 are zero


def centre_tap_case(image: torch.Tensor, dy: float, dx: float):
    """One channel, a weight that keeps only the centre tap (k = 4): out[y, x] = sample at
    (y + dy, x + dx)."""
    height, width = image.shape
    x = image.view(1, 1, height, width).double()
    weight = torch.zeros(1, 1, 3, 3, dtype=torch.float64)
    weight[0, 0, 1, 1] = 1.0
    offset = torch.zeros(1, 18, height, width, dtype=torch.float64)
    offset[:, 8] = dy
    offset[:, 9] = dx
    return x, offset, torch.ones(1, 9, height, width, dtype=torch.float64), weight


def test_half_pixel_offsets_average_the_two_neighbours(evaluation):
    image = torch.arange(20.0, dtype=torch.float64).view(4, 5) ** 1.5
    x, offset, mask, weight = centre_tap_case(image, 0.5, 0.0)
    down = evaluation(x, offset, mask, weight)[0, 0]
    torch.testing.assert_close(down[:3], (image[:3] + image[1:]).double() / 2, rtol=0, atol=1e-12)
    x, offset, mask, weight = centre_tap_case(image, 0.0, -0.5)
    left = evaluation(x, offset, mask, weight)[0, 0]
    torch.testing.assert_close(left[:, 1:], (image[:, :-1] + image[:, 1:]).double() / 2, rtol=0, atol=1e-12)
    x, offset, mask, weight = centre_tap_case(image, 0.5, 0.5)
    both = evaluation(x, offset, mask, weight)[0, 0]
    four = (image[:3, :4] + image[1:, :4] + image[:3, 1:] + image[1:, 1:]).double() / 4
    torch.testing.assert_close(both[:3, :4], four, rtol=0, atol=1e-12)


def test_the_border_rule(evaluation):
    image = torch.arange(1.0, 13.0, dtype=torch.float64).view(3, 4)
    # half a pixel above the top row: only the inside corner (row 0) counts, with weight 0.5
    x, offset, mask, weight = centre_tap_case(image, -0.5, 0.0)
    got = evaluation(x, offset, mask, weight)[0, 0]
    torch.testing.assert_close(got[0], 0.5 * image[0].double(), rtol=0, atol=1e-12)
    # a quarter pixel right of the last column: 0.75 of it, the outside corner 0
    x, offset, mask, weight = centre_tap_case(image, 0.0, 0.25)
    got = evaluation(x, offset, mask, weight)[0, 0]
    torch.testing.assert_close(got[:, 3], 0.75 * image[:, 3].double(), rtol=0, atol=1e-12)
    # outside a corner of the image on both axes: 0.5 * 0.5 of the corner pixel
    x, offset, mask, weight = centre_tap_case(image, -0.5, -0.5)
    assert evaluation(x, offset, mask, weight)[0, 0, 0, 0].item() == pytest.approx(0.25 * 1.0, abs=1e-12)
    # one pixel or more outside: 0 (the image is 3 x 4)
    x, offset, mask, weight = centre_tap_case(image, -1.0, 0.0)  # row 0 samples y = -1
    got = evaluation(x, offset, mask, weight)[0, 0]
    assert torch.all(got[0] == 0)
    torch.testing.assert_close(got[1:], image[:-1], rtol=0, atol=1e-12)
    x, offset, mask, weight = centre_tap_case(image, -1.7, 0.0)  # row 0 at -1.7, row 1 at -0.7
    got = evaluation(x, offset, mask, weight)[0, 0]
    assert torch.all(got[0] == 0)
    torch.testing.assert_close(got[1], 0.3 * image[0], rtol=0, atol=1e-12)
    for dy, dx in ((3.0, 0.0), (0.0, 4.0), (0.0, -25.0), (40.0, 40.0)):  # every sample outside
        x, offset, mask, weight = centre_tap_case(image, dy, dx)
        assert torch.all(evaluation(x, offset, mask, weight) == 0)


def test_a_sample_one_pixel_outside_has_no_gradient():
    """The extension's test h > -1: at y = -1 exactly the sample and its offset gradient are 0; just
    inside (y = -0.99) the gradient is row 0's value."""
    image = torch.arange(1.0, 13.0, dtype=torch.float64).view(3, 4)
    for dy, expected in ((-1.0, 0.0), (-0.99, 1.0)):
        x, offset, mask, weight = centre_tap_case(image, dy, 0.0)
        offset.requires_grad_(True)
        deform_conv2d(x, offset, mask, weight)[0, 0, 0, 0].backward()
        assert offset.grad[0, 8, 0, 0].item() == pytest.approx(expected * image[0, 0].item(), abs=1e-12)


def test_mask_scales_each_tap(evaluation):
    x, offset, _, weight, bias = random_case(6)
    ones = torch.ones(2, 9, 5, 6, dtype=torch.float64)
    full = evaluation(x, offset, ones, weight, bias) - bias.view(1, -1, 1, 1)
    scaled = evaluation(x, offset, 0.3 * ones, weight, bias) - bias.view(1, -1, 1, 1)
    torch.testing.assert_close(scaled, 0.3 * full, rtol=0, atol=1e-12)
    # a mask that keeps only tap 7 equals the weight with only tap 7
    only = torch.zeros_like(ones)
    only[:, 7] = 1.0
    tap_weight = torch.zeros_like(weight)
    tap_weight[:, :, 2, 1] = weight[:, :, 2, 1]
    torch.testing.assert_close(
        evaluation(x, offset, only, weight), evaluation(x, offset, ones, tap_weight), rtol=0, atol=1e-12
    )


def test_channel_layout_dy_in_2k_dx_in_2k_plus_1(evaluation):
    """Tap k = 3 i + j with i = 0, j = 2 (k = 2) samples (y - 1 + dy, x + 1 + dx); its dy is
    channel 4, its dx channel 5."""
    image = torch.arange(42.0, dtype=torch.float64).view(6, 7) ** 1.3
    x = image.view(1, 1, 6, 7).double()
    weight = torch.zeros(1, 1, 3, 3, dtype=torch.float64)
    weight[0, 0, 0, 2] = 1.0
    mask = torch.ones(1, 9, 6, 7, dtype=torch.float64)
    offset = torch.zeros(1, 18, 6, 7, dtype=torch.float64)
    offset[:, 4] = 2.0  # dy of tap 2: sample (y + 1, x + 1)
    got = evaluation(x, offset, mask, weight)[0, 0]
    torch.testing.assert_close(got[:5, :6], image[1:, 1:].double(), rtol=0, atol=1e-12)
    offset = torch.zeros(1, 18, 6, 7, dtype=torch.float64)
    offset[:, 5] = -3.0  # dx of tap 2: sample (y - 1, x - 2)
    got = evaluation(x, offset, mask, weight)[0, 0]
    torch.testing.assert_close(got[1:, 2:], image[:-1, :-2].double(), rtol=0, atol=1e-12)
    # the other taps' channels leave this weight's output alone
    offset = torch.zeros(1, 18, 6, 7, dtype=torch.float64)
    offset[:, [0, 1, 2, 3, 6, 7, 8, 9]] = 0.7
    got = evaluation(x, offset, mask, weight)[0, 0]
    torch.testing.assert_close(got[1:, :6], image[:-1, 1:].double(), rtol=0, atol=1e-12)


def test_gradients_match_finite_differences():
    x, offset, mask, weight, bias = random_case(
        7, batch=1, channels=2, out_channels=2, size=(3, 4), spread=1.8
    )
    inputs = tuple(t.clone().requires_grad_(True) for t in (x, offset, mask, weight, bias))
    assert torch.autograd.gradcheck(lambda *t: deform_conv2d(*t), inputs, eps=1e-6, atol=1e-7)


def test_gradient_flows_through_the_dcn_module_offset_branch():
    torch.manual_seed(0)
    layer = DCN(3, 2).double()
    with torch.no_grad():
        layer.conv_offset_mask.weight.normal_(0, 0.3)
    x = torch.randn(1, 3, 5, 5, dtype=torch.float64, requires_grad=True)
    layer(x).square().sum().backward()
    grads = {name: p.grad for name, p in layer.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads.values())
    assert x.grad is not None and x.grad.abs().sum() > 0


def test_dcn_state_dict_names_shapes_and_initialisation():
    layer = DCN(16, 8)
    shapes = {k: tuple(v.shape) for k, v in layer.state_dict().items()}
    assert shapes == {
        "weight": (8, 16, 3, 3),
        "bias": (8,),
        "conv_offset_mask.weight": (27, 16, 3, 3),
        "conv_offset_mask.bias": (27,),
    }
    bound = 1 / math.sqrt(16 * 9)
    assert layer.weight.abs().max() <= bound and layer.weight.std() > bound / 3
    assert torch.all(layer.bias == 0) and torch.all(layer.conv_offset_mask.weight == 0)
    assert torch.all(layer.conv_offset_mask.bias == 0)
    # a release state dict (same names) loads strictly and 1:1
    release = {k: torch.randn(s) for k, s in shapes.items()}
    layer.load_state_dict(release, strict=True)
    assert all(torch.equal(layer.state_dict()[k], v) for k, v in release.items())


def test_fresh_dcn_is_half_the_plain_convolution():
    """Offset branch 0: offsets 0 and mask sigmoid(0) = 0.5 (why a plain conv is not the release's)."""
    torch.manual_seed(1)
    layer = DCN(3, 4)
    with torch.no_grad():
        layer.bias.normal_()
    x = torch.randn(2, 3, 6, 5)
    expected = 0.5 * F.conv2d(x, layer.weight, padding=1) + layer.bias.view(1, -1, 1, 1)
    torch.testing.assert_close(layer(x), expected, rtol=1e-5, atol=1e-5)


def test_dcn_wiring_chunk_cat_sigmoid():
    torch.manual_seed(2)
    layer = DCN(2, 3).double()
    with torch.no_grad():
        layer.conv_offset_mask.weight.normal_(0, 0.5)
        layer.conv_offset_mask.bias.normal_(0, 0.5)
        layer.bias.normal_()
    x = torch.randn(2, 2, 5, 4, dtype=torch.float64)
    raw = F.conv2d(x, layer.conv_offset_mask.weight, layer.conv_offset_mask.bias, padding=1)
    offset = torch.cat((raw[:, 0:9], raw[:, 9:18]), dim=1)  # o1, o2 = the first two thirds
    mask = torch.sigmoid(raw[:, 18:27])
    expected = deform_conv2d_reference(x, offset, mask, layer.weight, layer.bias)
    with torch.no_grad():
        torch.testing.assert_close(layer(x), expected, rtol=0, atol=1e-10)
    torch.testing.assert_close(layer(x).detach(), expected, rtol=0, atol=1e-10)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"kernel_size": 5},
        {"kernel_size": (3, 1)},
        {"stride": 2},
        {"padding": 0},
        {"dilation": 2},
        {"deformable_groups": 2},
        {"implementation": "cuda"},
    ],
)
def test_dcn_refuses_settings_the_release_does_not_use(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name if name != "implementation" else "implementation must be"):
        DCN(4, 4, **kwargs)


def test_dcn_accepts_the_release_call():
    layer = DCN(4, 6, kernel_size=(3, 3), stride=1, padding=1, dilation=1, deformable_groups=1)
    assert layer(torch.randn(1, 4, 3, 3)).shape == (1, 6, 3, 3)


def test_shape_checks_name_the_wrong_tensor():
    x, offset, mask, weight, bias = random_case(8)
    with pytest.raises(ValueError, match="offset must be"):
        deform_conv2d(x, offset[:, :9], mask, weight, bias)
    with pytest.raises(ValueError, match="mask must be"):
        deform_conv2d(x, offset, mask[:, :3], weight, bias)
    with pytest.raises(ValueError, match="input channels"):
        deform_conv2d(x, offset, mask, weight[:, :2], bias)


@pytest.mark.parametrize("with_grad", [False, True])
def test_cpu_autocast_bfloat16_matches_float32(with_grad):
    x, offset, mask, weight, bias = random_case(
        9, batch=1, channels=8, out_channels=6, size=(9, 11), dtype=torch.float32
    )
    expected = deform_conv2d(x, offset, mask, weight, bias)
    x = x.clone().requires_grad_(with_grad)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = deform_conv2d(x, offset, mask, weight, bias)
    assert got.dtype == torch.bfloat16
    scale = expected.abs().max()
    assert (got.float() - expected.detach()).abs().max() <= 2e-2 * scale
    if with_grad:
        got.float().sum().backward()
        assert x.grad is not None and torch.isfinite(x.grad).all()


def test_select_implementation():
    available = dcn_module._torchvision_deform_conv2d() is not None
    assert select_implementation() == "torch"
    assert select_implementation("auto") == ("torchvision" if available else "torch")
    with pytest.raises(ValueError, match="must be one of"):
        select_implementation("compiled")
    if not available:
        with pytest.raises(RuntimeError, match="does not import"):
            select_implementation("torchvision")


@pytest.mark.skipif(
    dcn_module._torchvision_deform_conv2d() is None, reason="torchvision.ops.deform_conv2d does not import"
)
def test_torchvision_fast_path_agrees():
    x, offset, mask, weight, bias = random_case(10, dtype=torch.float64)
    ours = deform_conv2d(x, offset, mask, weight, bias)
    theirs = deform_conv2d(x, offset, mask, weight, bias, implementation="torchvision")
    torch.testing.assert_close(theirs, ours, rtol=0, atol=1e-10)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_the_reference_and_autocast():
    x, offset, mask, weight, bias = random_case(11, dtype=torch.float32)
    expected = deform_conv2d_reference(x, offset, mask, weight, bias).float()
    on_gpu = [t.cuda() for t in (x, offset, mask, weight, bias)]
    with torch.no_grad():
        torch.testing.assert_close(deform_conv2d(*on_gpu).cpu(), expected, rtol=1e-4, atol=1e-4)
    leaf = on_gpu[0].clone().requires_grad_(True)
    got = deform_conv2d(leaf, *on_gpu[1:])
    torch.testing.assert_close(got.detach().cpu(), expected, rtol=1e-4, atol=1e-4)
    got.sum().backward()
    assert leaf.grad is not None and torch.isfinite(leaf.grad).all()
    with torch.autocast("cuda", dtype=torch.float16):
        half = deform_conv2d(*on_gpu)
    assert half.dtype == torch.float16
    assert (half.float().cpu() - expected).abs().max() <= 1e-2 * expected.abs().max()


@pytest.mark.parametrize("with_grad", [False, True])
def test_output_keeps_the_input_memory_format(with_grad):
    x, offset, mask, weight, bias = random_case(12, channels=4)
    plain = deform_conv2d(x.requires_grad_(with_grad), offset, mask, weight, bias)
    assert plain.is_contiguous()
    channels_last = x.detach().contiguous(memory_format=torch.channels_last).requires_grad_(with_grad)
    got = deform_conv2d(channels_last, offset, mask, weight, bias)
    assert got.is_contiguous(memory_format=torch.channels_last) and not got.is_contiguous()
    torch.testing.assert_close(got, plain, rtol=0, atol=1e-12)


def test_dcn_module_under_cpu_autocast():
    torch.manual_seed(3)
    layer = DCN(8, 6)
    with torch.no_grad():
        layer.conv_offset_mask.weight.normal_(0, 0.1)
    x = torch.randn(1, 8, 10, 9)
    expected = layer(x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = layer(x)
    assert got.dtype == torch.bfloat16
    assert (got.float() - expected.detach()).abs().max() <= 3e-2 * expected.abs().max()


def test_a_batch_equals_its_images_one_by_one(evaluation):
    """Every image of a batch is computed on its own: a batch of 4 equals the four images run one
    at a time, and the brute force (chunks of 64 bytes, in the inference form, cross image edges)."""
    x, offset, mask, weight, bias = random_case(14, batch=4)
    got = evaluation(x, offset, mask, weight, bias)
    one_by_one = torch.cat(
        [evaluation(x[i : i + 1], offset[i : i + 1], mask[i : i + 1], weight, bias) for i in range(4)]
    )
    torch.testing.assert_close(got, one_by_one, rtol=0, atol=1e-12)
    torch.testing.assert_close(
        got, deform_conv2d_reference(x, offset, mask, weight, bias), rtol=1e-10, atol=1e-10
    )


def _offset_layer(seed: int) -> DCN:
    """A DCN whose offset branch is not zero (so offsets reach fractional, outside-the-image samples)."""
    torch.manual_seed(seed)
    layer = DCN(3, 4).double()
    with torch.no_grad():
        layer.conv_offset_mask.weight.normal_(0, 0.5)
        layer.conv_offset_mask.bias.normal_(0, 0.5)
    return layer


def _module_reference(layer: DCN, x: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        offset, mask = layer.offset_and_mask(x)
    return deform_conv2d_reference(x, offset, mask, layer.weight, layer.bias)


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning", "ignore::DeprecationWarning")
@pytest.mark.parametrize("traced_with_grad", [False, True], ids=["traced-no-grad", "traced-grad"])
def test_a_trace_at_batch_1_runs_any_batch_with_and_without_no_grad(traced_with_grad, monkeypatch):
    """What gknet export does (torch.jit.trace at batch 1), then a batch of 4 called as users call
    it, inside and outside torch.no_grad(): the brute force's values, and gradients where enabled."""
    monkeypatch.setattr(dcn_module, "_CPU_CHUNK_BYTES", 64)  # several chunks per image
    layer = _offset_layer(15)
    x = torch.randn(4, 3, 5, 6, generator=torch.Generator().manual_seed(16), dtype=torch.float64)
    expected = _module_reference(layer, x)
    with torch.set_grad_enabled(traced_with_grad):
        traced = torch.jit.trace(layer, (x[:1],), check_trace=False)
    with torch.no_grad():
        quiet = traced(x)
    loud = traced(x)  # gradients enabled: the parameters require grad
    torch.testing.assert_close(quiet, expected, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(loud.detach(), expected, rtol=1e-10, atol=1e-10)
    loud.sum().backward()
    eager = layer(x)
    grads = torch.autograd.grad(eager.sum(), [layer.weight, layer.conv_offset_mask.weight])
    torch.testing.assert_close(layer.weight.grad, grads[0], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(layer.conv_offset_mask.weight.grad, grads[1], rtol=1e-9, atol=1e-9)


@pytest.mark.slow
def test_torch_export_with_a_free_batch_dimension():
    """torch.export with a dynamic batch (as gknet export --method export) accepts it without
    specialising, and batches of 1 and 4 give the brute force's values."""
    layer = _offset_layer(17).eval()
    x = torch.randn(4, 3, 5, 6, generator=torch.Generator().manual_seed(18), dtype=torch.float64)
    with torch.no_grad():
        exported = torch.export.export(
            layer, (x[:2],), dynamic_shapes=({0: torch.export.Dim("batch", min=1, max=32)},)
        ).module()
        for got in (exported(x), torch.cat([exported(x[i : i + 1]) for i in range(4)])):
            torch.testing.assert_close(got, _module_reference(layer, x), rtol=1e-10, atol=1e-10)
