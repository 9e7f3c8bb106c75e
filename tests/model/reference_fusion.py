"""The panoptic fusion as it was written before it was batched: one detection at a time, in torch.

The reference that tests/model/test_model_fusion_batched.py holds lptpipe.model.fusion.PanopticFusion to (the same
panoptic image, instance table and dropped detections). It reads the fusion's settings from a PanopticFusion and
uses its per-detection pieces (box_pixel_range, paste_mask), which stay the definition of steps 2 and 3.
"""

from __future__ import annotations

import torch

from lptpipe.model.fusion import ML_A_SCALE, PanopticFusion, PanopticFusionResult, box_pixel_range, paste_mask


def reference_fusion(
    self: PanopticFusion,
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
