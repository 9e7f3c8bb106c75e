"""Mask redraw (infer.range_gate): a detection's mask redrawn from the range image inside its box.

Not part of EfficientLPT (off unless infer.range_gate > 0; experiments/LOG.md, "Range-gated masks"). A mask
head on stride-4 features draws an object of a few pixels (a pedestrian is about 8 x 9 px at 64 x 1024) on
2 x 2 cells and gets it wrong, while the range image already separates it from what lies behind: inside the
box, the object's points are those at about its own distance. So:

1. reference range: the median range of the pixels the network's own mask covers, or, where it covers no pixel
   with a point, the first quartile of the box's ranges (the object is in front of its background);
2. the object's width across the line of sight: box width x reference range x the angle of a column (the image
   spans 360 degrees); depth tolerance: that width, at least min_depth metres (objects are about as deep as
   they are wide, so a car keeps its whole side and a pedestrian loses the wall behind it);
3. a pixel of the box without a point, or nearer or farther than the tolerance from the reference range, leaves
   the mask (its logit is lowered to at most -MARGIN);
4. for an object narrower than fill_width metres the pixels within the tolerance also enter it (their logits are
   raised to at least +MARGIN): its mask is drawn from the range image alone. Only narrow objects, because the
   box of a wide one also holds the ground it stands on at its own range, within its wider tolerance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from numba import njit

from lptpipe.model.preprocess import footprint_sources

# The logit a gated pixel is pushed to at least (sigmoid 0.88), and the one a pixel that leaves the mask is pushed
# to at most: beyond the mask threshold either way, and in the fusion ML_A = 4 x logit = +-8, an instance term
# that outbids stuff logits of a few units even where the class's semantic logit is negative.
MARGIN = 2.0


def input_ranges(image: np.ndarray, input_size: Sequence[int]) -> torch.Tensor:
    """(h, w) float32 metres at the network input size: the range of the point each input pixel stands for.

    image: (5, H, W) native range image (range -1 on empty pixels). Each input pixel reads the pixel of its
    footprint that its labels read (lptpipe.model.preprocess.resize_panoptic: the point nearest its centre), NaN
    where the footprint holds no point.
    """
    native_range = np.asarray(image)[0]
    occupied = native_range >= 0
    rows, cols = footprint_sources(native_range.shape, input_size, occupied)
    ranges = np.where(occupied[rows, cols], native_range[rows, cols], np.nan).astype(np.float32)
    return torch.from_numpy(ranges)


def redraw_mask_logits(
    pasted: torch.Tensor,
    mask: torch.Tensor,
    ranges: torch.Tensor,
    box_width: float,
    image_width: int,
    min_depth: float,
    fill_width: float,
) -> torch.Tensor:
    """A detection's pasted mask logits (rows, cols) redrawn from the ranges (rows, cols; NaN: no point) of the
    same pixels (module docstring); mask is the network's own (sigmoid > threshold). Unchanged where the box
    holds no point."""
    has_point = torch.isfinite(ranges)
    if not bool(has_point.any()):
        return pasted
    seed = mask & has_point
    if bool(seed.any()):
        reference = float(torch.quantile(ranges[seed], 0.5, interpolation="lower"))
    else:
        reference = float(torch.quantile(ranges[has_point], 0.25, interpolation="lower"))
    width = float(box_width) * reference * 2.0 * math.pi / int(image_width)
    inside = has_point & ((ranges - reference).abs() < max(float(min_depth), width))
    kept = pasted.clamp(min=MARGIN) if width < fill_width else pasted
    return torch.where(inside, kept, pasted.clamp(max=-MARGIN))


def redraw_all_mask_logits(
    pasted: np.ndarray,
    mask: np.ndarray,
    pixel_ranges: np.ndarray,
    offsets: np.ndarray,
    box_widths: np.ndarray,
    ranges: np.ndarray,
    min_depth: float,
    fill_width: float,
) -> np.ndarray:
    """redraw_mask_logits of every detection at once, on ragged arrays (lptpipe.model.mask_paste.PastedMasks):
    pasted float32 logits and their masks, the image pixel (row * width + col) each stands on, the detections'
    offsets into them, their box widths (float32, x2 - x1) and the (h, w) ranges (NaN: no point). The same values
    as the per-detection function, in its float arithmetic."""
    return _redraw_all(
        np.ascontiguousarray(pasted, dtype=np.float32),
        np.ascontiguousarray(mask, dtype=np.bool_),
        np.ascontiguousarray(pixel_ranges, dtype=np.int64),
        np.ascontiguousarray(offsets, dtype=np.int64),
        np.ascontiguousarray(box_widths, dtype=np.float32),
        np.ascontiguousarray(ranges, dtype=np.float32).reshape(-1),
        int(ranges.shape[1]),
        float(min_depth),
        float(fill_width),
    )


@njit(cache=True)
def _redraw_all(pasted, mask, pixel, offsets, box_widths, ranges, image_width, min_depth, fill_width):
    out = pasted.copy()
    margin = np.float32(MARGIN)
    for d in range(offsets.shape[0] - 1):
        start, end = offsets[d], offsets[d + 1]
        seeds = np.empty(end - start, dtype=np.float32)
        points = np.empty(end - start, dtype=np.float32)
        num_seeds = 0
        num_points = 0
        for i in range(start, end):
            r = ranges[pixel[i]]
            if np.isfinite(r):
                points[num_points] = r
                num_points += 1
                if mask[i]:
                    seeds[num_seeds] = r
                    num_seeds += 1
        if num_points == 0:
            continue
        # torch.quantile(..., interpolation="lower"): the value at floor(q * (n - 1)) of the sorted ones.
        if num_seeds > 0:
            reference = np.sort(seeds[:num_seeds])[math.floor(0.5 * (num_seeds - 1))]
        else:
            reference = np.sort(points[:num_points])[math.floor(0.25 * (num_points - 1))]
        width = float(box_widths[d]) * float(reference) * 2.0 * math.pi / image_width
        tolerance = np.float32(max(min_depth, width))
        fill = width < fill_width
        for i in range(start, end):
            r = ranges[pixel[i]]
            value = pasted[i]
            if np.isfinite(r) and abs(r - reference) < tolerance:
                out[i] = max(value, margin) if fill else value
            else:
                out[i] = min(value, -margin)
    return out
