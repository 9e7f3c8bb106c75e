"""Shared2FC box head of one cascade stage: two shared fully connected layers, class logits, class-agnostic deltas."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class Shared2FCBoxHead(nn.Module):
    """flatten -> FC + ReLU -> FC + ReLU -> (class logits, box deltas).

    forward(roi_features (R, C, S, S)) -> (class_logits (R, num_classes + 1), deltas (R, 4)).
    Class index num_classes is background (mmdet v2's convention); the regression is class-agnostic, so one set
    of (dx, dy, dw, dh) per RoI. Initialisation as mmdet: Xavier-uniform FCs, logits N(0, 0.01), deltas
    N(0, 0.001), zero biases.

    Args:
        in_channels: RoI feature channels (the FPN width).
        roi_size: pooled RoI side.
        fc_channels: width of both FCs.
        num_classes: thing classes (10 for Panoptic nuScenes).
    """

    def __init__(self, in_channels: int, roi_size: int = 7, fc_channels: int = 1024, num_classes: int = 10) -> None:
        super().__init__()
        self.num_classes = int(num_classes)
        self.roi_size = int(roi_size)
        self.fc1 = nn.Linear(in_channels * roi_size * roi_size, fc_channels)
        self.fc2 = nn.Linear(fc_channels, fc_channels)
        self.cls_score = nn.Linear(fc_channels, num_classes + 1)
        self.bbox_pred = nn.Linear(fc_channels, 4)
        for fc in (self.fc1, self.fc2):
            nn.init.xavier_uniform_(fc.weight)
            nn.init.zeros_(fc.bias)
        nn.init.normal_(self.cls_score.weight, std=0.01)
        nn.init.zeros_(self.cls_score.bias)
        nn.init.normal_(self.bbox_pred.weight, std=0.001)
        nn.init.zeros_(self.bbox_pred.bias)

    def forward(self, roi_features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        hidden = F.relu(self.fc1(roi_features.flatten(1)))
        hidden = F.relu(self.fc2(hidden))
        return self.cls_score(hidden), self.bbox_pred(hidden)
