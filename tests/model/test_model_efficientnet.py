"""Modified EfficientNet builder: compound scaling, TF 'same' padding, activation placement, counts, naming."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from lptpipe.model.efficientnet import (
    Conv2dSame,
    DepthwiseSeparableBlock,
    EfficientNetFeatures,
    InvertedResidualBlock,
    convert_to_sync_batchnorm,
    efficientnet_features,
    make_divisible,
    range_encoder,
    scaled_stages,
    tf_same_padding,
)


def count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_make_divisible_follows_efficientnet_rounding() -> None:
    assert make_divisible(25.6) == 24  # B5 stage 0
    assert make_divisible(179.2) == 176  # B5 stage 4
    assert make_divisible(3.2) == 8  # minimum is the divisor
    assert make_divisible(11.2) == 16  # 8 would be below 90 % of 11.2


@pytest.mark.parametrize(
    ("width", "depth", "channels", "repeats"),
    [
        (1.0, 1.0, [16, 24, 40, 80, 112, 192, 320], [1, 2, 2, 3, 3, 4, 1]),
        (1.6, 2.2, [24, 40, 64, 128, 176, 304, 512], [3, 5, 5, 7, 7, 9, 3]),
        (0.1, 0.1, [8, 8, 8, 8, 16, 24, 32], [1, 1, 1, 1, 1, 1, 1]),
    ],
)
def test_compound_scaling(width: float, depth: float, channels: list[int], repeats: list[int]) -> None:
    stages = scaled_stages(width, depth)
    assert [s.channels for s in stages] == channels
    assert [s.repeats for s in stages] == repeats


def test_tf_same_padding_puts_the_odd_pixel_after() -> None:
    assert tf_same_padding(8, 3, 2) == (0, 1)
    assert tf_same_padding(8, 5, 2) == (1, 2)
    assert tf_same_padding(7, 3, 2) == (1, 1)
    assert tf_same_padding(9, 5, 1) == (2, 2)
    conv = Conv2dSame(2, 3, 3, stride=2, bias=False)
    x = torch.randn(1, 2, 8, 10)
    expected = F.conv2d(F.pad(x, (0, 1, 0, 1)), conv.weight, stride=2)
    torch.testing.assert_close(conv(x), expected)
    assert conv(torch.randn(1, 2, 7, 9)).shape[-2:] == (4, 5)


def test_b5_with_pcm_matches_the_published_count_and_feature_channels() -> None:
    backbone = efficientnet_features("b5", 5, proximity_range_stats=(12.0, 12.0))
    # Exact count of this builder; the paper gives ~23.17 M (docs/method.md, "Parameter counts").
    assert count(backbone) == 23_170_512
    assert abs(count(backbone) - 23.17e6) / 23.17e6 < 0.01
    assert backbone.out_channels == (40, 64, 176, 2048)
    assert backbone.conv_stem.weight.shape == (48, 48, 3, 3)  # stem takes the PCM width in
    assert backbone.pcm is not None and backbone.pcm.weight.shape == (48, 45)
    assert [len(stage) for stage in backbone.blocks] == [3, 5, 5, 7, 7, 9, 3]


def test_range_encoder_channels_and_count() -> None:
    ren = range_encoder()
    assert ren.out_channels == (8, 8, 16, 128)
    assert count(ren) == 28_848  # the paper: ~0.029 M
    assert ren.conv_stem.weight.shape == (8, 1, 3, 3)
    outs = ren(torch.randn(1, 1, 64, 256))
    assert [tuple(o.shape[1:]) for o in outs] == [(8, 16, 64), (8, 8, 32), (16, 4, 16), (128, 2, 8)]


def test_parameter_names_and_shapes_follow_timm() -> None:
    state = efficientnet_features("b5", 5).state_dict()
    expected_shapes = {
        "conv_stem.weight": (48, 5, 3, 3),
        "bn1.running_var": (48,),
        "blocks.0.0.conv_dw.weight": (48, 1, 3, 3),
        "blocks.0.0.conv_pw.weight": (24, 48, 1, 1),
        "blocks.0.2.bn2.weight": (24,),
        "blocks.1.0.conv_pw.weight": (144, 24, 1, 1),
        "blocks.1.0.conv_dw.weight": (144, 1, 3, 3),
        "blocks.2.0.conv_dw.weight": (240, 1, 5, 5),
        "blocks.6.2.conv_pwl.weight": (512, 3072, 1, 1),
        "blocks.6.2.bn3.bias": (512,),
        "conv_head.weight": (2048, 512, 1, 1),
        "bn2.weight": (2048,),
    }
    for name, shape in expected_shapes.items():
        assert tuple(state[name].shape) == shape, name
    assert not any(".se." in k or k.startswith(("classifier", "pcm")) for k in state)
    assert all(k.startswith(("conv_stem", "bn1", "blocks.", "conv_head", "bn2")) for k in state)


def test_batchnorm_is_tf_eps() -> None:
    norms = [m for m in range_encoder().modules() if isinstance(m, nn.BatchNorm2d)]
    assert norms and all(m.eps == 1e-3 and m.momentum == 0.1 for m in norms)


def test_projection_bn_is_linear_and_separable_block_ends_with_leaky_relu() -> None:
    x = torch.randn(1, 8, 6, 6)
    ir = InvertedResidualBlock(8, 16, 3, 2, 6).eval()
    ds = DepthwiseSeparableBlock(8, 16, 3, 1).eval()
    with torch.no_grad():
        for bn in (ir.bn3, ds.bn2):
            bn.weight.zero_()
            bn.bias.fill_(-5.0)
    assert torch.all(ir(x) == -5.0)  # no activation after the projection BN
    torch.testing.assert_close(ds(x), torch.full((1, 16, 6, 6), -0.05))  # LeakyReLU(0.01) after both BNs
    # Expansion BN and depthwise BN are each followed by LeakyReLU: -1 -> -0.01 -> (identity dw, BN) -> -1e-4.
    with torch.no_grad():
        ir.bn1.weight.zero_()
        ir.bn1.bias.fill_(-1.0)
        ir.conv_dw.weight.zero_()
        ir.conv_dw.weight[:, 0, 1, 1] = 1.0
        for bn in (ir.bn2, ir.bn3):
            bn.weight.fill_(1.0)
            bn.bias.zero_()
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
    expected = F.conv2d(torch.full((1, 48, 3, 3), -1e-4), ir.conv_pwl.weight)
    torch.testing.assert_close(ir(x), expected)


def test_residual_only_when_shape_is_kept() -> None:
    assert InvertedResidualBlock(16, 16, 3, 1, 6).has_residual
    assert not InvertedResidualBlock(16, 16, 3, 2, 6).has_residual
    assert not DepthwiseSeparableBlock(48, 24, 3, 1).has_residual


def test_feature_strides_and_odd_sizes() -> None:
    net = EfficientNetFeatures(0.25, 0.25, 5).eval()
    with torch.no_grad():
        outs = net(torch.randn(1, 5, 70, 100))
    assert [o.shape[-2:] for o in outs] == [(18, 25), (9, 13), (5, 7), (3, 4)]
    assert [o.shape[1] for o in outs] == list(net.out_channels)
    with pytest.raises(ValueError, match="expected"):
        net(torch.randn(1, 3, 32, 32))
    with pytest.raises(ValueError, match="unknown EfficientNet variant"):
        efficientnet_features("b9")


def test_sync_batchnorm_conversion_keeps_settings() -> None:
    converted = convert_to_sync_batchnorm(range_encoder())
    assert not any(type(m) is nn.BatchNorm2d for m in converted.modules())
    syncs = [m for m in converted.modules() if isinstance(m, nn.SyncBatchNorm)]
    assert len(syncs) == 2 + 2 + 6 * 3  # stem, head, DS block (2), six IR blocks (3 each)
    assert all(m.eps == 1e-3 for m in syncs)
