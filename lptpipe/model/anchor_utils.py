"""Anchor boxes for each FPN level (mmdet's AnchorGenerator layout, without rounding).

At a level of stride s, every location (row i, column j) carries one anchor per (ratio, scale) pair, centred at
(j * s, i * s) with width s * scale / sqrt(ratio) and height s * scale * sqrt(ratio) (ratio = height / width).
The defaults (scale 8, ratios 0.5 / 1 / 2, strides 4 / 8 / 16 / 32) give base sizes 32 / 64 / 128 / 256 px with
3 anchors per location. Anchors are ordered location-major (row, then column) and, within a location,
ratio-major then scale, which is the order the RPN head's (B, A, H, W) outputs flatten to.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


class AnchorGenerator:
    """Makes the anchors of every level for given feature-map sizes.

    Args:
        strides: input-pixel stride of each level, finest first.
        scales: anchor side in units of the stride (octave scales), 8 in the paper.
        ratios: height / width ratios.
    """

    def __init__(
        self,
        strides: Sequence[int] = (4, 8, 16, 32),
        scales: Sequence[float] = (8.0,),
        ratios: Sequence[float] = (0.5, 1.0, 2.0),
    ) -> None:
        if not strides or not scales or not ratios:
            raise ValueError("AnchorGenerator needs at least one stride, scale and ratio")
        if any(r <= 0 for r in ratios) or any(s <= 0 for s in scales):
            raise ValueError(f"AnchorGenerator: scales {scales} and ratios {ratios} must be positive")
        self.strides = tuple(int(s) for s in strides)
        self.scales = tuple(float(s) for s in scales)
        self.ratios = tuple(float(r) for r in ratios)

    @property
    def num_anchors_per_location(self) -> int:
        return len(self.scales) * len(self.ratios)

    def base_anchors(self, stride: int, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
        """(A, 4) anchors of one location centred at the origin."""
        ratios = torch.tensor(self.ratios, dtype=torch.float64)
        scales = torch.tensor(self.scales, dtype=torch.float64)
        h_ratios = torch.sqrt(ratios)
        widths = (stride / h_ratios[:, None] * scales[None, :]).reshape(-1)
        heights = (stride * h_ratios[:, None] * scales[None, :]).reshape(-1)
        anchors = torch.stack((-0.5 * widths, -0.5 * heights, 0.5 * widths, 0.5 * heights), dim=1)
        return anchors.to(dtype=dtype, device=device)

    def grid_anchors(
        self, feature_sizes: Sequence[Sequence[int]], dtype: torch.dtype = torch.float32, device=None
    ) -> list[torch.Tensor]:
        """One (H_l * W_l * A, 4) tensor per level for the given (H_l, W_l) feature sizes."""
        if len(feature_sizes) != len(self.strides):
            raise ValueError(f"AnchorGenerator: {len(feature_sizes)} feature sizes for {len(self.strides)} strides")
        levels = []
        for (height, width), stride in zip(feature_sizes, self.strides, strict=True):
            base = self.base_anchors(stride, dtype=torch.float64)
            shift_x = torch.arange(int(width), dtype=torch.float64) * stride
            shift_y = torch.arange(int(height), dtype=torch.float64) * stride
            yy, xx = torch.meshgrid(shift_y, shift_x, indexing="ij")
            shifts = torch.stack((xx, yy, xx, yy), dim=-1).reshape(-1, 1, 4)
            levels.append((shifts + base[None]).reshape(-1, 4).to(dtype=dtype, device=device))
        return levels

    def __repr__(self) -> str:
        return f"AnchorGenerator(strides={self.strides}, scales={self.scales}, ratios={self.ratios})"
