"""Range-gated masks (lptpipe.model.mask_redraw) and their use in the panoptic fusion, on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lptpipe.model.fusion import PanopticFusion
from lptpipe.model.mask_redraw import MARGIN, input_ranges, redraw_mask_logits
from lptpipe.model.preprocess import resize_labels

NAN = float("nan")


def native_image(ranges: np.ndarray) -> np.ndarray:
    image = np.zeros((5, *ranges.shape), dtype=np.float32)
    image[0] = ranges
    return image


def test_input_ranges_reads_the_point_nearest_each_footprint_centre():
    ranges = np.array(
        [
            [1, -1, 3, 4, -1, -1, 7, 8],
            [-1, 2, -1, -1, -1, -1, -1, 9],
            [-1, -1, -1, -1, 5, -1, -1, -1],
            [-1, -1, -1, -1, -1, 6, -1, -1],
        ],
        dtype=np.float32,
    )
    # Footprints are 2 x 2; the nearest pixel of output (i, j) is (2i + 1, 2j + 1). (0, 1): (1, 3) is empty, then
    # the ring around it in order, inside the footprint: (1, 2) empty, (0, 3) = 4. (0, 2) and the lower left
    # footprints hold no point.
    expected = np.array([[2, 4, NAN, 9], [NAN, NAN, 6, NAN]], dtype=np.float32)
    np.testing.assert_array_equal(input_ranges(native_image(ranges), (2, 4)).numpy(), expected)


def test_input_ranges_read_the_pixel_the_training_labels_read():
    rng = np.random.default_rng(3)
    ranges = np.where(rng.random((16, 64)) < 0.4, rng.uniform(1, 80, (16, 64)), -1).astype(np.float32)
    pixel_ids = np.arange(ranges.size, dtype=np.int64).reshape(ranges.shape)
    source = resize_labels(pixel_ids, (8, 32), valid=ranges >= 0)
    got = input_ranges(native_image(ranges), (8, 32)).numpy()
    read = ranges.reshape(-1)[source]
    np.testing.assert_array_equal(got, np.where(read >= 0, read, np.nan).astype(np.float32))
    assert np.isfinite(got).sum() > 0 and np.isnan(got).sum() > 0


PEDESTRIAN_RANGES = torch.tensor(
    [[10.0, 10.2, 20.0, NAN], [10.1, 10.4, 20.0, 20.1], [9.2, 10.0, 19.9, NAN]]
)


def test_a_narrow_object_is_drawn_from_the_range_image():
    pasted = torch.full((3, 4), -1.0)
    pasted[0, 0] = 0.5  # the network's mask: one pixel, at 10 m
    # Width 4 px x 10 m x 2 pi / 1024 = 0.25 m: tolerance 0.5 m (the least), narrower than fill_width. 9.2 m is
    # 0.8 m off, the wall at 20 m and the empty pixels are out.
    gated = redraw_mask_logits(pasted, pasted > 0, PEDESTRIAN_RANGES, 4.0, 1024, 0.5, 1.5)
    expected = torch.tensor([[MARGIN, MARGIN, -MARGIN, -MARGIN], [MARGIN, MARGIN, -MARGIN, -MARGIN],
                             [-MARGIN, MARGIN, -MARGIN, -MARGIN]])
    torch.testing.assert_close(gated, expected, rtol=0, atol=0)
    # fill_width 0: nothing enters the mask; what lies off the depth or has no point still leaves it.
    cut = redraw_mask_logits(pasted, pasted > 0, PEDESTRIAN_RANGES, 4.0, 1024, 0.5, 0.0)
    expected_cut = torch.tensor([[0.5, -1.0, -MARGIN, -MARGIN], [-1.0, -1.0, -MARGIN, -MARGIN],
                                 [-MARGIN, -1.0, -MARGIN, -MARGIN]])
    torch.testing.assert_close(cut, expected_cut, rtol=0, atol=0)


def test_without_a_mask_the_reference_is_the_near_quartile_of_the_box():
    ranges = torch.tensor([[5.0, 30.0, 30.0, 30.0], [5.1, 30.0, 30.0, 30.0]])
    pasted = torch.full((2, 4), -3.0)
    # Sorted: 5.0, 5.1, 30 x 6; the lower first quartile (index 1) is 5.1, where the median would be 30.
    gated = redraw_mask_logits(pasted, pasted > 0, ranges, 4.0, 1024, 0.5, 1.5)
    expected = torch.full((2, 4), -3.0)
    expected[:, 0] = MARGIN
    torch.testing.assert_close(gated, expected, rtol=0, atol=0)


def test_a_wide_object_keeps_its_own_mask_within_its_depth():
    # A car's side at 18..23 m and the road behind at 26 m, where the network's mask bleeds. Width 40 px x 20 m
    # x 2 pi / 1024 = 4.91 m: the tolerance; reference the lower median of the masked ranges, 20 m.
    ranges = torch.tensor([[18.0, 20.0, 23.0, 26.0]])
    pasted = torch.tensor([[1.0, 3.0, 1.0, 1.0]])
    width = 40 * 20 * 2 * math.pi / 1024
    assert 4.9 < width < 5.0
    gated = redraw_mask_logits(pasted, pasted > 0, ranges, 40.0, 1024, 0.5, 1.5)
    torch.testing.assert_close(gated, torch.tensor([[1.0, 3.0, 1.0, -MARGIN]]), rtol=0, atol=0)


def test_a_box_without_points_is_left_as_drawn():
    pasted = torch.tensor([[0.7, -0.2], [1.5, -4.0]])
    ranges = torch.full((2, 2), NAN)
    assert torch.equal(redraw_mask_logits(pasted, pasted > 0, ranges, 2.0, 1024, 0.5, 1.5), pasted)


def fusion_case():
    """A pedestrian (label 1) whose mask head drew nothing: 8 px at 10 m in its 4 x 4 box, a wall at 25 m behind."""
    height, width = 8, 1024
    semantic = torch.full((16, height, width), -5.0)
    semantic[10] = 1.0  # the first stuff class everywhere
    boxes = torch.tensor([[2.0, 1.0, 6.0, 5.0]])  # cols 2..5, rows 1..4
    scores = torch.tensor([0.6])
    labels = torch.tensor([1])
    mask_logits = torch.full((1, 28, 28), -3.0)
    ranges = torch.full((height, width), NAN)
    ranges[1:5, 2:6] = 25.0
    pedestrian = torch.zeros((height, width), dtype=torch.bool)
    pedestrian[1:5, 3:5] = True
    ranges[pedestrian] = 10.0
    return semantic, boxes, scores, labels, mask_logits, ranges, pedestrian


def test_the_gated_fusion_places_the_object_the_mask_head_missed():
    semantic, boxes, scores, labels, mask_logits, ranges, pedestrian = fusion_case()
    plain = PanopticFusion()(semantic, boxes, scores, labels, mask_logits)
    assert plain.instance_ids.numel() == 0 and int(plain.instance.max()) == 0
    gated = PanopticFusion(range_gate=0.5)(semantic, boxes, scores, labels, mask_logits, ranges)
    # The box's near quartile is the pedestrian's 10 m; FL there = (sigmoid(8) + sigmoid(-5)) x 3 > 1, the stuff
    # logit; the wall keeps ML_A = -12 and stays stuff.
    assert gated.instance_classes.tolist() == [2]
    assert torch.equal(gated.instance == 1, pedestrian)
    assert torch.equal(gated.semantic[pedestrian], torch.full((8,), 2))
    assert bool((gated.semantic[~pedestrian] == 11).all())


def test_the_gated_fusion_needs_ranges_of_the_image_size():
    semantic, boxes, scores, labels, mask_logits, ranges, _ = fusion_case()
    fusion = PanopticFusion(range_gate=0.5)
    with pytest.raises(ValueError, match="range_gate > 0 needs the ranges"):
        fusion(semantic, boxes, scores, labels, mask_logits)
    with pytest.raises(ValueError, match=r"ranges must be \(8, 1024\)"):
        fusion(semantic, boxes, scores, labels, mask_logits, ranges[:4])
    with pytest.raises(ValueError, match="range_gate must be >= 0 metres"):
        PanopticFusion(range_gate=-1.0)
    with pytest.raises(ValueError, match="range_gate_fill_width must be >= 0 metres"):
        PanopticFusion(range_gate=0.5, range_gate_fill_width=float("nan"))
