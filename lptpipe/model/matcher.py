"""Max-IoU assignment of candidate boxes (anchors or RoIs) to ground-truth boxes (mmdet's MaxIoUAssigner rule).

1. Every candidate takes the ground truth it overlaps most (ties: the lowest ground-truth index).
2. Best IoU < neg_thresh: negative. Best IoU >= pos_thresh: positive, matched to that ground truth.
   In between: ignored (neither positive nor negative).
3. Low-quality matches: for each ground truth whose best IoU over all candidates is >= min_pos_iou, the
   candidates reaching that best IoU (all of them when allow_all_best is set, else only the first) become
   positives of that ground truth, overriding step 2. Ground truths are visited in index order, so a candidate
   that is the best of two ground truths ends with the later one, as in mmdet.
"""

from __future__ import annotations

import torch

NEGATIVE = -1
IGNORE = -2


class MaxIoUMatcher:
    """Assigns each candidate a ground-truth index (>= 0), NEGATIVE (-1) or IGNORE (-2).

    Args:
        pos_thresh: IoU at or above which a candidate is positive (RPN 0.7; HTC stages 0.5 / 0.6 / 0.7).
        neg_thresh: IoU below which a candidate is negative (RPN 0.3; HTC equal to pos_thresh).
        min_pos_iou: lowest IoU a low-quality match may have (RPN 0.3; HTC equal to pos_thresh).
        match_low_quality: apply step 3 (mmdet's default, True in the HTC and RPN configs).
        allow_all_best: in step 3 every candidate tied at a ground truth's best IoU is matched (mmdet's
            gt_max_assign_all, default True).
    """

    def __init__(
        self,
        pos_thresh: float,
        neg_thresh: float,
        min_pos_iou: float,
        match_low_quality: bool = True,
        allow_all_best: bool = True,
    ) -> None:
        if neg_thresh > pos_thresh:
            raise ValueError(f"MaxIoUMatcher: neg_thresh {neg_thresh} above pos_thresh {pos_thresh}")
        self.pos_thresh = float(pos_thresh)
        self.neg_thresh = float(neg_thresh)
        self.min_pos_iou = float(min_pos_iou)
        self.match_low_quality = bool(match_low_quality)
        self.allow_all_best = bool(allow_all_best)

    def __call__(self, iou: torch.Tensor) -> torch.Tensor:
        """iou: (G, N) IoU of G ground truths with N candidates -> (N,) int64 assignment."""
        if iou.ndim != 2:
            raise ValueError(f"MaxIoUMatcher: iou must be (G, N), got {tuple(iou.shape)}")
        num_gt, num_candidates = iou.shape
        assigned = torch.full((num_candidates,), IGNORE, dtype=torch.int64, device=iou.device)
        if num_candidates == 0:
            return assigned
        if num_gt == 0:
            return assigned.fill_(NEGATIVE)
        best_iou, best_gt = iou.max(dim=0)
        assigned[best_iou < self.neg_thresh] = NEGATIVE
        positive = best_iou >= self.pos_thresh
        assigned[positive] = best_gt[positive]
        if self.match_low_quality:
            gt_best = iou.max(dim=1).values  # (G,)
            eligible = gt_best >= self.min_pos_iou
            if self.allow_all_best:
                reaches = (iou == gt_best[:, None]) & eligible[:, None]
            else:
                reaches = torch.zeros_like(iou, dtype=torch.bool)
                first = iou.argmax(dim=1)
                rows = torch.arange(num_gt, device=iou.device)
                reaches[rows[eligible], first[eligible]] = True
            gt_index = torch.arange(num_gt, device=iou.device)[:, None].expand_as(iou)
            last_gt = torch.where(reaches, gt_index, -1).max(dim=0).values
            low_quality = last_gt >= 0
            assigned[low_quality] = last_gt[low_quality]
        return assigned

    def __repr__(self) -> str:
        return (
            f"MaxIoUMatcher(pos_thresh={self.pos_thresh}, neg_thresh={self.neg_thresh}, "
            f"min_pos_iou={self.min_pos_iou}, match_low_quality={self.match_low_quality}, "
            f"allow_all_best={self.allow_all_best})"
        )
