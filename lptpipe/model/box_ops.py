"""Axis-aligned box helpers. Boxes are (N, 4) tensors [x1, y1, x2, y2] in continuous pixel coordinates.

A box covers [x1, x2) x [y1, y2); its width is x2 - x1 (no "+1": the mmdet v2 / torchvision convention). Pixel
(row r, column c) spans [c, c + 1) x [r, r + 1), so its centre is (c + 0.5, r + 0.5).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

# Keeps IoU finite when both boxes are empty (0 / 0); far below any real pixel area.
_UNION_EPS = 1e-6


def box_dtype(feature_dtype: torch.dtype) -> torch.dtype:
    """The dtype boxes are kept in beside features of feature_dtype: float32 at least. Under bf16 autocast the
    features are bf16, which holds a coordinate of about 1000 only to within 4 pixels (8 bits of mantissa), coarser
    than a pedestrian at the lite input size (about 4 x 4 px); float64 features keep float64 boxes."""
    return torch.promote_types(feature_dtype, torch.float32)


def box_area(boxes: torch.Tensor) -> torch.Tensor:
    """(N,) areas; a box with x2 < x1 or y2 < y1 has area 0."""
    return (boxes[:, 2] - boxes[:, 0]).clamp(min=0) * (boxes[:, 3] - boxes[:, 1]).clamp(min=0)


def box_iou(boxes1: torch.Tensor, boxes2: torch.Tensor) -> torch.Tensor:
    """(N, M) intersection over union of every pair. Two empty boxes have IoU 0."""
    area1 = box_area(boxes1)
    area2 = box_area(boxes2)
    top_left = torch.maximum(boxes1[:, None, :2], boxes2[None, :, :2])
    bottom_right = torch.minimum(boxes1[:, None, 2:], boxes2[None, :, 2:])
    wh = (bottom_right - top_left).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    union = area1[:, None] + area2[None, :] - inter
    return inter / union.clamp(min=_UNION_EPS)


def clip_boxes_to_image(boxes: torch.Tensor, image_size: Sequence[int]) -> torch.Tensor:
    """Clamp x to [0, W] and y to [0, H]; image_size is (H, W)."""
    height, width = int(image_size[0]), int(image_size[1])
    x = boxes[..., 0::2].clamp(min=0, max=width)
    y = boxes[..., 1::2].clamp(min=0, max=height)
    return torch.stack((x[..., 0], y[..., 0], x[..., 1], y[..., 1]), dim=-1)


def remove_small_boxes(boxes: torch.Tensor, min_size: float) -> torch.Tensor:
    """Indices (ascending) of the boxes whose width and height are both strictly greater than min_size.

    Strict, as mmdet's RPN does it: with min_size 0 this drops boxes squashed to zero size by clipping.
    """
    widths = boxes[:, 2] - boxes[:, 0]
    heights = boxes[:, 3] - boxes[:, 1]
    return torch.nonzero((widths > min_size) & (heights > min_size)).flatten()


def boxes_to_rois(boxes: Sequence[torch.Tensor]) -> torch.Tensor:
    """Per-image (N_i, 4) boxes -> (sum N_i, 5) RoIs [image index, x1, y1, x2, y2]."""
    if len(boxes) == 0:
        raise ValueError("boxes_to_rois needs at least one image's boxes")
    parts = [
        torch.cat((torch.full_like(b[:, :1], float(i)), b), dim=1) for i, b in enumerate(boxes)
    ]
    return torch.cat(parts, dim=0)
