"""HTC mask head of one cascade stage, with mask information flow from the previous stages' heads."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class HTCMaskHead(nn.Module):
    """[conv_res(prev) +] 4 x (conv3x3 + ReLU) -> deconv 2x2 stride 2 + ReLU -> 1x1 per-class mask logits.

    forward(roi_features, previous=None, return_logits=True) -> (logits or None, feature)
        roi_features: (R, C_in, S, S) mask RoI features (S = 14).
        previous: the `feature` returned by the previous stage's head on the same RoI features; required when
            the head was built with_conv_res (stages >= 2), which adds ReLU(conv1x1(previous)) to its input.
        logits: (R, num_classes, 2 S, 2 S), one channel per thing class; None when return_logits is False
            (a head run only to feed the next one).
        feature: (R, conv_channels, S, S), the output of the last 3x3 conv (before the deconv).
    Initialisation: Kaiming-normal (fan_out, ReLU) weights and zero biases, as mmdet's ConvModule / FCN head.

    Args:
        in_channels: RoI feature channels.
        conv_channels: width of the convs.
        num_classes: thing classes.
        num_convs: 3x3 convs.
        with_conv_res: take the previous head's feature (False for stage 1).
    """

    def __init__(
        self,
        in_channels: int,
        conv_channels: int = 256,
        num_classes: int = 10,
        num_convs: int = 4,
        with_conv_res: bool = False,
    ) -> None:
        super().__init__()
        self.num_classes = int(num_classes)
        self.with_conv_res = bool(with_conv_res)
        self.conv_res = nn.Conv2d(conv_channels, in_channels, 1) if with_conv_res else None
        convs = []
        for i in range(num_convs):
            convs.append(nn.Conv2d(in_channels if i == 0 else conv_channels, conv_channels, 3, padding=1))
        self.convs = nn.ModuleList(convs)
        self.upsample = nn.ConvTranspose2d(conv_channels, conv_channels, 2, stride=2)
        self.conv_logits = nn.Conv2d(conv_channels, num_classes, 1)
        for module in self.modules():
            if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(module.bias)

    def forward(
        self, roi_features: torch.Tensor, previous: torch.Tensor | None = None, return_logits: bool = True
    ) -> tuple[torch.Tensor | None, torch.Tensor]:
        x = roi_features
        if self.conv_res is not None:
            if previous is None:
                raise ValueError("this mask head has information flow: pass the previous head's feature")
            x = x + F.relu(self.conv_res(previous))
        elif previous is not None:
            raise ValueError("this mask head has no conv_res (stage 1): it takes no previous feature")
        for conv in self.convs:
            x = F.relu(conv(x))
        feature = x
        if not return_logits:
            return None, feature
        logits = self.conv_logits(F.relu(self.upsample(feature)))
        return logits, feature
