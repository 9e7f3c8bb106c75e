"""Semantic loss: per-pixel cross-entropy with online hard example mining (OHEM), no class weights.

Every pixel's loss is computed (ignored pixels count as 0 and stay in the pool), the top ceil(top_fraction * N)
of the N pixels are kept and averaged; top_fraction = 1 averages over all N pixels. This equals EfficientPS's
weighted per-pixel log-loss with weight 1 / (top_fraction * N) on the worst pixels. N is the whole batch's pixels,
or with per_image each image's, the images' losses then averaged: EfficientPS's own definition, under which a
batch split over processes or micro-batches has the loss of the whole (training.per_triplet).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

IGNORE_LABEL = 255
OHEM_FRACTION = 0.25


def semantic_ohem_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    ignore_index: int = IGNORE_LABEL,
    top_fraction: float = OHEM_FRACTION,
    per_image: bool = False,
) -> torch.Tensor:
    """logits (B, C, H, W), labels (B, H, W) or (B, 1, H, W) integer in [0, C) or ignore_index -> scalar loss; the
    hard pixels chosen over the batch, or per_image over each image."""
    if not 0.0 < top_fraction <= 1.0:
        raise ValueError(f"top_fraction must be in (0, 1], got {top_fraction}")
    if labels.dim() == 4 and labels.shape[1] == 1:
        labels = labels[:, 0]
    if logits.dim() != 4 or labels.shape != (logits.shape[0], *logits.shape[2:]):
        raise ValueError(f"logits {tuple(logits.shape)} and labels {tuple(labels.shape)} do not match")
    labels = labels.long()
    num_classes = logits.shape[1]
    bad = (labels != ignore_index) & ((labels < 0) | (labels >= num_classes))
    if bool(bad.any()):
        raise ValueError(
            f"labels hold values outside [0, {num_classes}) other than the ignore label {ignore_index}: "
            f"{torch.unique(labels[bad])[:10].tolist()}"
        )
    pixel_losses = F.cross_entropy(logits, labels, ignore_index=ignore_index, reduction="none")
    if per_image:
        return torch.stack([_hardest_mean(image.flatten(), top_fraction) for image in pixel_losses]).mean()
    return _hardest_mean(pixel_losses.flatten(), top_fraction)


def _hardest_mean(pixel_losses: torch.Tensor, top_fraction: float) -> torch.Tensor:
    keep = math.ceil(pixel_losses.numel() * top_fraction)
    if keep < pixel_losses.numel():
        pixel_losses = torch.topk(pixel_losses, keep, sorted=True).values
    return pixel_losses.mean()
