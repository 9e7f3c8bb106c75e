"""Every detection's mask logits pasted into its box at once: fusion step 2 (lptpipe.model.fusion) for all boxes.

The pasted logits of detection d cover its pixel range (fusion.box_pixel_range), rows x cols pixels, and lie
row-major in one flat array at offsets[d] .. offsets[d + 1]. The grid_sample calls take the detections in chunks
padded to the chunk's largest box, so that one call serves many boxes while the padding stays bounded; each pasted
value is the one fusion.paste_mask_logits gives for that box alone (the same grid coordinates, the same kernel).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

# A chunk's padded grid holds at most this many samples (about 32 MB of grid and 16 MB of output in float32).
_MAX_CHUNK_SAMPLES = 1 << 22


@dataclass(frozen=True)
class PastedMasks:
    """Ragged pasted logits: detection d covers rows row0[d]:row1[d] and columns col0[d]:col1[d] (end-exclusive,
    empty where end <= start), its values at logits[offsets[d]:offsets[d + 1]] row-major."""

    row0: np.ndarray
    row1: np.ndarray
    col0: np.ndarray
    col1: np.ndarray
    offsets: np.ndarray
    logits: torch.Tensor

    @property
    def heights(self) -> np.ndarray:
        return np.maximum(self.row1 - self.row0, 0)

    @property
    def widths(self) -> np.ndarray:
        return np.maximum(self.col1 - self.col0, 0)

    def pixel_index(self, image_width: int) -> np.ndarray:
        """Flat image index (row * width + col) of every pasted value, in the order of `logits`."""
        return _pixel_index(self.row0, self.col0, self.heights, self.widths, self.offsets, int(image_width))


def box_pixel_ranges(boxes: torch.Tensor, image_size: Sequence[int]) -> np.ndarray:
    """(D, 4) int64 (row0, row1, col0, col1): fusion.box_pixel_range of every box, in the same double arithmetic."""
    height, width = int(image_size[0]), int(image_size[1])
    coords = boxes.detach().cpu().double().numpy().reshape(-1, 4)

    def first_centre_at_or_after(v: np.ndarray, limit: int) -> np.ndarray:
        return np.minimum(np.maximum(np.ceil(v - 0.5), 0), limit).astype(np.int64)

    return np.stack(
        [
            first_centre_at_or_after(coords[:, 1], height),
            first_centre_at_or_after(coords[:, 3], height),
            first_centre_at_or_after(coords[:, 0], width),
            first_centre_at_or_after(coords[:, 2], width),
        ],
        axis=1,
    )


def _chunks(sizes: np.ndarray) -> list[tuple[int, int]]:
    """Consecutive (start, end) runs of detections whose padded grid stays under _MAX_CHUNK_SAMPLES."""
    runs, start, rows, cols = [], 0, 0, 0
    for d, (r, c) in enumerate(sizes):
        grown_rows, grown_cols = max(rows, int(r)), max(cols, int(c))
        if d > start and (d - start + 1) * grown_rows * grown_cols > _MAX_CHUNK_SAMPLES:
            runs.append((start, d))
            start, grown_rows, grown_cols = d, int(r), int(c)
        rows, cols = grown_rows, grown_cols
    if len(sizes):
        runs.append((start, len(sizes)))
    return runs


def paste_all_mask_logits(logits: torch.Tensor, boxes: torch.Tensor, image_size: Sequence[int]) -> PastedMasks:
    """(D, M, M) mask logits and (D, 4) boxes -> PastedMasks, float32 (fusion.paste_mask_logits of each box)."""
    ranges = box_pixel_ranges(boxes, image_size)
    row0, row1, col0, col1 = (ranges[:, i] for i in range(4))
    heights, widths = np.maximum(row1 - row0, 0), np.maximum(col1 - col0, 0)
    offsets = np.concatenate([[0], np.cumsum(heights * widths)]).astype(np.int64)
    device = logits.device
    logits = logits.float()
    coords = boxes.detach().cpu().double().numpy().reshape(-1, 4)
    # As paste_mask_logits: the box corners as float32 values, the box size in double, then cast.
    x1 = torch.from_numpy(coords[:, 0].astype(np.float32)).to(device)
    y1 = torch.from_numpy(coords[:, 1].astype(np.float32)).to(device)
    box_w = torch.from_numpy(np.maximum(coords[:, 2] - coords[:, 0], 1e-6).astype(np.float32)).to(device)
    box_h = torch.from_numpy(np.maximum(coords[:, 3] - coords[:, 1], 1e-6).astype(np.float32)).to(device)
    parts = []
    for start, end in _chunks(np.stack([heights, widths], axis=1)):
        rows, cols = int(heights[start:end].max(initial=0)), int(widths[start:end].max(initial=0))
        if rows == 0 or cols == 0:
            continue
        span = slice(start, end)
        first_col = torch.from_numpy(col0[span].astype(np.float32)).to(device)[:, None]
        first_row = torch.from_numpy(row0[span].astype(np.float32)).to(device)[:, None]
        col_steps = torch.arange(cols, dtype=torch.float32, device=device)[None, :]
        row_steps = torch.arange(rows, dtype=torch.float32, device=device)[None, :]
        xs = (first_col + col_steps + 0.5 - x1[span, None]) / box_w[span, None] * 2 - 1
        ys = (first_row + row_steps + 0.5 - y1[span, None]) / box_h[span, None] * 2 - 1
        grid = torch.stack(torch.broadcast_tensors(xs[:, None, :], ys[:, :, None]), dim=-1)  # (n, rows, cols, 2)
        pasted = F.grid_sample(
            logits[span, None], grid, mode="bilinear", padding_mode="border", align_corners=False
        )[:, 0]
        for i, d in enumerate(range(start, end)):
            if heights[d] and widths[d]:
                parts.append(pasted[i, : heights[d], : widths[d]].reshape(-1))
    flat = torch.cat(parts) if parts else torch.zeros(0, dtype=torch.float32, device=device)
    return PastedMasks(row0, row1, col0, col1, offsets, flat)


def _pixel_index(
    row0: np.ndarray, col0: np.ndarray, heights: np.ndarray, widths: np.ndarray, offsets: np.ndarray, width: int
) -> np.ndarray:
    sizes = heights * widths
    position = np.arange(offsets[-1]) - np.repeat(offsets[:-1], sizes)  # within its detection, row-major
    box_width = np.repeat(np.maximum(widths, 1), sizes)
    rows = np.repeat(row0, sizes) + position // box_width
    cols = np.repeat(col0, sizes) + position % box_width
    return (rows * width + cols).astype(np.int64)
