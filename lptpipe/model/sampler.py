"""Random positive / negative sampling of assigned candidates (mmdet's RandomSampler), seeded for determinism."""

from __future__ import annotations

import torch

from lptpipe.model.matcher import NEGATIVE


class RandomSampler:
    """Draws up to `num` candidates per image, at most num * pos_fraction of them positive.

    Positives are drawn uniformly from those assigned a ground truth; the rest of the budget goes to
    negatives (so an image without positives yields `num` negatives, as in mmdet). Ignored candidates are
    never drawn. Draws use torch.randperm with `generator` (the global RNG when it is None), on the CPU, so
    a seeded generator reproduces the same sample on any device. The returned indices are sorted.

    Args:
        num: candidates per image (RPN 256, HTC 512).
        pos_fraction: share of positives at most (RPN 0.5, HTC 0.25).
    """

    def __init__(self, num: int, pos_fraction: float) -> None:
        if num <= 0 or not 0.0 <= pos_fraction <= 1.0:
            raise ValueError(f"RandomSampler: bad num {num} or pos_fraction {pos_fraction}")
        self.num = int(num)
        self.pos_fraction = float(pos_fraction)

    @staticmethod
    def _choose(pool: torch.Tensor, count: int, generator: torch.Generator | None) -> torch.Tensor:
        if pool.numel() <= count:
            return pool
        picks = torch.randperm(pool.numel(), generator=generator)[:count].to(pool.device)
        return torch.sort(pool[picks]).values

    def __call__(
        self, assigned: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """assigned: (N,) matcher output -> (positive indices, negative indices), each ascending int64."""
        positives = torch.nonzero(assigned >= 0).flatten()
        negatives = torch.nonzero(assigned == NEGATIVE).flatten()
        positives = self._choose(positives, int(self.num * self.pos_fraction), generator)
        negatives = self._choose(negatives, self.num - positives.numel(), generator)
        return positives, negatives

    def __repr__(self) -> str:
        return f"RandomSampler(num={self.num}, pos_fraction={self.pos_fraction})"


def add_gt_to_proposals(proposals: torch.Tensor, gt_boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Prepends the ground-truth boxes to the proposals (HTC's add_gt_as_proposals).

    Returns (candidates (G + N, 4), is_gt (G + N,) bool).
    """
    candidates = torch.cat((gt_boxes.to(proposals.dtype), proposals), dim=0)
    is_gt = torch.zeros(candidates.shape[0], dtype=torch.bool, device=proposals.device)
    is_gt[: gt_boxes.shape[0]] = True
    return candidates, is_gt
