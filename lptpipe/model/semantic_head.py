"""Scale-invariant semantic head of EfficientLPS (EfficientPS's DPC / LSFE / MC head with range guidance).

Large-scale context: DPC on P32 (range-guided) and P16. Small-scale features: LSFE on P8 (range-guided) and P4.
Mismatch correction (MC) modules carry the coarse context down: M8 = MC(D16 + up(D32)), L8 = LSFE(P8) + M8,
M4 = MC(L8), L4 = LSFE(P4) + M4. The stride-4 concat [L4, up L8, up D16, up D32] (4 x head_channels) is the
semantic feature the instance head feeds back on; a 1x1 conv gives the logits, bilinearly upsampled to the input.
As in the released EfficientLPS code, both DPCs concatenate the raw input (not the first dilated branch). Offsets:
off32 = conv3x3(REN stride-32 features), off8 = conv3x3(REN stride-8 features), 2 channels (d_x, d_y) each.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from lptpipe.model.efficientnet import LEAKY_SLOPE
from lptpipe.model.fpn import ConvUnit
from lptpipe.model.range_guided_conv import RangeGuidedDepthwiseConv

# (row, column) dilations of the DPC branches: x_u, then three branches on x_u, then one on the (18, 15) branch.
DPC_DILATIONS: tuple[tuple[int, int], ...] = ((1, 6), (1, 1), (6, 21), (18, 15), (6, 3))
DPC_MAX_DILATION = 24.0
LSFE_MAX_DILATION = 3.0


def upsample(x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)


class SeparableConvUnit(nn.Sequential):
    """Depthwise k x k conv unit then pointwise 1x1 conv unit (each conv, BN, LeakyReLU)."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel: int = 3, dilation: int | tuple[int, int] = 1
    ) -> None:
        super().__init__()
        self.depthwise = ConvUnit(in_channels, in_channels, kernel, dilation, groups=in_channels)
        self.pointwise = ConvUnit(in_channels, out_channels, 1)


class LSFE(nn.Module):
    """Large-scale feature extractor: 2 separable 3x3 units; range-guided: shift -> 1x1 unit -> 2 separable units."""

    def __init__(self, in_channels: int, out_channels: int, max_dilation: float | None = None) -> None:
        super().__init__()
        self.range_guided = max_dilation is not None
        first_in = in_channels
        if max_dilation is not None:
            self.shift = RangeGuidedDepthwiseConv(in_channels, max_dilation)
            self.reduce = ConvUnit(in_channels, out_channels)
            first_in = out_channels
        self.convs = nn.Sequential(
            SeparableConvUnit(first_in, out_channels), SeparableConvUnit(out_channels, out_channels)
        )

    def forward(self, x: torch.Tensor, offsets: torch.Tensor | None = None) -> torch.Tensor:
        if self.range_guided:
            if offsets is None:
                raise ValueError("a range-guided LSFE needs offsets")
            x = self.reduce(self.shift(x, offsets))
        return self.convs(x)


class DPC(nn.Module):
    """Dense prediction cell, EfficientLPS variant (raw input concatenated).

    x_u = sep(x, (1, 6)); b1 = sep(x_u, (1, 1)); b2 = sep(x_u, (6, 21)); b3 = sep(x_u, (18, 15));
    b4 = sep(b3, (6, 3)); out = unit1x1(concat[x, b1, b2, b3, b4]). Range-guided: a 6th branch
    merge(concat[unit1x1(shift_a(x)), unit1x1(shift_b(x_u))]) joins the concat. The released code feeds both
    shifted maps through the same 1x1 unit and leaves its second one unused; lptpipe gives each its own.
    """

    def __init__(
        self,
        channels: int,
        out_channels: int,
        max_dilation: float | None = None,
        dilations: Sequence[tuple[int, int]] = DPC_DILATIONS,
    ) -> None:
        super().__init__()
        if len(dilations) != 5:
            raise ValueError(f"DPC needs 5 dilations, got {len(dilations)}")
        self.range_guided = max_dilation is not None
        self.branches = nn.ModuleList(SeparableConvUnit(channels, channels, 3, d) for d in dilations)
        concat_channels = 5 * channels
        if max_dilation is not None:
            half = channels // 2
            self.shift_input = RangeGuidedDepthwiseConv(channels, max_dilation)
            self.shift_context = RangeGuidedDepthwiseConv(channels, max_dilation)
            self.project_input = ConvUnit(channels, half)
            self.project_context = ConvUnit(channels, half)
            self.merge = ConvUnit(2 * half, channels)
            concat_channels += channels
        self.project = ConvUnit(concat_channels, out_channels)

    def forward(self, x: torch.Tensor, offsets: torch.Tensor | None = None) -> torch.Tensor:
        context = self.branches[0](x)
        b1 = self.branches[1](context)
        b2 = self.branches[2](context)
        b3 = self.branches[3](context)
        b4 = self.branches[4](b3)
        parts = [x, b1, b2, b3, b4]
        if self.range_guided:
            if offsets is None:
                raise ValueError("a range-guided DPC needs offsets")
            a = self.project_input(self.shift_input(x, offsets))
            b = self.project_context(self.shift_context(context, offsets))
            parts.append(self.merge(torch.cat((a, b), dim=1)))
        return self.project(torch.cat(parts, dim=1))


class MC(nn.Module):
    """Mismatch correction: 2 separable 3x3 units, then bilinear upsampling (x2) to the finer level's size."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.convs = nn.Sequential(SeparableConvUnit(channels, channels), SeparableConvUnit(channels, channels))

    def forward(self, x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
        return upsample(self.convs(x), size)


class SemanticHead(nn.Module):
    """forward(features, range_features, output_size) -> (logits, feature).

    features: the 4 FPN levels (strides 4, 8, 16, 32), in_channels each. range_features: the 4 REN maps at the
    same strides (only strides 8 and 32 are read; ignored when range_guided is False). logits:
    (B, num_classes, *output_size); feature: (B, 4 * head_channels, H4, W4), the stride-4 concat.
    range_channels: (REN stride-8 channels, REN stride-32 channels). range_guided=False gives the EfficientPS
    layout (no offsets, plain DPC and LSFE).
    """

    def __init__(
        self,
        num_classes: int,
        in_channels: int = 256,
        head_channels: int = 128,
        range_channels: tuple[int, int] = (8, 128),
        range_guided: bool = True,
        dpc_max_dilation: float = DPC_MAX_DILATION,
        lsfe_max_dilation: float = LSFE_MAX_DILATION,
    ) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.in_channels = in_channels
        self.head_channels = head_channels
        self.feature_channels = 4 * head_channels
        self.range_guided = range_guided
        dpc_dil = dpc_max_dilation if range_guided else None
        lsfe_dil = lsfe_max_dilation if range_guided else None
        if range_guided:
            # No bias (the released code has one): the min-max normalisation of the offsets cancels any constant,
            # so a bias would never receive a gradient.
            self.offset8 = nn.Conv2d(range_channels[0], 2, 3, padding=1, bias=False)
            self.offset32 = nn.Conv2d(range_channels[1], 2, 3, padding=1, bias=False)
        self.dpc32 = DPC(in_channels, head_channels, dpc_dil)
        self.dpc16 = DPC(in_channels, head_channels)
        self.lsfe8 = LSFE(in_channels, head_channels, lsfe_dil)
        self.lsfe4 = LSFE(in_channels, head_channels)
        self.mc16 = MC(head_channels)
        self.mc8 = MC(head_channels)
        self.logits = nn.Conv2d(self.feature_channels, num_classes, 1)
        self._init_weights()

    def _init_weights(self) -> None:
        for name, module in self.named_modules():
            if not isinstance(module, nn.Conv2d) or name.startswith("offset"):
                continue  # offset convs keep PyTorch's default init, as in the released code
            if name == "logits":
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            else:
                nn.init.kaiming_normal_(module.weight, a=LEAKY_SLOPE, mode="fan_out", nonlinearity="leaky_relu")
            if module.bias is not None:
                nn.init.zeros_(module.bias)

    def forward(
        self,
        features: Sequence[torch.Tensor],
        range_features: Sequence[torch.Tensor] | None,
        output_size: Sequence[int],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if len(features) != 4:
            raise ValueError(f"expected 4 FPN levels, got {len(features)}")
        p4, p8, p16, p32 = features
        off8 = off32 = None
        if self.range_guided:
            if range_features is None or len(range_features) != 4:
                raise ValueError("a range-guided semantic head needs the 4 REN feature maps")
            off8 = self.offset8(range_features[1])
            off32 = self.offset32(range_features[3])
        d32 = self.dpc32(p32, off32)
        d16 = self.dpc16(p16)
        l8 = self.lsfe8(p8, off8) + self.mc16(d16 + upsample(d32, d16.shape[-2:]), p8.shape[-2:])
        l4 = self.lsfe4(p4) + self.mc8(l8, p4.shape[-2:])
        size4 = l4.shape[-2:]
        feature = torch.cat((l4, upsample(l8, size4), upsample(d16, size4), upsample(d32, size4)), dim=1)
        logits = upsample(self.logits(feature), output_size)
        return logits, feature
