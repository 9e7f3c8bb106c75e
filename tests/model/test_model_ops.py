"""Detection ops against hand-computed cases: boxes, NMS, RoIAlign, level mapping, box coding, matching,
sampling and anchors."""

from __future__ import annotations

import math

import pytest
import torch

from lptpipe.model import nms as nms_module
from lptpipe.model import roi_align as roi_align_module
from lptpipe.model.anchor_utils import AnchorGenerator
from lptpipe.model.box_coder import BoxCoder
from lptpipe.model.box_ops import box_area, box_iou, boxes_to_rois, clip_boxes_to_image, remove_small_boxes
from lptpipe.model.matcher import IGNORE, NEGATIVE, MaxIoUMatcher
from lptpipe.model.nms import batched_nms, nms, nms_torch
from lptpipe.model.roi_align import MultiLevelRoIAlign, as_feature_list, map_rois_to_levels, roi_align_torch
from lptpipe.model.sampler import RandomSampler, add_gt_to_proposals


def t(values, dtype=torch.float32):
    return torch.tensor(values, dtype=dtype)


# Box ops ---------------------------------------------------------------------------------------------------------


def test_box_iou_hand_cases():
    a = t([[0, 0, 2, 2], [0, 0, 4, 4]])
    b = t([[1, 1, 3, 3], [2, 0, 4, 2], [1, 1, 2, 2], [0, 0, 2, 2]])
    expected = t([[1 / 7, 0, 1 / 4, 1], [4 / 16, 4 / 16, 1 / 16, 4 / 16]])
    assert torch.allclose(box_iou(a, b), expected)
    assert torch.equal(box_area(t([[0, 0, 2, 3], [3, 3, 1, 1]])), t([6, 0]))
    # Two empty boxes: 0, not NaN.
    assert box_iou(t([[1, 1, 1, 1]]), t([[1, 1, 1, 1]])).item() == 0.0


def test_clip_remove_small_and_rois():
    clipped = clip_boxes_to_image(t([[-1, -2, 5, 9], [1, 1, 2, 2]]), (8, 4))
    assert torch.equal(clipped, t([[0, 0, 4, 8], [1, 1, 2, 2]]))
    boxes = t([[0, 0, 0, 5], [0, 0, 1, 1], [0, 0, 1, 2], [0, 0, 2, 2]])
    assert remove_small_boxes(boxes, 0.0).tolist() == [1, 2, 3]
    assert remove_small_boxes(boxes, 1.0).tolist() == [3]  # strictly greater
    rois = boxes_to_rois([t([[1, 2, 3, 4]]), torch.zeros(0, 4), t([[5, 6, 7, 8], [0, 0, 1, 1]])])
    assert torch.equal(rois, t([[0, 1, 2, 3, 4], [2, 5, 6, 7, 8], [2, 0, 0, 1, 1]]))


# NMS -------------------------------------------------------------------------------------------------------------


def test_nms_four_boxes_greedy_chain():
    # A=[0,0,10,10] .9, B=[1,1,11,11] .8, C=[20,20,30,30] .7, D=[2,2,12,12] .6, given in the order B, D, A, C.
    # IoU(A,B) = 81/119 > 0.5 so B goes; IoU(A,D) = 64/136 < 0.5 and B, which would suppress D, is gone: exact
    # greedy keeps D.
    boxes = t([[1, 1, 11, 11], [2, 2, 12, 12], [0, 0, 10, 10], [20, 20, 30, 30]])
    scores = t([0.8, 0.6, 0.9, 0.7])
    for fn in (nms, nms_torch):
        assert fn(boxes, scores, 0.5).tolist() == [2, 3, 1]
        assert fn(boxes, scores, 0.7).tolist() == [2, 0, 3, 1]
        assert fn(boxes, scores, 0.4).tolist() == [2, 3]


def test_nms_threshold_is_strict_and_ties_go_to_lower_index():
    half = t([[0, 0, 3, 1], [1, 0, 4, 1]])  # IoU exactly 0.5
    assert nms_torch(half, t([0.9, 0.8]), 0.5).tolist() == [0, 1]
    assert nms_torch(half, t([0.9, 0.8]), 0.49).tolist() == [0]
    same = t([[0, 0, 10, 10], [0, 0, 10, 10], [50, 50, 60, 60]])
    assert nms_torch(same, t([0.5, 0.5, 0.5]), 0.5).tolist() == [0, 2]
    assert nms_torch(same[[1, 0, 2]], t([0.5, 0.5, 0.5]), 0.5).tolist() == [0, 2]
    assert nms_torch(torch.zeros(0, 4), torch.zeros(0), 0.5).tolist() == []


def test_batched_nms_groups_do_not_interact_and_order_by_score():
    boxes = t([[0, 0, 10, 10], [0, 0, 10, 10], [1, 0, 10, 10], [30, 30, 40, 40]])
    scores = t([0.3, 0.9, 0.8, 0.3])
    groups = torch.tensor([0, 1, 1, 0])
    # Group 1: box 2 is suppressed by box 1. Group 0: boxes 0 and 3 are disjoint. Ties (0.3) by index.
    assert batched_nms(boxes, scores, groups, 0.5).tolist() == [1, 0, 3]
    with pytest.raises(ValueError, match="groups"):
        batched_nms(boxes, scores, groups[:2], 0.5)


def test_nms_random_matches_brute_force_definition():
    gen = torch.Generator().manual_seed(3)
    xy = torch.rand(60, 2, generator=gen) * 50
    wh = torch.rand(60, 2, generator=gen) * 20 + 1
    boxes = torch.cat((xy, xy + wh), 1)
    scores = torch.rand(60, generator=gen)
    keep = nms_torch(boxes, scores, 0.3).tolist()
    order = sorted(range(60), key=lambda i: (-float(scores[i]), i))
    iou = box_iou(boxes, boxes)
    expected = []
    for i in order:
        if all(float(iou[i, j]) <= 0.3 for j in expected):
            expected.append(i)
    assert keep == expected


@pytest.mark.skipif(not nms_module.has_torchvision_nms(), reason="torchvision is not installed")
def test_torchvision_nms_matches_plain_torch():
    gen = torch.Generator().manual_seed(5)
    xy = torch.rand(500, 2, generator=gen) * 200
    boxes = torch.cat((xy, xy + torch.rand(500, 2, generator=gen) * 40 + 1), 1)
    scores = torch.rand(500, generator=gen)
    scores[::7] = 0.5  # ties
    assert torch.equal(nms(boxes, scores, 0.5), nms_torch(boxes, scores, 0.5))


# RoIAlign --------------------------------------------------------------------------------------------------------


def ramp(height: int, width: int) -> torch.Tensor:
    """f(y, x) = (x + 1) + 10 y: bilinear interpolation reproduces it exactly."""
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    return ((xs + 1) + 10 * ys).float()[None, None]


def squares(width: int) -> torch.Tensor:
    """f(y, x) = x^2 on every row: bilinear interpolation differs from x^2 between pixels."""
    return (torch.arange(width).float() ** 2).expand(3, width)[None, None].contiguous()


def test_roi_align_ramp_bin_centres():
    # aligned: box [1,1,3,3] -> [0.5,0.5,2.5,2.5], 2x2 bins of 1 px, 1 sample at each bin centre (1 or 2).
    out = roi_align_torch(ramp(4, 4), t([[0, 1, 1, 3, 3]]), 2, 1.0, 1, True)
    assert torch.allclose(out[0, 0], t([[12, 13], [22, 23]]))
    # 2x2 samples of one 2 px bin average to the value at its centre (1.5, 1.5) for a linear ramp.
    out = roi_align_torch(ramp(4, 4), t([[0, 1, 1, 3, 3]]), 1, 1.0, 2, True)
    assert torch.allclose(out, t([[[[2.5 + 15]]]]))


def test_roi_align_bilinear_between_pixels():
    # Sample at (x 1.5, y 0.5) of f = x^2 + 100 y^2: (1 + 4) / 2 + (0 + 100) / 2 = 52.5 (x^2 + 100 y^2 = 27.25).
    ys, xs = torch.meshgrid(torch.arange(3).float(), torch.arange(4).float(), indexing="ij")
    feature = (xs**2 + 100 * ys**2)[None, None]
    out = roi_align_torch(feature, t([[0, 1.5, 0.5, 2.5, 1.5]]), 1, 1.0, 1, True)
    assert out.item() == pytest.approx(52.5)
    # aligned=False: no half-pixel shift, centre (x 2, y 1) -> 4 + 100.
    out = roi_align_torch(feature, t([[0, 1.5, 0.5, 2.5, 1.5]]), 1, 1.0, 1, False)
    assert out.item() == pytest.approx(104.0)


def test_roi_align_border_rules():
    feature = ramp(3, 4)  # W = 4; row 1 -> +10
    cases = [
        (-1.0, 11.0),  # centre at x = -1: inside the 1 px margin, clamped to column 0 -> 1 + 10
        (-1.25, 0.0),  # further out: contributes 0
        (3.5, 14.0),  # beyond the last centre: clamped to column 3 -> 4 + 10
        (4.0, 14.0),  # at x = W: still clamped
        (4.1, 0.0),  # past W: 0
    ]
    for centre, expected in cases:
        # aligned shifts the box by -0.5, so [centre, centre + 1] becomes a 1 px bin centred at `centre`.
        roi = t([[0, centre, 1.0, centre + 1.0, 2.0]])
        out = roi_align_torch(feature, roi, 1, 1.0, 1, True)
        assert out.item() == pytest.approx(expected), centre


def test_roi_align_adaptive_vs_fixed_sampling():
    # Box [0.5, 0.5, 3.5, 1.5] -> [0, 0, 3, 1]; one bin 3 px wide.
    # adaptive: ceil(3) = 3 samples at x 0.5, 1.5, 2.5 -> (0.5 + 2.5 + 6.5) / 3; ratio 2: x 0.75, 2.25 -> 3.0.
    roi = t([[0, 0.5, 0.5, 3.5, 1.5]])
    assert roi_align_torch(squares(4), roi, 1, 1.0, 0, True).item() == pytest.approx(9.5 / 3)
    assert roi_align_torch(squares(4), roi, 1, 1.0, 2, True).item() == pytest.approx(3.0)


def test_roi_align_spatial_scale_batch_index_and_empty():
    feature = torch.cat((squares(4), 10 * squares(4)))  # image 1 is ten times image 0
    # Stride 2: box [2, 0, 4, 2] -> [1, 0, 2, 1] -> aligned [0.5, -0.5, 1.5, 0.5]: centre x 1 -> 1 (x10 on image 1).
    out = roi_align_torch(feature, t([[0, 2, 0, 4, 2], [1, 2, 0, 4, 2], [1, 3, 1, 3, 1]]), 1, 0.5, 0, True)
    assert out.flatten().tolist() == pytest.approx([1.0, 10.0, 0.0])  # an empty RoI gives 0
    assert roi_align_torch(feature, torch.zeros(0, 5), 7).shape == (0, 1, 7, 7)
    with pytest.raises(ValueError, match="rois"):
        roi_align_torch(feature, torch.zeros(3, 4), 7)


def test_roi_align_gradient_is_correct():
    gen = torch.Generator().manual_seed(0)
    feature = torch.rand(2, 2, 5, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    rois = torch.tensor(
        [[0, 0.3, 0.7, 4.1, 3.9], [1, -0.5, 1.0, 7.0, 4.5], [0, 2.2, 2.2, 2.9, 3.1]], dtype=torch.float64
    )
    assert torch.autograd.gradcheck(lambda f: roi_align_torch(f, rois, 3, 1.0, 0, True), (feature,))


def test_roi_align_chunking_does_not_change_values(monkeypatch):
    gen = torch.Generator().manual_seed(1)
    feature = torch.rand(2, 3, 8, 8, generator=gen)
    xy = torch.rand(40, 2, generator=gen) * 20
    images = torch.randint(0, 2, (40, 1), generator=gen).float()
    rois = torch.cat((images, xy, xy + 4 + 10 * torch.rand(40, 2, generator=gen)), 1)
    full = roi_align_torch(feature, rois, 2, 0.5, 0, True)
    monkeypatch.setattr(roi_align_module, "_MAX_CHUNK_ELEMENTS", 1)
    assert torch.allclose(roi_align_torch(feature, rois, 2, 0.5, 0, True), full, atol=1e-6)


@pytest.mark.skipif(not roi_align_module.has_torchvision_roi_align(), reason="torchvision is not installed")
def test_torchvision_roi_align_matches_plain_torch():
    gen = torch.Generator().manual_seed(2)
    feature = torch.rand(2, 4, 16, 24, generator=gen)
    xy = torch.rand(50, 2, generator=gen) * 80 - 4
    images = torch.randint(0, 2, (50, 1), generator=gen).float()
    rois = torch.cat((images, xy, xy + torch.rand(50, 2, generator=gen) * 40), 1)
    for ratio in (0, 2):
        for aligned in (True, False):
            expected = roi_align_torch(feature, rois, 7, 0.25, ratio, aligned)
            got = roi_align_module.roi_align(feature, rois, 7, 0.25, ratio, aligned)
            assert torch.allclose(got, expected, atol=1e-5)


def test_level_mapping_and_multi_level_pooling():
    sizes = [10, 55, 56, 111, 112, 224, 448, 1000]
    rois = torch.stack([t([0, 0, 0, s, s]) for s in sizes])
    assert map_rois_to_levels(rois, 4, 56.0).tolist() == [0, 0, 0, 0, 1, 2, 3, 3]
    assert map_rois_to_levels(rois, 4, 14.0).tolist() == [0, 1, 2, 2, 3, 3, 3, 3]
    # Each level holds its own index, so the pooled value says which level a RoI was read from.
    features = [torch.full((1, 2, 64 // s, 64 // s), float(level)) for level, s in enumerate((4, 8, 16, 32))]
    pooler = MultiLevelRoIAlign(2, (4, 8, 16, 32), 0, finest_scale=8.0)
    rois = t([[0, 0, 0, 4, 4], [0, 0, 0, 16, 16], [0, 0, 0, 32, 32], [0, 0, 0, 64, 64]])
    out = pooler(features, rois)
    assert out.shape == (4, 2, 2, 2)
    assert out[:, 0, 0, 0].tolist() == [0.0, 1.0, 2.0, 3.0]
    with pytest.raises(ValueError, match="feature levels"):
        pooler(features[:3], rois)


def test_as_feature_list_accepts_ordered_mapping_and_rejects_bad_levels():
    levels = [torch.zeros(1, 3, 8 // s, 8 // s) for s in (1, 2, 4)]
    assert as_feature_list({"p4": levels[0], "p8": levels[1], "p16": levels[2]}, 3)[1] is levels[1]
    with pytest.raises(ValueError, match="finest to coarsest"):
        as_feature_list(levels[::-1], 3)
    with pytest.raises(ValueError, match="expected 3"):
        as_feature_list(levels[:2], 3)


# Box coding ------------------------------------------------------------------------------------------------------


def test_box_coder_hand_case_and_round_trip():
    coder = BoxCoder(stds=(0.1, 0.1, 0.2, 0.2))
    reference = t([[0, 0, 10, 10]])
    target = t([[5, 5, 15, 25]])  # centre moves (5, 10); height doubles
    deltas = coder.encode(reference, target)
    assert torch.allclose(deltas, t([[5.0, 10.0, 0.0, math.log(2) / 0.2]]))
    assert torch.allclose(coder.decode(reference, deltas), target)
    gen = torch.Generator().manual_seed(0)
    xy = torch.rand(100, 2, generator=gen) * 100
    ref = torch.cat((xy, xy + 1 + torch.rand(100, 2, generator=gen) * 50), 1)
    xy = torch.rand(100, 2, generator=gen) * 100
    tgt = torch.cat((xy, xy + 1 + torch.rand(100, 2, generator=gen) * 50), 1)
    assert torch.allclose(coder.decode(ref, coder.encode(ref, tgt)), tgt, atol=1e-4)


def test_box_coder_clamps_growth_only_and_clips():
    coder = BoxCoder()
    centred = t([[-5, -5, 5, 5], [-5, -5, 5, 5]])  # centre 0: the decoded width is not lost to cancellation
    boxes = coder.decode(centred, t([[0, 0, 10, 0], [0, 0, -10, 0]]))
    assert (boxes[0, 2] - boxes[0, 0]).item() == pytest.approx(10 * 1000 / 16, rel=1e-5)  # exp(log(1000/16))
    assert (boxes[1, 2] - boxes[1, 0]).item() == pytest.approx(10 * math.exp(-10), rel=1e-5)  # no lower clamp
    reference = t([[0, 0, 10, 10], [0, 0, 10, 10]])
    clipped = coder.decode(reference, t([[1, 0, 0, 0], [0, 0, 0, 0]]), image_size=(8, 15))
    assert torch.allclose(clipped, t([[10, 0, 15, 8], [0, 0, 10, 8]]))


# Matching and sampling -------------------------------------------------------------------------------------------


def test_matcher_thresholds_and_low_quality():
    gt = t([[0, 0, 10, 10], [20, 0, 30, 10]])
    candidates = t([[0, 0, 10, 10], [0, 0, 10, 5], [50, 50, 60, 60], [20, 0, 30, 6]])
    iou = box_iou(gt, candidates)  # rows: gt; best IoUs 1.0, 0.5, 0, 0.6
    assert MaxIoUMatcher(0.7, 0.3, 0.3)(iou).tolist() == [0, IGNORE, NEGATIVE, 1]
    assert MaxIoUMatcher(0.7, 0.3, 0.3, match_low_quality=False)(iou).tolist() == [0, IGNORE, NEGATIVE, IGNORE]
    # min_pos_iou above gt 1's best IoU: no low-quality match.
    assert MaxIoUMatcher(0.7, 0.3, 0.65)(iou).tolist() == [0, IGNORE, NEGATIVE, IGNORE]
    assert MaxIoUMatcher(0.5, 0.5, 0.5)(iou).tolist() == [0, 0, NEGATIVE, 1]


def test_matcher_low_quality_override_and_ties():
    # Two identical ground truths whose best candidate is the same: the later one wins it, as mmdet's loop does.
    gt = t([[0, 0, 10, 10], [0, 0, 10, 10]])
    cand = t([[0, 0, 10, 5], [0, 5, 10, 10], [0, 0, 10, 1]])
    assert MaxIoUMatcher(0.7, 0.3, 0.3)(box_iou(gt, cand)).tolist() == [1, 1, NEGATIVE]
    assert MaxIoUMatcher(0.7, 0.3, 0.3, allow_all_best=False)(box_iou(gt, cand)).tolist() == [1, IGNORE, NEGATIVE]
    assert MaxIoUMatcher(0.7, 0.3, 0.3)(torch.zeros(0, 3)).tolist() == [NEGATIVE] * 3


def test_sampler_counts_membership_and_determinism():
    assigned = torch.full((120,), NEGATIVE)
    assigned[torch.arange(0, 100, 10)] = 2  # 10 positives
    assigned[[5, 6, 7]] = IGNORE
    sampler = RandomSampler(16, 0.25)
    pos, neg = sampler(assigned, torch.Generator().manual_seed(0))
    assert pos.numel() == 4 and neg.numel() == 12
    assert bool((assigned[pos] >= 0).all()) and bool((assigned[neg] == NEGATIVE).all())
    assert torch.equal(pos, pos.sort().values) and torch.equal(neg, neg.sort().values)
    again = sampler(assigned, torch.Generator().manual_seed(0))
    assert torch.equal(pos, again[0]) and torch.equal(neg, again[1])
    other = sampler(assigned, torch.Generator().manual_seed(1))
    assert not (torch.equal(pos, other[0]) and torch.equal(neg, other[1]))
    # Few positives: the budget goes to negatives; none at all: num negatives.
    few = assigned.clone()
    few[few >= 0] = NEGATIVE
    few[[0, 1]] = 0
    pos, neg = sampler(few, torch.Generator().manual_seed(0))
    assert pos.tolist() == [0, 1] and neg.numel() == 14
    pos, neg = sampler(torch.full((5,), NEGATIVE), torch.Generator().manual_seed(0))
    assert pos.numel() == 0 and neg.tolist() == [0, 1, 2, 3, 4]


def test_add_gt_to_proposals():
    boxes, is_gt = add_gt_to_proposals(t([[1, 1, 2, 2]]), t([[0, 0, 5, 5], [3, 3, 4, 4]]))
    assert torch.equal(boxes, t([[0, 0, 5, 5], [3, 3, 4, 4], [1, 1, 2, 2]]))
    assert is_gt.tolist() == [True, True, False]


# Anchors ---------------------------------------------------------------------------------------------------------


def test_anchor_shapes_and_layout():
    gen = AnchorGenerator((4, 8), (8.0,), (0.5, 1.0, 2.0))
    base = gen.base_anchors(4)
    widths, heights = base[:, 2] - base[:, 0], base[:, 3] - base[:, 1]
    assert torch.allclose(heights / widths, t([0.5, 1.0, 2.0]))
    assert torch.allclose(widths * heights, t([1024.0] * 3))  # (stride * scale)^2
    assert torch.allclose(base[1], t([-16, -16, 16, 16]))
    levels = gen.grid_anchors([(3, 5), (2, 3)])
    assert [a.shape[0] for a in levels] == [3 * 5 * 3, 2 * 3 * 3]
    # Location (row 1, column 2) at stride 4 is centred at (8, 4); ratio 1 is the middle anchor.
    assert torch.allclose(levels[0][(1 * 5 + 2) * 3 + 1], t([-8, -12, 24, 20]))
    assert torch.allclose(levels[1][(1 * 3 + 2) * 3 + 1], t([16 - 32, 8 - 32, 16 + 32, 8 + 32]))
    with pytest.raises(ValueError):
        gen.grid_anchors([(3, 5)])


def test_a_torchvision_that_does_not_fit_this_torch_leaves_the_plain_torch_ops(monkeypatch):
    # PyPI's torchvision beside another torch build fails at import with RuntimeError ("operator torchvision::nms
    # does not exist"), not ImportError: lptpipe must still import and use its own ops.
    import importlib
    import sys
    import types

    from lptpipe.model import nms as nms_module

    def broken(name):
        raise RuntimeError("operator torchvision::nms does not exist")

    fake = types.ModuleType("torchvision.ops")
    fake.__getattr__ = broken
    monkeypatch.setitem(sys.modules, "torchvision", types.ModuleType("torchvision"))
    monkeypatch.setitem(sys.modules, "torchvision.ops", fake)
    try:
        for module in (nms_module, roi_align_module):
            importlib.reload(module)
        assert not nms_module.has_torchvision_nms() and not roi_align_module.has_torchvision_roi_align()
        boxes = torch.tensor([[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 2.0, 2.1], [5.0, 5.0, 6.0, 6.0]])
        assert nms_module.nms(boxes, torch.tensor([0.9, 0.8, 0.7]), 0.5).tolist() == [0, 2]
    finally:
        monkeypatch.undo()
        for module in (nms_module, roi_align_module):
            importlib.reload(module)
