"""The batched panoptic fusion, its kernels and the other fast paths of the detection path against the
one-at-a-time definitions they replace: the same outputs, bit for bit, on random inputs and on the edge cases
(ties, empty boxes, boxes off the image, NaN logits, the range gate, confine_to_box); the CPU RoIAlign kernel,
whose sums run in another order, within float32 rounding of RoIAlign computed in float64."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from reference_fusion import reference_fusion

from lptpipe.model.fusion import PanopticFusion, box_pixel_range, channel_argmax, paste_mask_logits
from lptpipe.model.mask_paste import box_pixel_ranges, paste_all_mask_logits
from lptpipe.model.mask_redraw import redraw_all_mask_logits, redraw_mask_logits
from lptpipe.model.nms import _greedy_keep, _greedy_keep_boxes, _overlap_matrix
from lptpipe.model.proximity_conv import nearest_window_positions
from lptpipe.model.roi_align import MultiLevelRoIAlign, map_rois_to_levels, roi_align_cpu, roi_align_torch
from lptpipe.model.topk import stable_top_k


def random_detections(gen: torch.Generator, count: int, height: int, width: int, mask_size: int = 14):
    xy = torch.rand(count, 2, generator=gen) * torch.tensor([width + 8.0, height + 8.0]) - 4
    boxes = torch.cat((xy, xy + torch.rand(count, 2, generator=gen) * torch.tensor([width / 4, height / 2])), 1)
    if count > 2:
        boxes[1, 2] = boxes[1, 0] + 0.2  # no pixel centre inside
        boxes[2] = torch.tensor([-30.0, -30.0, -10.0, -10.0])  # off the image
    scores = (torch.rand(count, generator=gen) * 4).round() / 4  # many ties
    labels = torch.randint(0, 10, (count,), generator=gen)
    masks = torch.randn(count, mask_size, mask_size, generator=gen) * 4
    return boxes, scores, labels, masks


def range_image(gen: torch.Generator, height: int, width: int) -> torch.Tensor:
    ranges = (torch.rand(height, width, generator=gen) * 40).round()  # equal ranges: ties in the quantiles
    ranges[torch.rand(height, width, generator=gen) < 0.2] = float("nan")
    return ranges


def assert_same_result(got, want) -> None:
    for name in ("semantic", "instance", "instance_ids", "instance_classes", "instance_scores",
                 "instance_detections", "overlap_dropped"):
        assert torch.equal(getattr(got, name), getattr(want, name)), name


@pytest.mark.parametrize("seed", range(8))
def test_the_batched_fusion_equals_the_one_detection_at_a_time_fusion(seed):
    gen = torch.Generator().manual_seed(seed)
    height, width = 24, 96
    semantic = torch.randn(16, height, width, generator=gen) * 3
    if seed == 3:
        semantic[:, :4] = -5.0  # every stuff logit negative: instances win pixels outside their boxes
    boxes, scores, labels, masks = random_detections(gen, 30, height, width)
    ranges = range_image(gen, height, width)
    for options in (
        {},
        {"confine_to_box": True},
        {"overlap_thresh": 0.5, "score_thresh": 0.5},
        {"range_gate": 0.5},
        {"range_gate": 2.0, "range_gate_fill_width": 0.0, "confine_to_box": True},
    ):
        fuse = PanopticFusion(min_stuff_area=4096, **options)
        gate = ranges if fuse.range_gate > 0 else None
        assert_same_result(fuse(semantic, boxes, scores, labels, masks, gate),
                           reference_fusion(fuse, semantic, boxes, scores, labels, masks, gate))


def test_the_batched_fusion_without_detections():
    semantic = torch.randn(16, 8, 16, generator=torch.Generator().manual_seed(0))
    fuse = PanopticFusion(reference_size=None, min_stuff_area=1)
    empty = (torch.zeros(0, 4), torch.zeros(0), torch.zeros(0, dtype=torch.int64), torch.zeros(0, 28, 28))
    assert_same_result(fuse(semantic, *empty), reference_fusion(fuse, semantic, *empty))


def test_every_mask_pasted_at_once_equals_each_pasted_alone():
    gen = torch.Generator().manual_seed(1)
    height, width = 64, 1024
    boxes, _, _, masks = random_detections(gen, 80, height, width)
    boxes[3] = torch.tensor([0.0, 0.0, 1024.0, 64.0])  # the whole image: a chunk of its own
    pasted = paste_all_mask_logits(masks, boxes, (height, width))
    pixel = pasted.pixel_index(width)
    for d in range(boxes.shape[0]):
        pixel_range = box_pixel_range(boxes[d], (height, width))
        assert tuple(box_pixel_ranges(boxes[d : d + 1], (height, width))[0]) == pixel_range
        values = pasted.logits[pasted.offsets[d] : pasted.offsets[d + 1]]
        assert torch.equal(values, paste_mask_logits(masks[d], boxes[d], pixel_range).reshape(-1))
        rows, cols = np.meshgrid(np.arange(*pixel_range[:2]), np.arange(*pixel_range[2:]), indexing="ij")
        assert np.array_equal(pixel[pasted.offsets[d] : pasted.offsets[d + 1]], (rows * width + cols).ravel())


def test_every_mask_redrawn_at_once_equals_each_redrawn_alone():
    gen = torch.Generator().manual_seed(2)
    height, width = 32, 128
    boxes, _, _, masks = random_detections(gen, 40, height, width)
    ranges = range_image(gen, height, width)
    ranges[:8, :32] = float("nan")  # boxes without a point there are left as drawn
    pasted = paste_all_mask_logits(masks, boxes, (height, width))
    mask = torch.sigmoid(pasted.logits) > 0.5
    widths = (boxes[:, 2] - boxes[:, 0]).numpy()
    for min_depth, fill_width in ((0.5, 1.5), (3.0, 0.0), (0.0, 100.0)):
        redrawn = redraw_all_mask_logits(pasted.logits.numpy(), mask.numpy(), pasted.pixel_index(width),
                                         pasted.offsets, widths, ranges.numpy(), min_depth, fill_width)
        for d in range(boxes.shape[0]):
            row0, row1, col0, col1 = box_pixel_range(boxes[d], (height, width))
            span = slice(pasted.offsets[d], pasted.offsets[d + 1])
            shape = (max(row1 - row0, 0), max(col1 - col0, 0))
            want = redraw_mask_logits(pasted.logits[span].reshape(shape), mask[span].reshape(shape),
                                      ranges[row0:row1, col0:col1], float(boxes[d, 2] - boxes[d, 0]), width,
                                      min_depth, fill_width)
            assert torch.equal(torch.from_numpy(redrawn[span]), want.reshape(-1)), d


def test_channel_argmax_is_torch_argmax_with_its_first_maximum_and_nan():
    gen = torch.Generator().manual_seed(3)
    logits = (torch.randn(6, 9, 13, generator=gen) * 2).round()  # ties: the first channel wins
    logits[2, 0, 0] = float("nan")
    logits[4, 0, 0] = float("nan")
    logits[:, 1, 1] = float("nan")
    best, winner = channel_argmax(logits)
    assert np.array_equal(winner, torch.argmax(logits, dim=0).numpy())
    assert np.array_equal(best, torch.max(logits, dim=0).values.numpy(), equal_nan=True)


def test_the_numba_nms_keeps_what_the_overlap_matrix_keeps():
    gen = torch.Generator().manual_seed(4)
    for trial in range(60):
        count = int(torch.randint(1, 300, (1,), generator=gen))
        xy = torch.rand(count, 2, generator=gen) * 100
        wh = torch.rand(count, 2, generator=gen) * 30
        if trial % 3 == 0:  # integer boxes: IoUs exactly on the threshold
            xy, wh = xy.round(), wh.round()
        boxes = torch.cat((xy, xy + wh), 1)
        boxes = boxes.double() if trial % 2 else boxes
        for threshold in (0.3, 0.5, 0.7):
            want = _greedy_keep(_overlap_matrix(boxes, threshold))
            assert np.array_equal(_greedy_keep_boxes(boxes.numpy(), threshold), want), (trial, threshold)


def test_stable_top_k_is_the_head_of_a_stable_sort():
    gen = torch.Generator().manual_seed(5)
    for trial in range(60):
        rows, count = int(torch.randint(1, 3, (1,), generator=gen)), int(torch.randint(1, 2000, (1,), generator=gen))
        k = int(torch.randint(1, 900, (1,), generator=gen))
        scores = torch.randn(rows, count, generator=gen)
        if trial % 2:
            scores = (scores * 3).round()  # ties across the k-th place
        if trial % 7 == 0:
            scores[:] = 0.5
        if trial % 11 == 0:
            scores[0, 0] = float("nan")
        want = torch.sort(scores, dim=1, descending=True, stable=True).indices[:, :k]
        assert torch.equal(stable_top_k(scores, k), want), trial


def test_the_numba_window_ranking_is_the_stable_sort_of_the_window():
    gen = torch.Generator().manual_seed(6)

    def by_sort(metric_range, window, k):
        half, centre = window // 2, (window * window) // 2
        scores = F.unfold(F.pad(metric_range, (half, half, half, half)), window)
        scores = (scores - scores[:, centre : centre + 1]).abs()
        scores[:, centre] = -1.0
        return torch.sort(scores, dim=1, stable=True).indices[:, :k]

    for trial in range(12):
        metric_range = torch.rand(2, 1, 1 + trial, 3 + 3 * trial, generator=gen) * 50
        metric_range = metric_range.round() if trial % 2 else metric_range  # equal ranges: window order
        metric_range = metric_range.double() if trial % 5 == 0 else metric_range
        for window, k in ((5, 9), (3, 9), (7, 9), (5, 25), (5, 1)):
            assert torch.equal(nearest_window_positions(metric_range, window, k), by_sort(metric_range, window, k))


def test_the_cpu_roi_align_kernel_is_roi_align_in_float64_within_float32_rounding():
    gen = torch.Generator().manual_seed(7)
    for trial in range(6):
        features = torch.randn(2, 8, 9 + trial, 20 + 3 * trial, generator=gen)
        count = 40
        xy = torch.rand(count, 2, generator=gen) * torch.tensor([features.shape[3] * 4.0, features.shape[2] * 4.0]) - 8
        wh = torch.rand(count, 2, generator=gen) * 40
        wh[:3] = 0  # empty RoIs keep their zeros
        rois = torch.cat((torch.randint(0, 2, (count, 1), generator=gen).float(), xy, xy + wh), 1)
        for sampling_ratio, aligned, size in ((0, True, 7), (1, True, (3, 5)), (2, False, 7), (0, False, 4)):
            want = roi_align_torch(features.double(), rois.double(), size, 0.25, sampling_ratio, aligned)
            got = roi_align_cpu([features], rois, torch.zeros(count, dtype=torch.int64), size, [0.25],
                                sampling_ratio, aligned)
            assert got.dtype == torch.float32 and got.shape == want.shape
            assert float((got.double() - want).abs().max()) < 1e-5, (trial, sampling_ratio, aligned)


def test_multi_level_roi_align_pools_every_level_in_one_call_as_the_per_level_path_does():
    gen = torch.Generator().manual_seed(8)
    levels = [torch.randn(2, 16, 64 // s, 512 // s, generator=gen) for s in (4, 8, 16, 32)]
    xy = torch.rand(120, 2, generator=gen) * torch.tensor([500.0, 60.0])
    wh = torch.rand(120, 2, generator=gen) * torch.tensor([600.0, 64.0])
    rois = torch.cat((torch.randint(0, 2, (120, 1), generator=gen).float(), xy, xy + wh), 1)
    pooler = MultiLevelRoIAlign(7, (4, 8, 16, 32), sampling_ratio=1, finest_scale=14.0)
    assert set(map_rois_to_levels(rois, 4, 14.0).tolist()) == {0, 1, 2, 3}
    with torch.inference_mode():
        fast = pooler(levels, rois)
    differentiable = pooler([level.double().requires_grad_() for level in levels], rois.double())  # the torch path
    assert float((fast.double() - differentiable.detach()).abs().max()) < 1e-5
    assert differentiable.requires_grad  # training keeps the differentiable path
