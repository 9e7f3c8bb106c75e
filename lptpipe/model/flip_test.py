"""Mirror test-time augmentation: the network also sees the scan mirrored left for right, and both views are merged.

Mirroring the points (x -> -x in the lidar frame, lptpipe.geometry.transforms.yaw_mirror_transform) reverses
the columns of the range image and negates its x channel; every pixel keeps its range, so the mirrored image is
a scan the network could equally have met (and meets in training under training.augment_mirror). Its semantic
logits are flipped back and averaged with the image's own; its detections are flipped back (boxes x -> w - x,
mask logits reversed along their width) and pooled with the image's, and the pool goes through the cascade's
multiclass NMS once more, so a thing both views found is kept once, at its better score. Not the paper's.
"""

from __future__ import annotations

import numpy as np
import torch

from lptpipe.model.nms import batched_nms

X_CHANNEL = 2  # of [range, intensity, x, y, z]


def mirror_range_image(image: np.ndarray) -> np.ndarray:
    """(5, H, W) native range image of the mirrored scan: columns reversed, x negated (empty pixels stay empty)."""
    image = np.asarray(image)
    mirrored = np.ascontiguousarray(image[:, :, ::-1])
    mirrored[X_CHANNEL] = -mirrored[X_CHANNEL]
    return mirrored


def unmirror_detection(detection: dict[str, torch.Tensor], width: int) -> dict[str, torch.Tensor]:
    """A detection dict of the mirrored image (boxes (N, 4) x1 y1 x2 y2 at input size `width`, mask_logits
    (N, m, m) over each box) in the image's own coordinates."""
    boxes = detection["boxes"]
    flipped = torch.stack((width - boxes[:, 2], boxes[:, 1], width - boxes[:, 0], boxes[:, 3]), dim=1)
    out = dict(detection)
    out["boxes"] = flipped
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


def merge_mirrored(
    semantic_logits: torch.Tensor,
    detections: list[dict[str, torch.Tensor]],
    mirrored_logits: torch.Tensor,
    mirrored_detections: list[dict[str, torch.Tensor]],
    nms_thresh: float,
    limit: int,
) -> tuple[torch.Tensor, list[dict[str, torch.Tensor]]]:
    """(semantic logits (B, C, h, w), detections) of a batch merged with those of its mirrored images."""
    if semantic_logits.shape != mirrored_logits.shape or len(detections) != len(mirrored_detections):
        raise ValueError("the mirrored pass must have the shape of the image's own")
    width = semantic_logits.shape[-1]
    logits = 0.5 * (semantic_logits + mirrored_logits.flip(-1))
    merged = [
        merge_detections(own, unmirror_detection(other, width), nms_thresh, limit)
        for own, other in zip(detections, mirrored_detections, strict=True)
    ]
    return logits, merged
