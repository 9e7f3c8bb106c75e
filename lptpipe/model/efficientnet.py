"""Modified EfficientNet feature extractor (EfficientLPS backbone and Range Encoder Network).

Changes from the stock TF EfficientNet, as in the released EfficientLPS code: no squeeze-and-excitation, no
drop-connect, no pooling or classifier; every BatchNorm is followed by LeakyReLU(0.01) except the linear
projection BN of the inverted-residual blocks; optional Proximity Convolution Module in front of the stem.
Compound scaling and channel rounding follow EfficientNet (make_divisible to 8, ceil of the scaled repeats),
padding follows TensorFlow 'same' so timm `tf_efficientnet_*` ImageNet weights fit.

Parameter names follow timm (conv_stem, bn1, blocks.{stage}.{block}.{conv_pw, bn1, conv_dw, bn2, conv_pwl, bn3},
conv_head, bn2), so a timm state dict maps by name, minus SE, classifier and the PCM-widened conv_stem.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from lptpipe.model.proximity_conv import ProximityConv

LEAKY_SLOPE = 0.01
# TF EfficientNet uses eps 1e-3. Momentum is PyTorch's 0.1: the tf_ builder only changes eps, and the
# released model's InPlaceABNSync keeps its default momentum 0.1; it also moves the ImageNet running
# statistics to range-image statistics quickly during a ~50k-iteration fine-tune.
BN_EPS = 1e-3
BN_MOMENTUM = 0.1

# (width multiplier, depth multiplier) of the compound-scaled variants.
EFFICIENTNET_SCALING: dict[str, tuple[float, float]] = {
    "b0": (1.0, 1.0),
    "b1": (1.0, 1.1),
    "b2": (1.1, 1.2),
    "b3": (1.2, 1.4),
    "b4": (1.4, 1.8),
    "b5": (1.6, 2.2),
}
RANGE_ENCODER_SCALING = (0.1, 0.1)

# Block-stages whose outputs are features (strides 4, 8, 16); the head conv gives stride 32.
FEATURE_STAGES = (1, 2, 4)
FEATURE_STRIDES = (4, 8, 16, 32)


@dataclass(frozen=True)
class StageSpec:
    """One block-stage of the B0 base network, before scaling."""

    block: str  # "ds": depthwise-separable, "ir": inverted residual
    repeats: int
    kernel: int
    stride: int
    expansion: int
    channels: int


BASE_STAGES = (
    StageSpec("ds", 1, 3, 1, 1, 16),
    StageSpec("ir", 2, 3, 2, 6, 24),
    StageSpec("ir", 2, 5, 2, 6, 40),
    StageSpec("ir", 3, 3, 2, 6, 80),
    StageSpec("ir", 3, 5, 1, 6, 112),
    StageSpec("ir", 4, 5, 2, 6, 192),
    StageSpec("ir", 1, 3, 1, 6, 320),
)
BASE_STEM = 32
BASE_HEAD = 1280


def make_divisible(value: float, divisor: int = 8) -> int:
    """Round to the nearest multiple of divisor, at least divisor, never below 90 % of value (EfficientNet)."""
    rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
    if rounded < 0.9 * value:
        rounded += divisor
    return rounded


def scale_width(channels: int, width_multiplier: float) -> int:
    return make_divisible(channels * width_multiplier)


def scale_depth(repeats: int, depth_multiplier: float) -> int:
    return max(1, math.ceil(repeats * depth_multiplier))


def tf_same_padding(size: int, kernel: int, stride: int, dilation: int = 1) -> tuple[int, int]:
    """TensorFlow 'same' padding of one dimension as (before, after); the odd pixel goes after."""
    total = max((math.ceil(size / stride) - 1) * stride + (kernel - 1) * dilation + 1 - size, 0)
    return total // 2, total - total // 2


class Conv2dSame(nn.Conv2d):
    """Conv2d with TF 'same' padding computed from the input size (asymmetric for strided convs)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        top, bottom = tf_same_padding(x.shape[-2], self.kernel_size[0], self.stride[0], self.dilation[0])
        left, right = tf_same_padding(x.shape[-1], self.kernel_size[1], self.stride[1], self.dilation[1])
        if top or bottom or left or right:
            x = F.pad(x, (left, right, top, bottom))
        return F.conv2d(x, self.weight, self.bias, self.stride, 0, self.dilation, self.groups)


def same_conv2d(in_channels: int, out_channels: int, kernel: int, stride: int = 1, groups: int = 1) -> nn.Conv2d:
    """Bias-free conv with TF 'same' padding: static and symmetric at stride 1, dynamic otherwise."""
    if stride == 1:
        return nn.Conv2d(in_channels, out_channels, kernel, 1, (kernel - 1) // 2, groups=groups, bias=False)
    return Conv2dSame(in_channels, out_channels, kernel, stride, 0, groups=groups, bias=False)


def batch_norm(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=BN_EPS, momentum=BN_MOMENTUM)


def leaky_relu() -> nn.LeakyReLU:
    return nn.LeakyReLU(LEAKY_SLOPE, inplace=True)


class DepthwiseSeparableBlock(nn.Module):
    """Stage-0 block: depthwise conv, BN, LeakyReLU, pointwise conv, BN, LeakyReLU (+ identity)."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int) -> None:
        super().__init__()
        self.has_residual = stride == 1 and in_channels == out_channels
        self.conv_dw = same_conv2d(in_channels, in_channels, kernel, stride, groups=in_channels)
        self.bn1 = batch_norm(in_channels)
        self.act1 = leaky_relu()
        self.conv_pw = same_conv2d(in_channels, out_channels, 1)
        self.bn2 = batch_norm(out_channels)
        self.act2 = leaky_relu()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.act1(self.bn1(self.conv_dw(x)))
        out = self.act2(self.bn2(self.conv_pw(out)))
        return out + x if self.has_residual else out


class InvertedResidualBlock(nn.Module):
    """MBConv without SE: 1x1 expansion, BN, LeakyReLU, depthwise, BN, LeakyReLU, 1x1 projection, BN (+ identity)."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int, expansion: int) -> None:
        super().__init__()
        mid_channels = make_divisible(in_channels * expansion)
        self.has_residual = stride == 1 and in_channels == out_channels
        self.conv_pw = same_conv2d(in_channels, mid_channels, 1)
        self.bn1 = batch_norm(mid_channels)
        self.act1 = leaky_relu()
        self.conv_dw = same_conv2d(mid_channels, mid_channels, kernel, stride, groups=mid_channels)
        self.bn2 = batch_norm(mid_channels)
        self.act2 = leaky_relu()
        self.conv_pwl = same_conv2d(mid_channels, out_channels, 1)
        self.bn3 = batch_norm(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.act1(self.bn1(self.conv_pw(x)))
        out = self.act2(self.bn2(self.conv_dw(out)))
        out = self.bn3(self.conv_pwl(out))
        return out + x if self.has_residual else out


def scaled_stages(width_multiplier: float, depth_multiplier: float) -> list[StageSpec]:
    """The seven block-stages after compound scaling."""
    return [
        StageSpec(
            s.block,
            scale_depth(s.repeats, depth_multiplier),
            s.kernel,
            s.stride,
            s.expansion,
            scale_width(s.channels, width_multiplier),
        )
        for s in BASE_STAGES
    ]


def build_stage(spec: StageSpec, in_channels: int) -> nn.Sequential:
    blocks = []
    for index in range(spec.repeats):
        stride = spec.stride if index == 0 else 1
        block_in = in_channels if index == 0 else spec.channels
        if spec.block == "ds":
            blocks.append(DepthwiseSeparableBlock(block_in, spec.channels, spec.kernel, stride))
        else:
            blocks.append(InvertedResidualBlock(block_in, spec.channels, spec.kernel, stride, spec.expansion))
    return nn.Sequential(*blocks)


class EfficientNetFeatures(nn.Module):
    """Compound-scaled EfficientNet returning the feature maps at strides 4, 8, 16 and 32.

    width_multiplier, depth_multiplier: EfficientNet compound scaling (see EFFICIENTNET_SCALING).
    in_channels: channels of the input image.
    proximity_range_stats: (mean, std) of the normalised range channel 0; when given, a ProximityConv maps the
        input to the stem width at full resolution and the stem conv takes the stem width in.
    forward(x) -> tuple of 4 tensors (B, out_channels[i], ceil(H / s), ceil(W / s)) for s in 4, 8, 16, 32.
    """

    def __init__(
        self,
        width_multiplier: float,
        depth_multiplier: float,
        in_channels: int,
        proximity_range_stats: tuple[float, float] | None = None,
    ) -> None:
        super().__init__()
        stem_channels = scale_width(BASE_STEM, width_multiplier)
        head_channels = scale_width(BASE_HEAD, width_multiplier)
        stages = scaled_stages(width_multiplier, depth_multiplier)
        self.in_channels = in_channels
        self.stage_specs = tuple(stages)

        self.pcm: ProximityConv | None = None
        stem_in = in_channels
        if proximity_range_stats is not None:
            mean, std = proximity_range_stats
            self.pcm = ProximityConv(in_channels, stem_channels, mean, std)
            stem_in = stem_channels
        self.conv_stem = same_conv2d(stem_in, stem_channels, 3, stride=2)
        self.bn1 = batch_norm(stem_channels)
        self.act1 = leaky_relu()

        blocks = []
        channels = stem_channels
        for spec in stages:
            blocks.append(build_stage(spec, channels))
            channels = spec.channels
        self.blocks = nn.Sequential(*blocks)

        self.conv_head = same_conv2d(channels, head_channels, 1)
        self.bn2 = batch_norm(head_channels)
        self.act2 = leaky_relu()

        self.out_channels: tuple[int, ...] = (*(stages[i].channels for i in FEATURE_STAGES), head_channels)
        self.strides = FEATURE_STRIDES
        self._init_weights()

    def _init_weights(self) -> None:
        # TF EfficientNet init: normal(0, sqrt(2 / fan_out)) with fan_out = k * k * out / groups.
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                fan_out = module.kernel_size[0] * module.kernel_size[1] * module.out_channels // module.groups
                nn.init.normal_(module.weight, 0.0, math.sqrt(2.0 / fan_out))
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"expected (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        if self.pcm is not None:
            x = self.pcm(x)
        x = self.act1(self.bn1(self.conv_stem(x)))
        features = []
        for index, stage in enumerate(self.blocks):
            x = stage(x)
            if index in FEATURE_STAGES:
                features.append(x)
        features.append(self.act2(self.bn2(self.conv_head(x))))
        return tuple(features)


def efficientnet_features(
    variant: str, in_channels: int = 5, proximity_range_stats: tuple[float, float] | None = None
) -> EfficientNetFeatures:
    """EfficientNet-B0..B5 feature extractor by name ("b0" .. "b5")."""
    if variant not in EFFICIENTNET_SCALING:
        raise ValueError(f"unknown EfficientNet variant {variant!r}; expected one of {sorted(EFFICIENTNET_SCALING)}")
    width, depth = EFFICIENTNET_SCALING[variant]
    return EfficientNetFeatures(width, depth, in_channels, proximity_range_stats)


def range_encoder(in_channels: int = 1) -> EfficientNetFeatures:
    """Range Encoder Network: the same builder at width x0.1 and depth x0.1 (one block per stage), no PCM.

    Its outputs have 8, 8, 16 and 128 channels at strides 4, 8, 16, 32.
    """
    width, depth = RANGE_ENCODER_SCALING
    return EfficientNetFeatures(width, depth, in_channels)


def convert_to_sync_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every BatchNorm of a module tree by SyncBatchNorm (same eps, momentum, weights) for DDP training."""
    return nn.SyncBatchNorm.convert_sync_batchnorm(module)
