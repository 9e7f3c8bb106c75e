"""OHEM cross-entropy checked by hand on tiny cases."""

from __future__ import annotations

import math

import pytest
import torch

from lptpipe.model.semantic_loss import semantic_ohem_loss


def two_class_logits(margins: list[float]) -> torch.Tensor:
    """(1, 2, 1, N) logits (0, m): the loss of label 0 at a pixel is log(1 + e^m)."""
    logits = torch.zeros(1, 2, 1, len(margins))
    logits[0, 1, 0] = torch.tensor(margins)
    return logits


def test_keeps_the_worst_quarter_with_ignored_pixels_in_the_pool() -> None:
    logits = two_class_logits([0.0, 2.0, -1.0, 3.0])
    labels = torch.tensor([[[0, 0, 0, 255]]])
    # Pixel losses: log 2, log(1 + e^2), log(1 + e^-1), 0 (ignored). N = 4, keep ceil(1) = 1.
    assert semantic_ohem_loss(logits, labels).item() == pytest.approx(math.log1p(math.e**2), rel=1e-6)
    # keep 2 of 4
    expected_half = (math.log1p(math.e**2) + math.log(2.0)) / 2
    assert semantic_ohem_loss(logits, labels, top_fraction=0.5).item() == pytest.approx(expected_half, rel=1e-6)
    # fraction 1: the plain mean over all 4 pixels, the ignored one counting 0
    expected_all = (math.log(2.0) + math.log1p(math.e**2) + math.log1p(math.e**-1)) / 4
    assert semantic_ohem_loss(logits, labels, top_fraction=1.0).item() == pytest.approx(expected_all, rel=1e-6)


def test_keep_count_rounds_up_and_spans_the_batch() -> None:
    # N = 5: ceil(1.25) = 2 pixels kept.
    logits = two_class_logits([4.0, 1.0, 0.0, -2.0, 3.0])
    labels = torch.zeros(1, 1, 5, dtype=torch.long)
    expected = (math.log1p(math.e**4) + math.log1p(math.e**3)) / 2
    assert semantic_ohem_loss(logits, labels).item() == pytest.approx(expected, rel=1e-6)
    # The pool is the whole batch: the two worst pixels sit in different images.
    batch_logits = torch.cat((two_class_logits([4.0, 0.0, -1.0, -1.0]), two_class_logits([-1.0, -1.0, 3.0, 0.0])))
    batch_labels = torch.zeros(2, 1, 4, dtype=torch.long)
    loss = semantic_ohem_loss(batch_logits, batch_labels)  # N = 8, keep 2
    assert loss.item() == pytest.approx(expected, rel=1e-6)


def test_gradient_only_reaches_kept_pixels() -> None:
    logits = two_class_logits([0.0, 2.0, -1.0, 3.0]).requires_grad_()
    semantic_ohem_loss(logits, torch.tensor([[[0, 0, 0, 0]]])).backward()
    touched = logits.grad.abs().sum(dim=1)[0, 0]
    assert touched.tolist()[:3] == [0.0, 0.0, 0.0] and touched[3] > 0


def test_all_ignored_gives_zero_and_bad_labels_are_named() -> None:
    logits = two_class_logits([1.0, 2.0])
    assert semantic_ohem_loss(logits, torch.full((1, 1, 2), 255)).item() == 0.0
    with pytest.raises(ValueError, match=r"outside \[0, 2\).*\[7\]"):
        semantic_ohem_loss(logits, torch.tensor([[[0, 7]]]))
    with pytest.raises(ValueError, match="do not match"):
        semantic_ohem_loss(logits, torch.zeros(1, 1, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="top_fraction"):
        semantic_ohem_loss(logits, torch.zeros(1, 1, 2, dtype=torch.long), top_fraction=0.0)


def test_labels_with_a_channel_axis_are_accepted() -> None:
    logits = two_class_logits([0.0, 2.0, -1.0, 3.0])
    labels = torch.tensor([[[0, 1, 0, 255]]])
    assert semantic_ohem_loss(logits, labels.unsqueeze(1)).item() == semantic_ohem_loss(logits, labels).item()
