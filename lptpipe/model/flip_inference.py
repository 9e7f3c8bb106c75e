"""Flip test (infer.flip_test): the network also labels the scan flipped left for right, and both views are merged.

Flipping the scan (x -> -x in the lidar frame, the mirror of lptpipe.geometry.transforms.yaw_mirror_transform)
reverses the columns of the range image and negates its x channel; every pixel keeps its range, so the flipped
image is a scan the network could equally have met (training.augment_mirror trains on such scans). Its semantic
logits are flipped back and averaged with the image's own; its detections are flipped back (boxes x -> w - x,
mask logits reversed along their width) and pooled with the image's, and the pool goes through the cascade's
multiclass NMS once more, so a thing both views found is kept once, at its better score. Not the paper's.
"""

from __future__ import annotations

import numpy as np
import torch

from lptpipe.model.nms import batched_nms

X_CHANNEL = 2  # of [range, intensity, x, y, z]


def flip_range_image(image: np.ndarray) -> np.ndarray:
    """(5, H, W) native range image of the flipped scan: columns reversed, x negated (empty pixels stay empty)."""
    image = np.asarray(image)
    flipped = np.ascontiguousarray(image[:, :, ::-1])
    flipped[X_CHANNEL] = -flipped[X_CHANNEL]
    return flipped


def unflip_detection(detection: dict[str, torch.Tensor], width: int) -> dict[str, torch.Tensor]:
    """A detection dict of the flipped image (boxes (N, 4) x1 y1 x2 y2 at input size `width`, mask_logits
    (N, m, m) over each box) in the image's own coordinates."""
    boxes = detection["boxes"]
    out = dict(detection)
    out["boxes"] = torch.stack((width - boxes[:, 2], boxes[:, 1], width - boxes[:, 0], boxes[:, 3]), dim=1)
    out["mask_logits"] = detection["mask_logits"].flip(-1)
    return out


def merge_detections(
    first: dict[str, torch.Tensor], second: dict[str, torch.Tensor], nms_thresh: float, limit: int
) -> dict[str, torch.Tensor]:
    """The pool of two detection dicts of one image after per-class NMS at `nms_thresh`, best score first, at
    most `limit`. Ties keep `first`'s detection (it comes first in the pool)."""
    pooled = {key: torch.cat((first[key], second[key])) for key in ("boxes", "scores", "labels", "mask_logits")}
    keep = batched_nms(pooled["boxes"], pooled["scores"], pooled["labels"], nms_thresh)[:limit]
    return {key: value[keep] for key, value in pooled.items()}


def merge_flipped(
    semantic_logits: torch.Tensor,
    detections: list[dict[str, torch.Tensor]],
    flipped_logits: torch.Tensor,
    flipped_detections: list[dict[str, torch.Tensor]],
    nms_thresh: float,
    limit: int,
) -> tuple[torch.Tensor, list[dict[str, torch.Tensor]]]:
    """(semantic logits (B, C, h, w), detections) of a batch merged with those of its flipped images."""
    if semantic_logits.shape != flipped_logits.shape or len(detections) != len(flipped_detections):
        raise ValueError("the flipped pass must have the shape of the image's own")
    width = semantic_logits.shape[-1]
    logits = 0.5 * (semantic_logits + flipped_logits.flip(-1))
    merged = [
        merge_detections(own, unflip_detection(other, width), nms_thresh, limit)
        for own, other in zip(detections, flipped_detections, strict=True)
    ]
    return logits, merged
