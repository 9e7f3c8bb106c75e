"""The dense part of EfficientLPT: PCM + EfficientNet backbone, Range Encoder Network, range-aware 2-way FPN and
the range-guided semantic head, composed from their modules (the instance head and fusion are built elsewhere).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from lptpipe.model.efficientnet import EfficientNetFeatures, range_encoder
from lptpipe.model.range_aware_fpn import RangeAwareFPN
from lptpipe.model.semantic_head import SemanticHead

LEVEL_STRIDES = (4, 8, 16, 32)


class DenseOutput(NamedTuple):
    """pyramid: FPN levels "p4", "p8", "p16", "p32" (fpn_channels each); range_features: REN maps "r4" .. "r32";
    semantic_logits: (B, num_classes, H, W); semantic_feature: (B, 4 * head_channels, H / 4, W / 4)."""

    pyramid: dict[str, torch.Tensor]
    range_features: dict[str, torch.Tensor]
    semantic_logits: torch.Tensor
    semantic_feature: torch.Tensor


class EfficientLPTDense(nn.Module):
    """forward(image) -> DenseOutput for a normalised (B, C, H, W) range image (channel 0 = range).

    The REN reads channel 0 only. H and W need not be multiples of 32: every stage uses TF 'same' padding, so
    backbone and REN feature sizes agree and the logits are resized to (H, W).
    """

    def __init__(
        self,
        backbone: EfficientNetFeatures,
        range_encoder: EfficientNetFeatures,
        neck: RangeAwareFPN,
        semantic_head: SemanticHead,
    ) -> None:
        super().__init__()
        if tuple(neck.in_channels) != tuple(backbone.out_channels):
            raise ValueError(f"neck expects {neck.in_channels} channels, backbone gives {backbone.out_channels}")
        if tuple(neck.range_channels) != tuple(range_encoder.out_channels):
            raise ValueError(f"neck expects range {neck.range_channels}, REN gives {range_encoder.out_channels}")
        if range_encoder.in_channels != 1:
            raise ValueError(f"the REN reads the range channel only, got in_channels={range_encoder.in_channels}")
        if semantic_head.in_channels != neck.out_channels:
            raise ValueError(f"semantic head expects {semantic_head.in_channels}, neck gives {neck.out_channels}")
        self.backbone = backbone
        self.range_encoder = range_encoder
        self.neck = neck
        self.semantic_head = semantic_head
        self.in_channels = backbone.in_channels
        self.fpn_channels = neck.out_channels
        self.semantic_feature_channels = semantic_head.feature_channels
        self.num_classes = semantic_head.num_classes

    def forward(self, image: torch.Tensor) -> DenseOutput:
        if image.dim() != 4 or image.shape[1] != self.in_channels:
            raise ValueError(f"expected a (B, {self.in_channels}, H, W) image, got {tuple(image.shape)}")
        range_maps = self.range_encoder(image[:, 0:1])
        pyramid = self.neck(self.backbone(image), range_maps)
        logits, feature = self.semantic_head(pyramid, range_maps, image.shape[-2:])
        return DenseOutput(
            pyramid={f"p{s}": p for s, p in zip(LEVEL_STRIDES, pyramid, strict=True)},
            range_features={f"r{s}": r for s, r in zip(LEVEL_STRIDES, range_maps, strict=True)},
            semantic_logits=logits,
            semantic_feature=feature,
        )


def efficientlpt_dense(
    range_mean: float,
    range_std: float,
    num_classes: int = 16,
    width_multiplier: float = 1.6,
    depth_multiplier: float = 2.2,
    in_channels: int = 5,
    fpn_channels: int = 256,
    head_channels: int = 128,
    proximity: bool = True,
    range_guided: bool = True,
) -> EfficientLPTDense:
    """Build the dense part; the defaults are the paper's B5 setup (256-channel FPN, 128-channel head).

    width_multiplier, depth_multiplier: EfficientNet compound scaling (efficientnet.EFFICIENTNET_SCALING).

    range_mean, range_std: normalisation statistics of the range channel (the PCM recovers metres with them).
    """
    backbone = EfficientNetFeatures(
        width_multiplier, depth_multiplier, in_channels, (range_mean, range_std) if proximity else None
    )
    ren = range_encoder(1)
    neck = RangeAwareFPN(backbone.out_channels, ren.out_channels, fpn_channels)
    head = SemanticHead(
        num_classes,
        in_channels=fpn_channels,
        head_channels=head_channels,
        range_channels=(ren.out_channels[1], ren.out_channels[3]),
        range_guided=range_guided,
    )
    return EfficientLPTDense(backbone, ren, neck, head)
