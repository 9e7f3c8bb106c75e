"""2-way FPN of EfficientPS: parallel top-down and bottom-up pathways, summed per level.

Each pathway has its own 1x1 laterals (conv unit: conv, BN, LeakyReLU). Top-down adds the nearest-upsampled
coarser level, bottom-up adds the nearest-downsampled finer level (no strided conv), and a 3x3 conv unit turns the
sum of both pathways into the output of every level. Xavier-uniform init on all convs.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from lptpipe.model.efficientnet import LEAKY_SLOPE


class ConvUnit(nn.Sequential):
    """conv (no bias) -> BatchNorm -> LeakyReLU(0.01); symmetric padding keeps the size at stride 1."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel: int = 1,
        dilation: int | tuple[int, int] = 1,
        groups: int = 1,
    ) -> None:
        dil = (dilation, dilation) if isinstance(dilation, int) else tuple(dilation)
        padding = (dil[0] * (kernel - 1) // 2, dil[1] * (kernel - 1) // 2)
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel, 1, padding, dil, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)
        self.act = nn.LeakyReLU(LEAKY_SLOPE, inplace=True)


def xavier_init_convs(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class TwoWayFPN(nn.Module):
    """in_channels: channels of the backbone features, finest first (strides 4, 8, 16, 32).

    forward(features) -> tuple of len(in_channels) tensors with out_channels each, at the input sizes.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int = 256) -> None:
        super().__init__()
        if len(in_channels) < 2:
            raise ValueError(f"a 2-way FPN needs at least two levels, got in_channels={list(in_channels)}")
        self.in_channels = tuple(in_channels)
        self.out_channels = out_channels
        self.lateral_top_down = nn.ModuleList(ConvUnit(c, out_channels) for c in in_channels)
        self.lateral_bottom_up = nn.ModuleList(ConvUnit(c, out_channels) for c in in_channels)
        self.output = nn.ModuleList(ConvUnit(out_channels, out_channels, 3) for _ in in_channels)
        xavier_init_convs(self)

    def forward(self, features: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
        if len(features) != len(self.in_channels):
            raise ValueError(f"expected {len(self.in_channels)} feature maps, got {len(features)}")
        levels = len(features)
        top_down = [None] * levels
        top_down[-1] = self.lateral_top_down[-1](features[-1])
        for i in range(levels - 2, -1, -1):
            coarser = F.interpolate(top_down[i + 1], size=features[i].shape[-2:], mode="nearest")
            top_down[i] = self.lateral_top_down[i](features[i]) + coarser
        bottom_up = [None] * levels
        bottom_up[0] = self.lateral_bottom_up[0](features[0])
        for i in range(1, levels):
            finer = F.interpolate(bottom_up[i - 1], size=features[i].shape[-2:], mode="nearest")
            bottom_up[i] = self.lateral_bottom_up[i](features[i]) + finer
        return tuple(self.output[i](top_down[i] + bottom_up[i]) for i in range(levels))
