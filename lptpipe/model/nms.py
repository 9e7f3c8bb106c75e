"""Exact greedy non-maximum suppression with a documented, deterministic tie order.

Order: candidates are visited by descending score; equal scores are visited in ascending input index (a stable
sort). A visited box is kept unless an already kept box overlaps it with IoU strictly greater than the threshold.
The kept indices come back in visiting order, so they are sorted by (score descending, index ascending).

On the CPU the suppression is a numba loop that computes each IoU only against the boxes kept so far, with
box_ops.box_iou's float operations in its order, so it keeps exactly what the (N, N) overlap matrix of the
torch path (used on other devices) keeps. Where torchvision imports, its compiled kernel does the suppression
(`nms`), fed with the boxes already in our visiting order and strictly decreasing stand-in scores, so it has no
ties to break and keeps exactly what the plain-torch path (`nms_torch`) keeps, up to float rounding of IoUs that
sit on the threshold.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit

from lptpipe.model.box_ops import _UNION_EPS, box_iou

try:  # pragma: no cover - depends on the environment
    from torchvision.ops import nms as _torchvision_nms
except (ImportError, RuntimeError, OSError):  # optional; a torchvision built for another torch fails with RuntimeError
    _torchvision_nms = None

# Row chunk for the IoU matrix: bounds the float temporary to CHUNK x N.
_IOU_ROW_CHUNK = 1024


def has_torchvision_nms() -> bool:
    """True when the compiled torchvision kernel is used by `nms`."""
    return _torchvision_nms is not None


def _visiting_order(scores: torch.Tensor) -> torch.Tensor:
    return torch.sort(scores, descending=True, stable=True).indices


def _overlap_matrix(boxes: torch.Tensor, iou_threshold: float) -> np.ndarray:
    """(N, N) bool: IoU(i, j) > threshold, built in row chunks."""
    n = boxes.shape[0]
    rows = []
    for start in range(0, n, _IOU_ROW_CHUNK):
        rows.append((box_iou(boxes[start : start + _IOU_ROW_CHUNK], boxes) > iou_threshold).cpu())
    return torch.cat(rows, dim=0).numpy()


def _greedy_keep(overlaps: np.ndarray) -> np.ndarray:
    """Greedy suppression over boxes already in visiting order."""
    n = overlaps.shape[0]
    removed = np.zeros(n, dtype=bool)
    keep = []
    for i in range(n):
        if removed[i]:
            continue
        keep.append(i)
        removed[i + 1 :] |= overlaps[i, i + 1 :]
    return np.asarray(keep, dtype=np.int64)


@njit(cache=True)
def _greedy_keep_boxes(boxes: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy suppression over (N, 4) boxes already in visiting order, IoUs computed as box_iou computes them
    (in the boxes' float type: the constants are cast to it, as torch casts a Python scalar)."""
    n = boxes.shape[0]
    zero = boxes.dtype.type(0.0)
    eps = boxes.dtype.type(_UNION_EPS)
    threshold = boxes.dtype.type(iou_threshold)
    areas = np.empty(n, dtype=boxes.dtype)
    for i in range(n):
        areas[i] = max(boxes[i, 2] - boxes[i, 0], zero) * max(boxes[i, 3] - boxes[i, 1], zero)
    removed = np.zeros(n, dtype=np.bool_)
    keep = np.empty(n, dtype=np.int64)
    count = 0
    for i in range(n):
        if removed[i]:
            continue
        keep[count] = i
        count += 1
        for j in range(i + 1, n):
            if removed[j]:
                continue
            width = max(min(boxes[i, 2], boxes[j, 2]) - max(boxes[i, 0], boxes[j, 0]), zero)
            height = max(min(boxes[i, 3], boxes[j, 3]) - max(boxes[i, 1], boxes[j, 1]), zero)
            inter = width * height
            union = max(areas[i] + areas[j] - inter, eps)
            if inter / union > threshold:
                removed[j] = True
    return keep[:count]


def _check(boxes: torch.Tensor, scores: torch.Tensor) -> None:
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"nms: boxes must be (N, 4), got {tuple(boxes.shape)}")
    if scores.shape != (boxes.shape[0],):
        raise ValueError(f"nms: scores must be ({boxes.shape[0]},), got {tuple(scores.shape)}")


def nms_torch(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """Greedy NMS without torchvision: int64 indices of the kept boxes, by (score descending, index ascending).

    On the CPU a numba loop, O(N x kept) time; elsewhere the (N, N) overlap matrix (N^2 bytes) in torch.
    """
    _check(boxes, scores)
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    order = _visiting_order(scores)
    ordered = boxes[order]
    if ordered.device.type == "cpu" and ordered.dtype in (torch.float32, torch.float64):
        keep = _greedy_keep_boxes(ordered.contiguous().numpy(), float(iou_threshold))
    else:
        keep = _greedy_keep(_overlap_matrix(ordered, iou_threshold))
    return order[torch.from_numpy(keep).to(order.device)]


def nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """Greedy NMS (see the module docstring for the order); torchvision's kernel where it imports."""
    if _torchvision_nms is None:
        return nms_torch(boxes, scores, iou_threshold)
    _check(boxes, scores)
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    order = _visiting_order(scores)
    ordered = boxes[order]
    if ordered.dtype not in (torch.float32, torch.float64):
        ordered = ordered.float()
    # Ranks are exact in float32 up to 2^24 boxes, far more than any caller passes.
    ranks = -torch.arange(order.shape[0], device=boxes.device, dtype=ordered.dtype)
    keep = _torchvision_nms(ordered, ranks, float(iou_threshold))
    return order[keep]


def batched_nms(
    boxes: torch.Tensor, scores: torch.Tensor, groups: torch.Tensor, iou_threshold: float
) -> torch.Tensor:
    """NMS run independently within each group id (class or pyramid level); boxes of different groups never
    suppress each other. Returns int64 indices sorted by (score descending, index ascending).

    One NMS per group keeps the overlap matrices small (the RPN has 4 levels x 2000 boxes, the detector 10
    classes x 1000) and never shifts coordinates, so the IoUs are exact.
    """
    _check(boxes, scores)
    if groups.shape != scores.shape:
        raise ValueError(f"batched_nms: groups must be {tuple(scores.shape)}, got {tuple(groups.shape)}")
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    kept = []
    for group in torch.unique(groups):
        members = torch.nonzero(groups == group).flatten()
        kept.append(members[nms(boxes[members], scores[members], iou_threshold)])
    keep = torch.sort(torch.cat(kept)).values
    return keep[_visiting_order(scores[keep])]
