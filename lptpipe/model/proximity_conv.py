"""Proximity Convolution Module (PCM): a 3x3-sized conv whose taps are the range-nearest pixels of a 5x5 window.

EfficientLPS puts it in front of the backbone stem, at full input resolution. For every pixel it looks at the
5x5 window around it, scores each neighbour by the 1-D range difference |r_neighbour - r_centre| (metric range,
recovered from the normalised channel 0), keeps the 9 lowest scores (the centre always first) and applies one
learned linear map to the 5 input channels at those 9 positions. The weights are indexed by proximity rank, not
by spatial position, so the receptive field follows the scene geometry.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit
from torch import nn

WINDOW = 5
NEIGHBOURS = 9


def nearest_window_positions(metric_range: torch.Tensor, window: int = WINDOW, k: int = NEIGHBOURS) -> torch.Tensor:
    """Window positions of the k range-nearest neighbours of every pixel, nearest first.

    metric_range: (B, 1, H, W) range in metres. Pixels outside the image read 0 m (zero padding).
    Returns (B, k, H*W) int64 indices into the row-major window (0 .. window**2 - 1). The centre scores -1 and
    always comes first; equal scores keep window order (stable sort), so the result is deterministic.
    """
    if metric_range.dim() != 4 or metric_range.shape[1] != 1:
        raise ValueError(f"metric_range must be (B, 1, H, W), got {tuple(metric_range.shape)}")
    if window % 2 != 1 or not 1 <= k <= window * window:
        raise ValueError(f"window must be odd and 1 <= k <= window**2, got window={window}, k={k}")
    if metric_range.device.type == "cpu" and metric_range.dtype in (torch.float32, torch.float64):
        positions = _nearest_positions(metric_range[:, 0].detach().contiguous().numpy(), window, k)
        return torch.from_numpy(positions)
    half = window // 2
    centre = (window * window) // 2
    scores = F.unfold(F.pad(metric_range, (half, half, half, half)), window)
    scores.sub_(scores[:, centre : centre + 1].clone()).abs_()
    scores[:, centre] = -1.0
    order = torch.sort(scores, dim=1, stable=True).indices
    del scores
    return order[:, :k].contiguous()


@njit(cache=True)
def _nearest_positions(ranges: np.ndarray, window: int, k: int) -> np.ndarray:
    """nearest_window_positions on the CPU: per pixel an insertion sort of the window's scores that keeps the k
    lowest, earlier window positions first among equals (what the stable sort gives), with the same float
    arithmetic (|neighbour - centre| in the ranges' type; 0 m outside the image)."""
    batch, height, width = ranges.shape
    half = window // 2
    centre = (window * window) // 2
    zero = ranges.dtype.type(0.0)
    out = np.empty((batch, k, height * width), dtype=np.int64)
    best_score = np.empty(k, dtype=ranges.dtype)
    best_position = np.empty(k, dtype=np.int64)
    for b in range(batch):
        for row in range(height):
            for col in range(width):
                middle = ranges[b, row, col]
                best_score[0] = -1.0
                best_position[0] = centre
                filled = 1
                for position in range(window * window):
                    if position == centre:
                        continue
                    r = row + position // window - half
                    c = col + position % window - half
                    value = ranges[b, r, c] if 0 <= r < height and 0 <= c < width else zero
                    score = abs(value - middle)
                    # Insert after every kept score <= this one (stable); drop the last when full.
                    slot = filled
                    while slot > 0 and best_score[slot - 1] > score:
                        slot -= 1
                    if slot >= k:
                        continue
                    last = min(filled, k - 1)
                    for move in range(last, slot, -1):
                        best_score[move] = best_score[move - 1]
                        best_position[move] = best_position[move - 1]
                    best_score[slot] = score
                    best_position[slot] = position
                    if filled < k:
                        filled += 1
                pixel = row * width + col
                for rank in range(k):
                    out[b, rank, pixel] = best_position[rank]
    return out


class ProximityConv(nn.Module):
    """PCM: (B, C, H, W) normalised image -> (B, out_channels, H, W).

    range_mean and range_std are the normalisation statistics of channel 0 (the range); they are buffers so a
    checkpoint carries them. No bias, norm or activation (the stem that follows has them).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        range_mean: float,
        range_std: float,
        window: int = WINDOW,
        neighbours: int = NEIGHBOURS,
    ) -> None:
        super().__init__()
        if range_std <= 0:
            raise ValueError(f"range_std must be positive, got {range_std}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.window = window
        self.neighbours = neighbours
        self.register_buffer("range_mean", torch.tensor(float(range_mean)))
        self.register_buffer("range_std", torch.tensor(float(range_std)))
        # Column c * neighbours + rank holds channel c at proximity rank `rank`.
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels * neighbours))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # The released code draws kaiming-uniform(a=sqrt(5)) on a (in, out, 3, 3) tensor and reads it as this
        # matrix, so its fan-in is out * 9; keep that bound to reproduce its initial scale.
        side = math.isqrt(self.neighbours)
        staging = torch.empty(self.in_channels, self.out_channels, side, self.neighbours // side)
        nn.init.kaiming_uniform_(staging, a=math.sqrt(5))
        with torch.no_grad():
            self.weight.copy_(staging.reshape(self.out_channels, -1))

    def metric_range(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) range in metres from the normalised channel 0 (empty pixels read the mean)."""
        return image[:, 0:1] * self.range_std + self.range_mean

    def gather_neighbours(self, image: torch.Tensor) -> torch.Tensor:
        """(B, C * k, H * W): the C normalised channels at the k range-nearest positions of every pixel."""
        batch, channels, height, width = image.shape
        half = self.window // 2
        padded_width = width + 2 * half
        with torch.no_grad():
            positions = nearest_window_positions(self.metric_range(image), self.window, self.neighbours)
            rows = torch.arange(height, device=image.device).view(height, 1)
            cols = torch.arange(width, device=image.device).view(1, width)
            pixel_offset = (rows * padded_width + cols).view(1, 1, height * width)
            window_offset = (positions // self.window) * padded_width + positions % self.window
            flat_index = (window_offset + pixel_offset).view(batch, 1, -1)
            del positions, window_offset
        padded = F.pad(image, (half, half, half, half)).flatten(2)
        gathered = torch.gather(padded, 2, flat_index.expand(batch, channels, flat_index.shape[-1]))
        return gathered.view(batch, channels * self.neighbours, height * width)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.dim() != 4 or image.shape[1] != self.in_channels:
            raise ValueError(f"expected (B, {self.in_channels}, H, W), got {tuple(image.shape)}")
        batch, _, height, width = image.shape
        out = torch.matmul(self.weight, self.gather_neighbours(image))
        return out.view(batch, self.out_channels, height, width)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, window={self.window}, neighbours={self.neighbours}, "
            f"range_mean={float(self.range_mean):.4g}, range_std={float(self.range_std):.4g}"
        )
