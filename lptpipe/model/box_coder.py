"""Box <-> regression-delta coding (R-CNN parametrisation) with normalising means and standard deviations.

For a reference box (centre px, py, size pw, ph) and a target (gx, gy, gw, gh):
    d = ((gx - px) / pw, (gy - py) / ph, log(gw / pw), log(gh / ph)), stored as (d - means) / stds.
Decoding inverts it; dw and dh are clamped from above at log(1000 / 16) first, as torchvision does, so a wild
prediction cannot overflow exp().
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from lptpipe.model.box_ops import clip_boxes_to_image

DEFAULT_SCALE_CLAMP = math.log(1000.0 / 16)


class BoxCoder:
    """Encodes targets relative to reference boxes and decodes predicted deltas back to boxes.

    Args:
        means, stds: per-coordinate (dx, dy, dw, dh) normalisation; the RPN uses (0,0,0,0) / (1,1,1,1), the HTC
            stages (0.1, 0.1, 0.2, 0.2), (0.05, 0.05, 0.1, 0.1) and (0.033, 0.033, 0.067, 0.067).
        scale_clamp: upper clamp of the decoded dw, dh (before exp).
    """

    def __init__(
        self,
        means: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
        stds: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
        scale_clamp: float = DEFAULT_SCALE_CLAMP,
    ) -> None:
        if len(means) != 4 or len(stds) != 4 or any(s <= 0 for s in stds):
            raise ValueError(f"BoxCoder needs 4 means and 4 positive stds, got {means} / {stds}")
        self.means = tuple(float(m) for m in means)
        self.stds = tuple(float(s) for s in stds)
        self.scale_clamp = float(scale_clamp)

    def _stats(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        means = torch.tensor(self.means, dtype=like.dtype, device=like.device)
        stds = torch.tensor(self.stds, dtype=like.dtype, device=like.device)
        return means, stds

    def encode(self, reference: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """(N, 4) reference boxes and (N, 4) target boxes -> (N, 4) normalised deltas."""
        pw = reference[:, 2] - reference[:, 0]
        ph = reference[:, 3] - reference[:, 1]
        px = reference[:, 0] + 0.5 * pw
        py = reference[:, 1] + 0.5 * ph
        gw = target[:, 2] - target[:, 0]
        gh = target[:, 3] - target[:, 1]
        gx = target[:, 0] + 0.5 * gw
        gy = target[:, 1] + 0.5 * gh
        deltas = torch.stack(((gx - px) / pw, (gy - py) / ph, torch.log(gw / pw), torch.log(gh / ph)), dim=1)
        means, stds = self._stats(deltas)
        return (deltas - means) / stds

    def decode(
        self, reference: torch.Tensor, deltas: torch.Tensor, image_size: Sequence[int] | None = None
    ) -> torch.Tensor:
        """(N, 4) reference boxes and (N, 4) normalised deltas -> (N, 4) boxes, clipped to image_size (H, W)
        when it is given."""
        means, stds = self._stats(deltas)
        deltas = deltas * stds + means
        pw = reference[:, 2] - reference[:, 0]
        ph = reference[:, 3] - reference[:, 1]
        px = reference[:, 0] + 0.5 * pw
        py = reference[:, 1] + 0.5 * ph
        dw = deltas[:, 2].clamp(max=self.scale_clamp)
        dh = deltas[:, 3].clamp(max=self.scale_clamp)
        cx = px + deltas[:, 0] * pw
        cy = py + deltas[:, 1] * ph
        w = pw * torch.exp(dw)
        h = ph * torch.exp(dh)
        boxes = torch.stack((cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h), dim=1)
        if image_size is not None:
            boxes = clip_boxes_to_image(boxes, image_size)
        return boxes

    def __repr__(self) -> str:
        return f"BoxCoder(means={self.means}, stds={self.stds}, scale_clamp={self.scale_clamp:.4f})"
