"""Semantic feedback into the cascade (docs/method.md, "Semantic feedback"), in place of HTC's own fused semantic head.

A 1x1 conv projects the semantic head's stride-4 concat feature to the RoI feature width. Each RoI is
RoI-aligned from the projection at the mask RoI size; that is added to the mask RoI features of every stage, and
its adaptive average pool to the box RoI size to the box RoI features of every stage (as HTC does with its
semantic embedding).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from lptpipe.model.roi_align import roi_align


class SemanticFeedback(nn.Module):
    """project(semantic_feature) once per batch, then mask_features / box_features per set of RoIs.

    Args:
        in_channels: channels of the semantic feature.
        out_channels: RoI feature width it is added to.
        stride: input-pixel stride of the semantic feature.
        mask_roi_size, box_roi_size: pooled sizes of the mask and box RoI features.
        sampling_ratio, aligned: RoIAlign settings (HTC: 0 = adaptive, aligned).
    """

    def __init__(
        self,
        in_channels: int = 512,
        out_channels: int = 256,
        stride: int = 4,
        mask_roi_size: int = 14,
        box_roi_size: int = 7,
        sampling_ratio: int = 0,
        aligned: bool = True,
    ) -> None:
        super().__init__()
        self.projection = nn.Conv2d(in_channels, out_channels, 1)
        self.stride = int(stride)
        self.mask_roi_size = int(mask_roi_size)
        self.box_roi_size = int(box_roi_size)
        self.sampling_ratio = int(sampling_ratio)
        self.aligned = bool(aligned)

    def project(self, semantic_feature: torch.Tensor) -> torch.Tensor:
        """(B, in_channels, H / stride, W / stride) -> (B, out_channels, H / stride, W / stride)."""
        if semantic_feature.ndim != 4 or semantic_feature.shape[1] != self.projection.in_channels:
            raise ValueError(
                f"semantic feature must be (B, {self.projection.in_channels}, H/{self.stride}, W/{self.stride}), "
                f"got {tuple(semantic_feature.shape)}"
            )
        return self.projection(semantic_feature)

    def mask_features(self, projected: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
        """(R, out_channels, 14, 14) for (R, 5) RoIs in input pixels."""
        return roi_align(projected, rois, self.mask_roi_size, 1.0 / self.stride, self.sampling_ratio, self.aligned)

    def box_features(self, projected: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
        """(R, out_channels, 7, 7): the mask-size RoI feature, adaptively average-pooled."""
        features = self.mask_features(projected, rois)
        if self.mask_roi_size == self.box_roi_size:  # the pool would be the identity, at a real cost on the CPU
            return features
        return F.adaptive_avg_pool2d(features, self.box_roi_size)
