"""Where a network loses thing instances, at its input size: detection, score, overlap filter, mask or fusion.

For every ground-truth thing instance with at least min_pixels labelled pixels at the input size (the training
targets' resize_panoptic labels), per challenge class:
- proposed: one of the RPN's test proposals overlaps its box (the box around its pixels) with IoU > 0.5;
- located: a detection of any class overlaps its box with IoU > 0.5, at any score;
  where none of its own class does, the class of the best-overlapping one is counted in mistaken_for;
- boxed: a detection of its class overlaps its box with IoU > 0.5, at any score;
- confident: such a detection scores >= 0.5;
- dropped: the best-overlapping such detection was removed by the fusion's overlap filter;
- unplaced: it passed the filter but won no pixel in the fusion's argmax;
- found: a panoptic segment of its class covers it with IoU > 0.5, counted on labelled pixels only (the others
  hold no point, so nothing downstream ever reads them);
- mask_iou: the median IoU of the best-overlapping detection's own mask (sigmoid > mask_thresh inside its box)
  with the instance, over the boxed instances, on labelled pixels; with range_gate > 0, the mask as the range
  gate redraws it (lptpipe.model.mask_redraw), the one the fusion then uses.
Each image is added with ThingRecall.add and the figures read with compute, as the devkit's evaluators do.
A diagnostic of experiments/thing_recall.py, not part of lptpipe.
"""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np
import torch

from lptpipe.model.box_ops import box_iou
from lptpipe.model.fusion import PanopticFusionResult, box_pixel_range, paste_mask

COUNTS = ("instances", "proposed", "located", "boxed", "confident", "dropped", "unplaced", "found")
MATCH_IOU = 0.5
CONFIDENT_SCORE = 0.5


def detection_mask(
    mask_logits: torch.Tensor,
    box: torch.Tensor,
    image_size: tuple[int, int],
    mask_thresh: float,
    ranges: torch.Tensor | None = None,
    range_gate: float = 0.0,
    fill_width: float = 1.5,
) -> np.ndarray:
    """(H, W) bool: a detection's mask pasted into its box as the fusion pastes it, thresholded; with
    range_gate > 0, redrawn from ranges (H, W) as the fusion's range gate redraws it."""
    pixel_range = box_pixel_range(box, image_size)
    row0, row1, col0, col1 = pixel_range
    inside = paste_mask(mask_logits, box.float(), pixel_range, mask_thresh, ranges, range_gate, fill_width)[1]
    mask = np.zeros(image_size, dtype=bool)
    mask[row0:row1, col0:col1] = inside.cpu().numpy()
    return mask


class ThingRecall:
    """Per-class account of the ground-truth thing instances (module docstring)."""

    def __init__(
        self, min_pixels: int = 8, mask_thresh: float = 0.5, range_gate: float = 0.0, fill_width: float = 1.5
    ) -> None:
        """range_gate, fill_width: the fusion's (PanopticFusion.range_gate, range_gate_fill_width), for mask_iou."""
        self.min_pixels = int(min_pixels)
        self.mask_thresh = float(mask_thresh)
        self.range_gate = float(range_gate)
        self.fill_width = float(fill_width)
        self.counts: dict[int, dict[str, int]] = defaultdict(lambda: dict.fromkeys(COUNTS, 0))
        self.mask_ious: dict[int, list[float]] = defaultdict(list)
        self.mistaken_for: dict[int, Counter[int]] = defaultdict(Counter)

    def add(
        self,
        semantic: np.ndarray,
        instance: np.ndarray,
        proposals: torch.Tensor,
        detection: dict[str, torch.Tensor],
        fused: PanopticFusionResult,
        ranges: torch.Tensor | None = None,
    ) -> None:
        """One image: its ground truth at the input size (challenge classes, instance ids, both (h, w)), the
        RPN's test proposals (EfficientLPT.rpn on the dense part's pyramid), the cascade's detections from them
        (EfficientLPT.roi_heads, as EfficientLPT.detect runs it), their fusion (EfficientLPT.fusion_result) and, with
        range_gate > 0, the ranges (h, w) the fusion gated them by."""
        if self.range_gate > 0 and ranges is None:
            raise ValueError("range_gate > 0 needs the image's ranges (mask_redraw.input_ranges)")
        semantic = np.asarray(semantic)
        instance = np.asarray(instance)
        image_size = (int(semantic.shape[0]), int(semantic.shape[1]))
        labelled = semantic > 0
        boxes = detection["boxes"].float().cpu().reshape(-1, 4)
        proposals = proposals.float().cpu().reshape(-1, 4)
        scores = detection["scores"].float().cpu().numpy()
        classes = detection["labels"].cpu().numpy() + 1
        dropped = fused.overlap_dropped.cpu().numpy()
        placed = set(fused.instance_detections.cpu().tolist())
        segments = fused.instance.cpu().numpy()
        segment_class = np.concatenate([[0], fused.instance_classes.cpu().numpy()])
        for k in np.unique(instance[instance > 0]):
            pixels = instance == k
            if pixels.sum() < self.min_pixels:
                continue
            cls = int(np.bincount(semantic[pixels]).argmax())
            counts = self.counts[cls]
            counts["instances"] += 1
            rows, cols = np.nonzero(pixels)
            gt_box = torch.tensor([[cols.min(), rows.min(), cols.max() + 1, rows.max() + 1]], dtype=torch.float32)
            counts["proposed"] += bool(len(proposals) and box_iou(gt_box, proposals).max() > MATCH_IOU)
            all_ious = box_iou(gt_box, boxes)[0].numpy()
            located = bool(len(all_ious) > 0 and all_ious.max() > MATCH_IOU)
            counts["located"] += located
            same = np.flatnonzero(classes == cls)
            ious = all_ious[same]
            boxed = bool(len(same) and ious.max() > MATCH_IOU)
            if located and not boxed:
                self.mistaken_for[cls][int(classes[all_ious.argmax()])] += 1
            if boxed:
                counts["boxed"] += 1
                counts["confident"] += bool(((ious > MATCH_IOU) & (scores[same] >= CONFIDENT_SCORE)).any())
                best = int(same[ious.argmax()])
                if dropped[best]:
                    counts["dropped"] += 1
                elif best not in placed:
                    counts["unplaced"] += 1
                own = detection_mask(detection["mask_logits"][best], detection["boxes"][best].float().cpu(),
                                     image_size, self.mask_thresh, None if ranges is None else ranges.cpu(),
                                     self.range_gate, self.fill_width) & labelled
                self.mask_ious[cls].append(float((own & pixels).sum() / (own | pixels).sum()))
            counts["found"] += self._found(pixels, cls, segments, segment_class, labelled)

    @staticmethod
    def _found(pixels, cls, segments, segment_class, labelled) -> bool:
        for segment in np.unique(segments[pixels]):
            if segment == 0 or segment_class[segment] != cls:
                continue
            predicted = (segments == segment) & labelled
            if (predicted & pixels).sum() / (predicted | pixels).sum() > MATCH_IOU:
                return True
        return False

    def compute(self) -> dict[int, dict[str, float]]:
        """Per challenge class: the counts of COUNTS, mask_iou (the median, NaN where nothing was boxed) and
        mistaken_for ({class given: instances}, most frequent first)."""
        out = {}
        for cls in sorted(self.counts):
            ious = self.mask_ious.get(cls, [])
            out[cls] = {
                **self.counts[cls],
                "mask_iou": float(np.median(ious)) if ious else float("nan"),
                "mistaken_for": dict(self.mistaken_for[cls].most_common()),
            }
        return out
