"""Range-aware FPN: the 2-way FPN whose every level is gated with the Range Encoder Network features.

The released EfficientLPS code defines the fusion convs but comments the fusion out; lptpipe uses the reading in
docs/method.md ("Range-aware FPN"), per level: F_r = conv_unit_1x1(concat(P, R)), w = sigmoid(conv_1x1(F_r)),
out = w * F_r + (1 - w) * P.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from lptpipe.model.fpn import ConvUnit, TwoWayFPN, xavier_init_convs


class RangeAwareGate(nn.Module):
    """One level of the fusion: (P, R) -> w * F_r + (1 - w) * P, P and R at the same size."""

    def __init__(self, channels: int, range_channels: int) -> None:
        super().__init__()
        self.range_conv = ConvUnit(channels + range_channels, channels)
        # A plain conv with bias: the gate logit must be free to go negative, which a LeakyReLU unit would damp.
        self.gate_conv = nn.Conv2d(channels, channels, 1)
        xavier_init_convs(self)

    def forward(self, pyramid_level: torch.Tensor, range_features: torch.Tensor) -> torch.Tensor:
        if pyramid_level.shape[-2:] != range_features.shape[-2:]:
            raise ValueError(
                f"FPN level {tuple(pyramid_level.shape)} and range features {tuple(range_features.shape)} "
                "differ in size"
            )
        fused = self.range_conv(torch.cat((pyramid_level, range_features), dim=1))
        weight = torch.sigmoid(self.gate_conv(fused))
        return pyramid_level + weight * (fused - pyramid_level)


class RangeAwareFPN(nn.Module):
    """TwoWayFPN followed by a RangeAwareGate per level.

    in_channels: backbone channels per level (finest first); range_channels: REN channels per level.
    forward(features, range_features) -> tuple of out_channels tensors, one per level.
    """

    def __init__(self, in_channels: Sequence[int], range_channels: Sequence[int], out_channels: int = 256) -> None:
        super().__init__()
        if len(in_channels) != len(range_channels):
            raise ValueError(f"{len(in_channels)} backbone levels but {len(range_channels)} range levels")
        self.in_channels = tuple(in_channels)
        self.range_channels = tuple(range_channels)
        self.out_channels = out_channels
        self.fpn = TwoWayFPN(in_channels, out_channels)
        self.gates = nn.ModuleList(RangeAwareGate(out_channels, c) for c in range_channels)

    def forward(
        self, features: Sequence[torch.Tensor], range_features: Sequence[torch.Tensor]
    ) -> tuple[torch.Tensor, ...]:
        if len(range_features) != len(self.range_channels):
            raise ValueError(f"expected {len(self.range_channels)} range feature maps, got {len(range_features)}")
        levels = self.fpn(features)
        return tuple(gate(p, r) for gate, p, r in zip(self.gates, levels, range_features, strict=True))
