"""Range-guided depthwise atrous conv: equals plain / dilated depthwise convs where it should, interpolates between."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from lptpipe.model.range_guided_conv import RangeGuidedDepthwiseConv, normalise_offsets, range_guided_depthwise_conv


def seeded(*shape: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def constant_dilation(x: torch.Tensor, d_x: float, d_y: float) -> torch.Tensor:
    batch, _, height, width = x.shape
    dilation = torch.empty(batch, 2, height, width)
    dilation[:, 0] = d_x
    dilation[:, 1] = d_y
    return dilation


def test_zero_dilation_is_a_plain_depthwise_3x3() -> None:
    x, weight = seeded(2, 3, 7, 9), seeded(3, 1, 3, 3, seed=1)
    out = range_guided_depthwise_conv(x, weight, constant_dilation(x, 0.0, 0.0))
    torch.testing.assert_close(out, F.conv2d(x, weight, padding=1, groups=3), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(("d_x", "d_y"), [(2.0, 2.0), (1.0, 3.0), (5.0, 0.0)])
def test_constant_integer_dilation_is_a_dilated_depthwise_conv(d_x: float, d_y: float) -> None:
    x, weight = seeded(2, 4, 12, 16, seed=2), seeded(4, 1, 3, 3, seed=3)
    out = range_guided_depthwise_conv(x, weight, constant_dilation(x, d_x, d_y))
    rows, cols = int(1 + d_y), int(1 + d_x)
    expected = F.conv2d(x, weight, padding=(rows, cols), dilation=(rows, cols), groups=4)
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)


def test_fractional_dilation_interpolates_bilinearly_with_zero_padding() -> None:
    # Only the right tap: output(col) = x(col + 1.5) = mean of columns col + 1 and col + 2; outside reads 0.
    x = seeded(1, 2, 3, 6, seed=4)
    weight = torch.zeros(2, 1, 3, 3)
    weight[:, 0, 1, 2] = 1.0
    out = range_guided_depthwise_conv(x, weight, constant_dilation(x, 0.5, 0.0))
    expected = torch.zeros_like(x)
    expected[..., :4] = 0.5 * (x[..., 1:5] + x[..., 2:6])
    expected[..., 4] = 0.5 * x[..., 5]
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)


def test_per_pixel_dilation_differs_by_pixel() -> None:
    # Left half dilation 1, right half dilation 3 (d_x = 2): each half matches its own dilated conv.
    x, weight = seeded(1, 3, 8, 12, seed=5), seeded(3, 1, 3, 3, seed=6)
    dilation = constant_dilation(x, 0.0, 0.0)
    dilation[:, 0, :, 6:] = 2.0
    out = range_guided_depthwise_conv(x, weight, dilation)
    plain = F.conv2d(x, weight, padding=1, groups=3)
    wide = F.conv2d(x, weight, padding=(1, 3), dilation=(1, 3), groups=3)
    torch.testing.assert_close(out[..., :6], plain[..., :6], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out[..., 6:], wide[..., 6:], atol=1e-5, rtol=1e-5)


def test_min_max_normalisation_over_the_batch() -> None:
    offsets = torch.tensor([[[[1.0, 3.0]], [[5.0, 5.0]]], [[[2.0, 5.0]], [[5.0, 5.0]]]])  # (2, 2, 1, 2)
    normalised = normalise_offsets(offsets, 24.0)
    # Channel 0 spans 1..5 over both images; channel 1 is constant and maps to 0.
    torch.testing.assert_close(normalised[:, 0], torch.tensor([[[0.0, 12.0]], [[6.0, 24.0]]]))
    assert torch.all(normalised[:, 1] == 0.0)
    with pytest.raises(ValueError, match="offsets"):
        normalise_offsets(torch.zeros(1, 3, 2, 2), 3.0)


def test_min_max_normalisation_per_image() -> None:
    offsets = torch.tensor([[[[1.0, 3.0]], [[5.0, 5.0]]], [[[2.0, 5.0]], [[4.0, 6.0]]]])  # (2, 2, 1, 2)
    normalised = normalise_offsets(offsets, 24.0, per_image=True)
    # Each image's channel spans 0..24 on its own; image 0's constant channel 1 maps to 0, image 1's does not.
    torch.testing.assert_close(normalised[:, 0], torch.tensor([[[0.0, 24.0]], [[0.0, 24.0]]]))
    torch.testing.assert_close(normalised[:, 1], torch.tensor([[[0.0, 0.0]], [[0.0, 24.0]]]))


def test_module_normalises_over_the_batch_in_training_and_per_image_in_evaluation() -> None:
    x = seeded(2, 3, 6, 8, seed=3)
    offsets = seeded(2, 2, 6, 8, seed=4)
    offsets[1] = offsets[1] * 5.0 + 2.0  # image 1's offsets span far more than image 0's
    module = RangeGuidedDepthwiseConv(3, max_dilation=3.0)
    with torch.no_grad():
        trained = module.train()(x, offsets)
        tested = module.eval()(x, offsets)
        tested_alone = module(x[:1], offsets[:1])
    torch.testing.assert_close(trained, range_guided_depthwise_conv(x, module.weight, normalise_offsets(offsets, 3.0)))
    torch.testing.assert_close(tested[:1], tested_alone)
    # In training image 0 shares image 1's range, so its dilations (and output) differ from its own.
    assert (trained[:1] - tested_alone).abs().max() > 1e-3


def test_module_normalises_offsets_and_passes_gradients_to_them() -> None:
    x = seeded(1, 2, 6, 8, seed=7)
    module = RangeGuidedDepthwiseConv(2, max_dilation=3.0)
    # Offsets 0 or 1 normalise to d = 0 or 3: the pixels with d = 3 see a dilation-4 conv.
    offsets = torch.zeros(1, 2, 6, 8)
    offsets[:, :, :, 4:] = 1.0
    out = module(x, offsets)
    plain = F.conv2d(x, module.weight, padding=1, groups=2)
    wide = F.conv2d(x, module.weight, padding=4, dilation=4, groups=2)
    torch.testing.assert_close(out[..., :4], plain[..., :4], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out[..., 4:], wide[..., 4:], atol=1e-5, rtol=1e-5)
    raw = seeded(1, 2, 6, 8, seed=8).requires_grad_()
    module(x, raw).square().sum().backward()
    assert raw.grad is not None and raw.grad.abs().sum() > 0
    assert module.weight.grad is not None and module.weight.grad.abs().sum() > 0


def test_shape_errors() -> None:
    x = torch.zeros(1, 2, 4, 4)
    with pytest.raises(ValueError, match="weight"):
        range_guided_depthwise_conv(x, torch.zeros(3, 1, 3, 3), torch.zeros(1, 2, 4, 4))
    with pytest.raises(ValueError, match="dilation"):
        range_guided_depthwise_conv(x, torch.zeros(2, 1, 3, 3), torch.zeros(1, 2, 2, 2))


def test_half_precision_input_samples_at_fp32_positions() -> None:
    # Width 600: an fp16 grid near +1 steps by ~0.15 pixel, so positions must be computed in fp32.
    x = seeded(1, 1, 1, 600, seed=9)
    weight = torch.zeros(1, 1, 3, 3)
    weight[0, 0, 1, 0] = 1.0  # left tap only: output(col) = x(col - 1.5)
    dilation = constant_dilation(x, 0.5, 0.0)
    full = range_guided_depthwise_conv(x, weight, dilation)
    half = range_guided_depthwise_conv(x.half(), weight.half(), dilation.half())
    assert half.dtype == torch.float16
    torch.testing.assert_close(half.float(), full, atol=5e-3, rtol=5e-3)
    torch.testing.assert_close(full[..., 2:], 0.5 * (x[..., 1:-1] + x[..., :-2]), atol=1e-3, rtol=0)
