"""The k best scores of each row in the order a stable descending sort gives, without sorting the whole row.

torch.topk breaks ties in no documented order, and a full stable sort of 16,000 anchor scores per FPN level costs
far more than the k it keeps. So: the k-th largest value from topk, every entry above it, the first entries (by
index) equal to it until k are chosen, and only those k are stable-sorted. The result is the same indices as
torch.sort(scores, descending=True, stable=True).indices[:, :k], ties included.
"""

from __future__ import annotations

import torch


def stable_top_k(scores: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N) scores -> (B, min(k, N)) int64 indices, best first, equal scores in ascending index order."""
    if scores.ndim != 2:
        raise ValueError(f"stable_top_k: scores must be (B, N), got {tuple(scores.shape)}")
    count = min(int(k), scores.shape[1])
    if count == scores.shape[1] or count == 0 or bool(torch.isnan(scores).any()):
        # NaN has no place in topk's order that matches sort's; the full sort is the definition.
        return torch.sort(scores, dim=1, descending=True, stable=True).indices[:, :count]
    rows = []
    for row in scores:
        kth = torch.topk(row, count, sorted=False).values.min()
        above = torch.nonzero(row > kth).flatten()
        tied = torch.nonzero(row == kth).flatten()[: count - above.shape[0]]
        chosen = torch.sort(torch.cat((above, tied))).values
        rows.append(chosen[torch.sort(row[chosen], descending=True, stable=True).indices])
    return torch.stack(rows)
