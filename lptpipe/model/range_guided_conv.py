"""Range-guided depthwise atrous conv of the EfficientLPS semantic head: a 3x3 depthwise kernel with a per-pixel,
per-axis dilation predicted from the Range Encoder Network.

Tap (dy, dx) in {-1, 0, 1}^2 of pixel (row, col) reads the input at (row + dy * (1 + d_y), col + dx * (1 + d_x)),
with bilinear interpolation and zeros outside the image. d_x and d_y are the two channels of an offset map,
min-max normalised to [0, max_dilation]: over the whole batch in training, as the released code does (or over each
image, per_image_in_training, so that a batch split over processes trains as the whole: training.per_triplet), and
over each image in evaluation mode, where the released code tests one image at a time; so a prediction does not
depend on what else shares its batch (infer.batch_size, the flip test's second view). The released code does
the sampling with flattened-index arithmetic whose row indexing is skewed; this is the intended behaviour,
built on grid_sample.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def normalise_offsets(offsets: torch.Tensor, max_dilation: float, per_image: bool = False) -> torch.Tensor:
    """(B, 2, H, W) raw offsets -> per-channel min-max over the whole batch (per_image: over each image),
    scaled to [0, max_dilation].

    A channel that is constant over what it is normalised over maps to 0 (plain 3x3 taps) instead of dividing
    by zero.
    """
    if offsets.dim() != 4 or offsets.shape[1] != 2:
        raise ValueError(f"offsets must be (B, 2, H, W), got {tuple(offsets.shape)}")
    dims = (2, 3) if per_image else (0, 2, 3)
    low = offsets.amin(dim=dims, keepdim=True)
    span = offsets.amax(dim=dims, keepdim=True) - low
    safe_span = torch.where(span > 0, span, torch.ones_like(span))
    return (offsets - low) / safe_span * max_dilation


def range_guided_depthwise_conv(x: torch.Tensor, weight: torch.Tensor, dilation: torch.Tensor) -> torch.Tensor:
    """Depthwise 3x3 conv (cross-correlation, like F.conv2d) with extra dilation per pixel.

    x: (B, C, H, W); weight: (C, 1, 3, 3); dilation: (B, 2, H, W) with channel 0 = d_x (columns) and
    channel 1 = d_y (rows), the dilation being 1 + d. With d = 0 this is F.conv2d(x, weight, padding=1, groups=C).
    """
    batch, channels, height, width = x.shape
    if weight.shape != (channels, 1, 3, 3):
        raise ValueError(f"weight must be ({channels}, 1, 3, 3), got {tuple(weight.shape)}")
    if dilation.shape != (batch, 2, height, width):
        raise ValueError(f"dilation must be ({batch}, 2, {height}, {width}), got {tuple(dilation.shape)}")
    # Sample positions need at least fp32: in fp16 a column near 512 is only resolved to 0.25 pixel.
    compute = torch.promote_types(x.dtype, torch.float32)
    source = x.to(compute)
    dilation = dilation.to(compute)
    rows = torch.arange(height, device=x.device, dtype=compute).view(1, height, 1)
    cols = torch.arange(width, device=x.device, dtype=compute).view(1, 1, width)
    step_x = 1.0 + dilation[:, 0]
    step_y = 1.0 + dilation[:, 1]
    taps = weight.view(channels, 9)
    out = None
    # One grid_sample per tap keeps the peak memory at a few copies of x when no gradient is recorded.
    for tap in range(9):
        dy, dx = tap // 3 - 1, tap % 3 - 1
        sample_col = cols + dx * step_x
        sample_row = rows + dy * step_y
        # align_corners=False: pixel p sits at normalised (2p + 1) / size - 1, valid for any size >= 1.
        grid = torch.stack(((2.0 * sample_col + 1.0) / width - 1.0, (2.0 * sample_row + 1.0) / height - 1.0), dim=-1)
        sampled = F.grid_sample(source, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        term = sampled * taps[:, tap].view(1, channels, 1, 1).to(compute)
        out = term if out is None else out + term
    return out.to(x.dtype)


class RangeGuidedDepthwiseConv(nn.Module):
    """Learnable (C, 1, 3, 3) kernel, no bias; forward(x, offsets) with raw (B, 2, H, W) offsets at x's size,
    normalised over the batch in training (over each image with per_image_in_training) and over each image in
    evaluation mode."""

    def __init__(self, channels: int, max_dilation: float) -> None:
        super().__init__()
        self.channels = channels
        self.max_dilation = max_dilation
        self.per_image_in_training = False
        self.weight = nn.Parameter(torch.empty(channels, 1, 3, 3))
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))

    def forward(self, x: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        per_image = self.per_image_in_training or not self.training
        dilation = normalise_offsets(offsets, self.max_dilation, per_image=per_image)
        return range_guided_depthwise_conv(x, self.weight, dilation)

    def extra_repr(self) -> str:
        return f"{self.channels}, max_dilation={self.max_dilation}"
