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

forward() does steps 1-4 for every detection at once (lptpipe.model.mask_paste) and steps 3 and 5, which depend on
the order, in one numba pass; box_pixel_range, paste_mask_logits and paste_mask are the one-detection definitions
it is tested against (tests/model/reference_fusion.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit
from torch import nn

from lptpipe.model.mask_paste import paste_all_mask_logits
from lptpipe.model.mask_redraw import redraw_all_mask_logits, redraw_mask_logits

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
        width = image_size[1]
        device = semantic_logits.device
        logits = semantic_logits.float()
        things = self.num_thing_classes

        # Steps 1-2: detections by score, every mask pasted into its box at once.
        candidates = torch.nonzero(scores >= self.score_thresh).flatten()
        candidates = candidates[torch.sort(scores[candidates], descending=True, stable=True).indices]
        boxes = boxes[candidates].float()
        pasted = paste_all_mask_logits(mask_logits[candidates], boxes, image_size)
        pixel = pasted.pixel_index(width)
        values = pasted.logits
        mask = torch.sigmoid(values) > self.mask_thresh
        if self.range_gate > 0:
            box_widths = (boxes[:, 2] - boxes[:, 0]).cpu().numpy()
            redrawn = redraw_all_mask_logits(
                values.cpu().numpy(), mask.cpu().numpy(), pixel, pasted.offsets, box_widths,
                ranges.float().cpu().numpy(), self.range_gate, self.range_gate_fill_width,
            )
            values = torch.from_numpy(redrawn).to(device)
            mask = torch.sigmoid(values) > self.mask_thresh
        # Step 4 for every candidate (only the kept ones' are read).
        sizes = torch.from_numpy(pasted.offsets[1:] - pasted.offsets[:-1]).to(device)
        value_class = torch.repeat_interleave(labels[candidates].long(), sizes)
        ml_a = ML_A_SCALE * values
        ml_b = logits.reshape(logits.shape[0], -1)[value_class, torch.from_numpy(pixel).to(device)]
        fl = (torch.sigmoid(ml_a) + torch.sigmoid(ml_b)) * (ml_a + ml_b)

        # Steps 3 and 5, in score order: the overlap filter, then the argmax over [stuff; FL of the kept].
        best, winner = channel_argmax(logits[things:])
        kept_order, dropped = _overlap_filter_and_argmax(
            pasted.row0, pasted.row1, pasted.col0, pasted.col1, pasted.offsets, mask.cpu().numpy(),
            fl.cpu().numpy(), float(self.overlap_thresh), best, winner, self.num_stuff_classes, self.confine_to_box,
        )
        winner = torch.from_numpy(winner).to(device)
        overlap_dropped = torch.zeros(scores.shape[0], dtype=torch.bool, device=device)
        overlap_dropped[candidates[torch.from_numpy(dropped).to(device)]] = True
        kept = candidates[torch.from_numpy(kept_order).to(device)].tolist()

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
        semantic_argmax = torch.from_numpy(channel_argmax(logits)[1]).to(device)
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


def channel_argmax(logits: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(C, H, W) -> the (H, W) maximum over channels (float32) and its first channel (int64), NaN counting as the
    largest, as torch.argmax does, in one pass over the image (torch reduces a leading dimension slowly)."""
    return _channel_argmax(np.ascontiguousarray(logits.detach().float().cpu().numpy()))


@njit(cache=True)
def _channel_argmax(logits):
    channels, height, width = logits.shape
    best = logits[0].copy()
    winner = np.zeros((height, width), dtype=np.int64)
    for c in range(1, channels):
        for r in range(height):
            for col in range(width):
                value = logits[c, r, col]
                current = best[r, col]
                if value > current or (np.isnan(value) and not np.isnan(current)):
                    best[r, col] = value
                    winner[r, col] = c
    return best, winner


@njit(cache=True)
def _overlap_filter_and_argmax(
    row0, row1, col0, col1, offsets, mask, fl, overlap_thresh, best, winner, num_stuff, confine_to_box
):
    """Steps 3 and 5 over the candidates in score order, on PastedMasks-style ragged arrays; updates best and
    winner in place. Returns the kept candidates' positions and the dropped ones'. FL is 0 outside a box, so
    an instance also wins the pixels outside its box whose best so far is negative; after the first kept instance
    those lie only inside earlier kept boxes, so later ones scan the union's bounding rectangle only."""
    height, width = best.shape
    occupied = np.zeros((height, width), dtype=np.bool_)
    kept = np.empty(offsets.shape[0] - 1, dtype=np.int64)
    dropped = np.empty(offsets.shape[0] - 1, dtype=np.int64)
    num_kept = 0
    num_dropped = 0
    zero = np.float32(0.0)
    # The rectangle outside of which every best is >= 0 (the whole image until an instance is kept).
    top, bottom, left, right = 0, height, 0, width
    for d in range(offsets.shape[0] - 1):
        r0, r1, c0, c1 = row0[d], row1[d], col0[d], col1[d]
        cols = max(c1 - c0, 0)
        area = 0
        overlap = 0
        for i in range(offsets[d], offsets[d + 1]):
            if mask[i]:
                area += 1
                p = i - offsets[d]
                if occupied[r0 + p // cols, c0 + p % cols]:
                    overlap += 1
        if area > 0 and overlap / area > overlap_thresh:
            dropped[num_dropped] = d
            num_dropped += 1
            continue
        for i in range(offsets[d], offsets[d + 1]):
            if mask[i]:
                p = i - offsets[d]
                occupied[r0 + p // cols, c0 + p % cols] = True
        channel = num_stuff + num_kept
        kept[num_kept] = d
        num_kept += 1
        if not confine_to_box:
            for r in range(top, bottom):
                for c in range(left, right):
                    if not (r0 <= r < r1 and c0 <= c < c1) and zero > best[r, c]:
                        best[r, c] = zero
                        winner[r, c] = channel
            if num_kept == 1:
                top, bottom, left, right = max(r0, 0), min(r1, height), max(c0, 0), min(c1, width)
            elif r1 > r0 and c1 > c0:
                top, bottom, left, right = min(top, r0), max(bottom, r1), min(left, c0), max(right, c1)
        for i in range(offsets[d], offsets[d + 1]):
            p = i - offsets[d]
            r, c = r0 + p // cols, c0 + p % cols
            if fl[i] > best[r, c]:
                best[r, c] = fl[i]
                winner[r, c] = channel
    return kept[:num_kept], dropped[:num_dropped]
