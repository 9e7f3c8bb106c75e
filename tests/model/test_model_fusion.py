"""Panoptic fusion on constructed logits and detections, against hand-derived panoptic images.

Small cases use 2 thing classes (channels 0, 1 -> challenge 1, 2) and 2 stuff classes (channels 2, 3 ->
challenge 3, 4) on a 4 x 8 image; constant 28 x 28 mask logits paste to that constant inside the box.
"""

from __future__ import annotations

import pytest
import torch

from lptpipe.model.fusion import PanopticFusion, box_pixel_range, paste_mask_logits

HEIGHT, WIDTH = 4, 8


def fusion(**kwargs) -> PanopticFusion:
    options = dict(num_thing_classes=2, num_stuff_classes=2, reference_size=None, min_stuff_area=1)
    options.update(kwargs)
    return PanopticFusion(**options)


def logits(thing0=0.0, thing1=0.0, stuff0=1.0, stuff1=0.5) -> torch.Tensor:
    return torch.stack([torch.full((HEIGHT, WIDTH), float(v)) for v in (thing0, thing1, stuff0, stuff1)])


def detections(*rows):
    """rows of (box, label, score, constant mask logit)."""
    boxes = torch.tensor([r[0] for r in rows], dtype=torch.float32).reshape(-1, 4)
    labels = torch.tensor([r[1] for r in rows], dtype=torch.int64)
    scores = torch.tensor([r[2] for r in rows], dtype=torch.float32)
    masks = torch.stack([torch.full((28, 28), float(r[3])) for r in rows]) if rows else torch.zeros(0, 28, 28)
    return boxes, scores, labels, masks


def grid(rows: list[str]) -> torch.Tensor:
    return torch.tensor([[int(c) for c in row] for row in rows], dtype=torch.int64)


def check_invariants(result, num_things: int) -> None:
    k = result.instance_classes.shape[0]
    assert result.instance_ids.tolist() == list(range(1, k + 1))
    present = sorted(set(torch.unique(result.instance).tolist()) - {0})
    assert present == list(range(1, k + 1))  # compact ids, every listed instance has pixels
    thing_pixel = result.instance > 0
    assert torch.equal(result.semantic[thing_pixel], result.instance_classes[result.instance[thing_pixel] - 1])
    assert bool(((result.instance_classes >= 1) & (result.instance_classes <= num_things)).all())
    is_thing_class = (result.semantic >= 1) & (result.semantic <= num_things)
    assert torch.equal(is_thing_class, thing_pixel)  # thing pixels <-> instances
    assert bool((result.instance[result.semantic > num_things] == 0).all())  # stuff has instance 0
    assert bool((result.instance[result.semantic == 0] == 0).all())  # void is class 0, instance 0
    assert result.semantic.dtype == torch.int64 and result.instance.dtype == torch.int64


def test_overlap_drop_thing_argmax_void_and_stuff_area_filter():
    semantic = logits()
    semantic[1, :, 4:6] = 3.0  # a thing wins the semantic argmax in columns 4-5, which no kept box covers
    semantic[3, 3, 7] = 2.0  # a 1-pixel stuff-1 segment
    dets = detections(
        ([0, 0, 4, 4], 0, 0.9, 2.0),
        ([2, 0, 6, 4], 1, 0.8, 2.0),  # half its mask is occupied by the first: 0.5 > 0.1, dropped
        ([6, 0, 8, 2], 1, 0.7, 2.0),
    )
    result = fusion(min_stuff_area=2)(semantic, *dets)
    # FL inside a box = (sigmoid(8) + sigmoid(0)) * 8 = 12 beats the best stuff logit 1; outside it is 0 < 1.
    assert torch.equal(result.semantic, grid(["11110022", "11110022", "11110033", "11110030"]))
    assert torch.equal(result.instance, grid(["11110022", "11110022", "11110000", "11110000"]))
    assert result.instance_classes.tolist() == [1, 2]
    assert result.instance_scores.tolist() == pytest.approx([0.9, 0.7])
    assert result.instance_detections.tolist() == [0, 2] and result.overlap_dropped.tolist() == [False, True, False]
    check_invariants(result, 2)
    # The 1-pixel stuff-1 segment survives a threshold of 1; a threshold of 4 also removes stuff-0's 3 pixels.
    assert fusion(min_stuff_area=1)(semantic, *dets).semantic[3, 7].item() == 4
    assert fusion(min_stuff_area=4)(semantic, *dets).semantic[2:, 6:].tolist() == [[0, 0], [0, 0]]


def test_score_order_compact_ids_and_instances_without_pixels_disappear():
    dets = detections(
        ([0, 0, 2, 4], 1, 0.5, 2.0),
        ([4, 0, 8, 4], 0, 0.9, 2.0),
        ([2, 0, 4, 4], 0, 0.7, -3.0),  # empty mask: kept, but FL = (s(-12) + s(0)) * -12 < 1 wins nothing
    )
    result = fusion()(logits(), *dets)
    assert torch.equal(result.instance, grid(["22001111"] * 4))
    assert torch.equal(result.semantic, grid(["22331111"] * 4))
    assert result.instance_classes.tolist() == [1, 2] and result.instance_scores.tolist() == pytest.approx([0.9, 0.5])
    # The third passed the overlap filter and won no pixel: neither dropped nor an instance.
    assert result.instance_detections.tolist() == [1, 0] and not result.overlap_dropped.any()
    check_invariants(result, 2)


def test_empty_mask_quirk_keeps_the_instance_and_occupies_nothing():
    semantic = logits()
    semantic[0, :, 0:4] = 20.0  # its class is sure inside the box
    empty = ([0, 0, 4, 4], 0, 0.9, -3.0)  # sigmoid(-3) < 0.5 everywhere: |m| = 0, the 0/0 test keeps it
    result = fusion()(semantic, *detections(empty))
    # FL = (sigmoid(-12) + sigmoid(20)) * (-12 + 20) = 8 > 1: it wins its box through the semantic term.
    assert torch.equal(result.instance, grid(["11110000"] * 4))
    assert torch.equal(result.semantic, grid(["11113333"] * 4))
    # An empty mask occupies nothing, so a full mask on the same box passes the overlap test, and its larger FL
    # (sigmoid(8) + sigmoid(20)) * 28 takes every pixel: the empty one disappears.
    full = ([0, 0, 4, 4], 0, 0.8, 2.0)
    result = fusion()(semantic, *detections(empty, full))
    assert torch.equal(result.instance, grid(["11110000"] * 4))
    assert result.instance_scores.tolist() == pytest.approx([0.8])
    check_invariants(result, 2)


def test_fl_is_zero_outside_the_box_unless_confined():
    semantic = logits(stuff0=-1.0, stuff1=-1.0)
    semantic[0, :, 4:] = 2.0  # a thing according to the semantic head, but no detection covers it
    semantic[2, :, 7] = 0.0  # where the best stuff logit ties with FL = 0, stuff wins (first maximum)
    dets = detections(([0, 0, 4, 4], 0, 0.9, 2.0))
    released = fusion()(semantic, *dets)
    # Outside its box the instance's FL is 0, above every stuff logit (-1): as released, it takes those pixels.
    assert torch.equal(released.instance, grid(["11111110"] * 4))
    assert torch.equal(released.semantic, grid(["11111110"] * 4))  # column 7: argmax is the thing -> void
    confined = fusion(confine_to_box=True)(semantic, *dets)
    assert torch.equal(confined.instance, grid(["11110000"] * 4))
    assert torch.equal(confined.semantic, grid(["11110000"] * 4))
    check_invariants(released, 2)
    check_invariants(confined, 2)


def test_score_threshold_and_no_detections():
    dets = detections(([0, 0, 4, 4], 0, 0.3, 2.0), ([4, 0, 8, 4], 1, 0.5, 2.0))
    result = fusion(score_thresh=0.5)(logits(), *dets)  # 0.3 dropped, 0.5 (not below) kept
    assert torch.equal(result.instance, grid(["00001111"] * 4))
    assert torch.equal(result.semantic, grid(["33332222"] * 4))
    semantic = logits()
    semantic[0, 0, 0] = 5.0
    result = fusion()(semantic, *detections())
    assert result.instance.abs().sum() == 0 and result.instance_ids.numel() == 0
    assert result.semantic[0, 0].item() == 0 and bool((result.semantic.flatten()[1:] == 3).all())


def test_paste_is_bilinear_inside_the_box():
    box = torch.tensor([0.0, 0.0, 4.0, 4.0])
    pasted = paste_mask_logits(torch.tensor([[0.0, 4.0], [8.0, 12.0]]), box, box_pixel_range(box, (4, 4)))
    # Pixel centres map to mask coordinates -0.25, 0.25, 0.75, 1.25 (clamped at the edge cells).
    expected = torch.tensor([[0.0, 1, 3, 4], [2, 3, 5, 6], [6, 7, 9, 10], [8, 9, 11, 12]])
    assert torch.allclose(pasted, expected)
    assert box_pixel_range(torch.tensor([0.4, 0.0, 2.6, 1.0]), (4, 8)) == (0, 1, 0, 3)
    assert box_pixel_range(torch.tensor([0.6, -3.0, 2.4, 9.0]), (4, 8)) == (0, 4, 1, 2)
    assert box_pixel_range(torch.tensor([5.0, 1.0, 5.2, 3.0]), (4, 8)) == (1, 3, 5, 5)  # no pixel centre inside


def test_min_stuff_area_scales_with_image_area():
    default = PanopticFusion()
    assert default.stuff_area_threshold((256, 4096)) == 4096
    assert default.stuff_area_threshold((128, 2048)) == 1024
    assert PanopticFusion(reference_size=None, min_stuff_area=50).stuff_area_threshold((128, 2048)) == 50


@pytest.mark.parametrize("seed", range(6))
def test_invariants_on_random_inputs(seed):
    gen = torch.Generator().manual_seed(seed)
    height, width, count = 32, 64, 25
    semantic = torch.randn(16, height, width, generator=gen) * 3
    xy = torch.rand(count, 2, generator=gen) * torch.tensor([width - 4.0, height - 4.0])
    boxes = torch.cat((xy, xy + 2 + torch.rand(count, 2, generator=gen) * 20), 1)
    scores = torch.rand(count, generator=gen)
    scores[:3] = scores[3]  # ties
    labels = torch.randint(0, 10, (count,), generator=gen)
    masks = torch.randn(count, 28, 28, generator=gen) * 4
    fuse = PanopticFusion(min_stuff_area=4096)  # 4096 at 256 x 4096 -> 8 px here
    result = fuse(semantic, boxes, scores, labels, masks)
    check_invariants(result, 10)
    stuff = result.semantic[result.semantic > 10]
    assert all(int((stuff == c).sum()) >= 8 for c in torch.unique(stuff).tolist())
    again = fuse(semantic, boxes, scores, labels, masks)
    assert torch.equal(result.semantic, again.semantic) and torch.equal(result.instance, again.instance)
    assert torch.equal(result.instance_scores, result.instance_scores.sort(descending=True, stable=True).values)


def test_bad_inputs_are_reported():
    fuse = fusion()
    boxes, scores, labels, masks = detections(([0, 0, 4, 4], 0, 0.9, 2.0))
    with pytest.raises(ValueError, match="semantic logits"):
        fuse(torch.zeros(5, HEIGHT, WIDTH), boxes, scores, labels, masks)
    with pytest.raises(ValueError, match="thing indices"):
        fuse(logits(), boxes, scores, labels + 2, masks)
    with pytest.raises(ValueError, match="mask logits"):
        fuse(logits(), boxes, scores, labels, masks[:, 0])
