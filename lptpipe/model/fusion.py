"""Parameter-free panoptic fusion of EfficientPS / EfficientLPS (docs/method.md, "Panoptic fusion").

Semantic channel c is challenge class c + 1: things are channels 0 .. T-1 (challenge 1..10), stuff channels
T .. T+S-1 (challenge 11..16). Detections carry thing labels 0 .. T-1 and M x M mask logits (for the HTC, the
logit of the mean of its stages' sigmoids, docs/method.md, "Instance head").

1. Detections with score >= score_thresh are visited by descending score (ties: detection order).
2. Each mask-logit map is pasted into its box: the pixels whose centres lie in [x1, x2) x [y1, y2) sample it
   bilinearly (grid_sample, align_corners=False, border values at the edge cells); the pasted logit is 0
   outside the box. With range_gate > 0 (not EfficientLPT's; lptpipe.model.mask_redraw) the pasted logits are
   then redrawn from the range image inside the box, and steps 3-5 use the redrawn ones.
3. Overlap filter: m = sigmoid(pasted) > mask_thresh inside the box. If |m & occupied| / |m| > overlap_thresh
   the detection is dropped, otherwise occupied |= m. The occupied map serves only this test. An empty m gives
   0 / 0 = NaN in the released code, which never exceeds the threshold: the detection is kept (kept here too,
   and it still competes in step 5 through its semantic term).
4. Per kept instance: ML_A = 4 x pasted logits; ML_B = the semantic logit of its class inside its box, 0 outside;
   FL = (sigmoid(ML_A) + sigmoid(ML_B)) * (ML_A + ML_B).
5. Per pixel, argmax over [stuff logits; FL of the kept instances in score order] (the first maximum wins).
   FL is 0 outside an instance's box, so, as in the released code, an instance can win pixels outside its box
   where every stuff logit is negative; confine_to_box=True restricts each instance to its box instead.
   Instances that win no pixel disappear; the rest get ids 1..K in score order.
6. Every pixel no instance won takes the semantic argmax over all classes: a thing class makes it void (0); a
   stuff class makes it that stuff segment; a stuff class with fewer such pixels than min_stuff_area becomes
   void. min_stuff_area is given for reference_size and scales with the image area (4096 px at 256 x 4096, the
   EfficientLPS setting); reference_size None makes it an absolute pixel count.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from lptpipe.model.mask_redraw import redraw_mask_logits

ML_A_SCALE = 4.0


@dataclass(frozen=True)
class PanopticFusionResult:
    """A panoptic image and its instance table.

    semantic: (H, W) int64 challenge class, 0 = void. instance: (H, W) int64, 1..K on thing pixels, 0 on stuff
    and void. Instance k (1-based) has challenge class instance_classes[k - 1] and score instance_scores[k - 1];
    instance_ids is 1..K. What became of each detection, for diagnosis (experiments/thing_recall.py):
    instance_detections (K,) is the index of the detection instance k came from, overlap_dropped (D,) marks
    the detections the overlap filter (step 3) removed.
    """

    semantic: torch.Tensor
    instance: torch.Tensor
    instance_ids: torch.Tensor
    instance_classes: torch.Tensor
    instance_scores: torch.Tensor
    instance_detections: torch.Tensor
    overlap_dropped: torch.Tensor


def box_pixel_range(box: torch.Tensor, image_size: Sequence[int]) -> tuple[int, int, int, int]:
    """(row0, row1, col0, col1), end-exclusive: the pixels whose centres lie in [x1, x2) x [y1, y2)."""
    height, width = int(image_size[0]), int(image_size[1])
    x1, y1, x2, y2 = (float(v) for v in box)

    def first_centre_at_or_after(v: float, limit: int) -> int:
        return min(max(math.ceil(v - 0.5), 0), limit)

    return (
        first_centre_at_or_after(y1, height),
        first_centre_at_or_after(y2, height),
        first_centre_at_or_after(x1, width),
        first_centre_at_or_after(x2, width),
    )


def paste_mask_logits(logits: torch.Tensor, box: torch.Tensor, pixel_range: tuple[int, int, int, int]) -> torch.Tensor:
    """Bilinear samples of an (M, M) logit map at the centres of the pixels in pixel_range: (rows, cols)."""
    row0, row1, col0, col1 = pixel_range
    dtype, device = logits.dtype, logits.device
    if row1 <= row0 or col1 <= col0:
        return torch.zeros((max(row1 - row0, 0), max(col1 - col0, 0)), dtype=dtype, device=device)
    x1, y1, x2, y2 = (float(v) for v in box)
    xs = (torch.arange(col0, col1, dtype=dtype, device=device) + 0.5 - x1) / max(x2 - x1, 1e-6) * 2 - 1
    ys = (torch.arange(row0, row1, dtype=dtype, device=device) + 0.5 - y1) / max(y2 - y1, 1e-6) * 2 - 1
    grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1)[None]  # (1, rows, cols, (x, y))
    pasted = F.grid_sample(logits[None, None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return pasted[0, 0]


def paste_mask(
    logits: torch.Tensor,
    box: torch.Tensor,
    pixel_range: tuple[int, int, int, int],
    mask_thresh: float,
    ranges: torch.Tensor | None = None,
    range_gate: float = 0.0,
    fill_width: float = 1.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A detection's (M, M) mask logits pasted over pixel_range (paste_mask_logits, in float32) and the mask
    they draw there, sigmoid > mask_thresh: both (rows, cols). With range_gate > 0 the pasted logits are first
    redrawn from ranges, the whole image's (H, W) (lptpipe.model.mask_redraw.redraw_mask_logits)."""
    pasted = paste_mask_logits(logits.float(), box, pixel_range)
    mask = torch.sigmoid(pasted) > mask_thresh
    if range_gate > 0:
        row0, row1, col0, col1 = pixel_range
        box_ranges = ranges[row0:row1, col0:col1].to(pasted.device).float()
        pasted = redraw_mask_logits(pasted, mask, box_ranges, float(box[2] - box[0]), int(ranges.shape[1]),
                                    range_gate, fill_width)
        mask = torch.sigmoid(pasted) > mask_thresh
    return pasted, mask


class PanopticFusion(nn.Module):
    """forward(semantic_logits, boxes, scores, labels, mask_logits, ranges=None) -> PanopticFusionResult.

        semantic_logits: (T + S, H, W) at the input resolution.
        boxes (D, 4) [x1, y1, x2, y2] in those pixels, scores (D,), labels (D,) int64 thing index 0..T-1,
        mask_logits (D, M, M).

    Args:
        num_thing_classes, num_stuff_classes: T and S (10 and 6 for Panoptic nuScenes).
        score_thresh, overlap_thresh, mask_thresh: EfficientLPS's 0.0, 0.1, 0.5.
        min_stuff_area, reference_size: 4096 px at (256, 4096), scaled by H * W / (256 * 4096).
        confine_to_box: keep each instance's FL inside its box (False: the released behaviour).
        range_gate: the range gate's least depth tolerance in metres (lptpipe.model.mask_redraw); 0 leaves the
            masks as the network draws them (the method's fusion). forward then needs ranges (h, w), NaN
            where no point (mask_redraw.input_ranges).
        range_gate_fill_width: objects narrower than this (metres) get masks drawn from the range alone.
    """

    def __init__(
        self,
        num_thing_classes: int = 10,
        num_stuff_classes: int = 6,
        score_thresh: float = 0.0,
        overlap_thresh: float = 0.1,
        min_stuff_area: float = 4096,
        reference_size: Sequence[int] | None = (256, 4096),
        mask_thresh: float = 0.5,
        confine_to_box: bool = False,
        range_gate: float = 0.0,
        range_gate_fill_width: float = 1.5,
    ) -> None:
        super().__init__()
        if num_thing_classes <= 0 or num_stuff_classes <= 0:
            raise ValueError("PanopticFusion needs at least one thing and one stuff class")
        self.num_thing_classes = int(num_thing_classes)
        self.num_stuff_classes = int(num_stuff_classes)
        self.score_thresh = float(score_thresh)
        self.overlap_thresh = float(overlap_thresh)
        self.min_stuff_area = float(min_stuff_area)
        self.reference_size = None if reference_size is None else (int(reference_size[0]), int(reference_size[1]))
        self.mask_thresh = float(mask_thresh)
        self.confine_to_box = bool(confine_to_box)
        self.range_gate = float(range_gate)
        self.range_gate_fill_width = float(range_gate_fill_width)
        for name, value in (("range_gate", self.range_gate), ("range_gate_fill_width", self.range_gate_fill_width)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be >= 0 metres, got {value!r}")

    def stuff_area_threshold(self, image_size: Sequence[int]) -> float:
        """min_stuff_area scaled to an image of image_size (H, W)."""
        if self.reference_size is None:
            return self.min_stuff_area
        scale = (int(image_size[0]) * int(image_size[1])) / (self.reference_size[0] * self.reference_size[1])
        return self.min_stuff_area * scale

    def _check(self, semantic_logits, boxes, scores, labels, mask_logits, ranges) -> None:
        channels = self.num_thing_classes + self.num_stuff_classes
        if semantic_logits.ndim != 3 or semantic_logits.shape[0] != channels:
            raise ValueError(f"semantic logits must be ({channels}, H, W), got {tuple(semantic_logits.shape)}")
        count = boxes.shape[0]
        if boxes.shape != (count, 4) or scores.shape != (count,) or labels.shape != (count,):
            raise ValueError(
                f"detections: boxes {tuple(boxes.shape)}, scores {tuple(scores.shape)} and labels "
                f"{tuple(labels.shape)} must be (D, 4), (D,), (D,)"
            )
        if mask_logits.ndim != 3 or mask_logits.shape[0] != count:
            raise ValueError(f"mask logits must be ({count}, M, M), got {tuple(mask_logits.shape)}")
        if count and (int(labels.min()) < 0 or int(labels.max()) >= self.num_thing_classes):
            raise ValueError(f"detection labels must be thing indices 0..{self.num_thing_classes - 1}")
        if self.range_gate > 0:
            if ranges is None:
                raise ValueError("range_gate > 0 needs the ranges of the image (mask_redraw.input_ranges)")
            if tuple(ranges.shape) != tuple(semantic_logits.shape[1:]):
                raise ValueError(f"ranges must be {tuple(semantic_logits.shape[1:])} like the logits, got "
                                 f"{tuple(ranges.shape)}")

    def forward(
        self,
        semantic_logits: torch.Tensor,
        boxes: torch.Tensor,
        scores: torch.Tensor,
        labels: torch.Tensor,
        mask_logits: torch.Tensor,
        ranges: torch.Tensor | None = None,
    ) -> PanopticFusionResult:
        self._check(semantic_logits, boxes, scores, labels, mask_logits, ranges)
        image_size = tuple(semantic_logits.shape[1:])
        device = semantic_logits.device
        logits = semantic_logits.float()
        things = self.num_thing_classes

        # Steps 1-4: visit detections by score, filter by mask overlap, build FL inside each box.
        candidates = torch.nonzero(scores >= self.score_thresh).flatten()
        candidates = candidates[torch.sort(scores[candidates], descending=True, stable=True).indices]
        occupied = torch.zeros(image_size, dtype=torch.bool, device=device)
        overlap_dropped = torch.zeros(boxes.shape[0], dtype=torch.bool, device=device)
        kept, kept_fl, kept_ranges = [], [], []
        for index in candidates.tolist():
            pixel_range = box_pixel_range(boxes[index], image_size)
            row0, row1, col0, col1 = pixel_range
            pasted, mask = paste_mask(mask_logits[index], boxes[index], pixel_range, self.mask_thresh, ranges,
                                      self.range_gate, self.range_gate_fill_width)
            area = int(mask.sum())
            region = occupied[row0:row1, col0:col1]
            if area > 0 and int((region & mask).sum()) / area > self.overlap_thresh:
                overlap_dropped[index] = True
                continue
            region |= mask
            ml_a = ML_A_SCALE * pasted
            ml_b = logits[int(labels[index]), row0:row1, col0:col1]
            kept.append(index)
            kept_fl.append((torch.sigmoid(ml_a) + torch.sigmoid(ml_b)) * (ml_a + ml_b))
            kept_ranges.append(pixel_range)

        # Step 5: argmax over [stuff; FL], updated one channel at a time; strict ">" keeps the first maximum.
        stuff_logits = logits[things:]
        winner = torch.argmax(stuff_logits, dim=0)
        best = torch.gather(stuff_logits, 0, winner[None])[0]
        for k, (fl, (row0, row1, col0, col1)) in enumerate(zip(kept_fl, kept_ranges, strict=True)):
            channel = self.num_stuff_classes + k
            if self.confine_to_box:
                candidate = fl
                best_region, winner_region = best[row0:row1, col0:col1], winner[row0:row1, col0:col1]
                wins = candidate > best_region
                best_region[wins] = candidate[wins]
                winner_region[wins] = channel
                continue
            candidate = torch.zeros(image_size, dtype=best.dtype, device=device)
            candidate[row0:row1, col0:col1] = fl
            wins = candidate > best
            best = torch.where(wins, candidate, best)
            winner = torch.where(wins, torch.full_like(winner, channel), winner)

        # Survivors get compact ids 1..K in score order.
        won = winner >= self.num_stuff_classes
        instance_channel = torch.where(won, winner - self.num_stuff_classes, -1)
        present = torch.zeros(len(kept) + 1, dtype=torch.bool, device=device)
        present[instance_channel[won]] = True
        present = present[: len(kept)]
        compact = torch.cumsum(present.long(), dim=0) * present.long()
        instance = torch.zeros(image_size, dtype=torch.int64, device=device)
        if len(kept):
            instance[won] = compact[instance_channel[won]]
        kept_tensor = torch.tensor(kept, dtype=torch.int64, device=device)[present]
        instance_classes = labels[kept_tensor].long() + 1
        instance_scores = scores[kept_tensor]

        # Step 6: everything else takes the semantic argmax; things -> void; small stuff -> void.
        semantic_argmax = torch.argmax(logits, dim=0)
        semantic = torch.zeros(image_size, dtype=torch.int64, device=device)
        stuff_pixel = (~won) & (semantic_argmax >= things)
        stuff_class = semantic_argmax - things
        areas = torch.bincount(stuff_class[stuff_pixel], minlength=self.num_stuff_classes)
        large_enough = areas >= self.stuff_area_threshold(image_size)
        stuff_pixel &= large_enough[stuff_class.clamp(min=0)]
        semantic[stuff_pixel] = semantic_argmax[stuff_pixel] + 1
        if len(kept):
            semantic[won] = instance_classes[instance[won] - 1]
        return PanopticFusionResult(
            semantic=semantic,
            instance=instance,
            instance_ids=torch.arange(1, instance_classes.shape[0] + 1, dtype=torch.int64, device=device),
            instance_classes=instance_classes,
            instance_scores=instance_scores,
            instance_detections=kept_tensor,
            overlap_dropped=overlap_dropped,
        )
