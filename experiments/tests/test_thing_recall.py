"""ThingRecall's account (experiments/thing_recall_counts.py) of where ground-truth things are lost, on a
hand-made image and the real fusion."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

# The experiment scripts are not a package: their folder goes on sys.path, as when one of them is run. (No
# conftest.py here: a second one would shadow tests/conftest.py, which the product tests import by name.)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import pytest
import torch
from thing_recall_counts import ThingRecall

from lptpipe.model.fusion import PanopticFusion

H, W = 8, 16
CAR, MOTORCYCLE, PEDESTRIAN, CONE, BARRIER, DRIVEABLE = 4, 6, 7, 8, 1, 11


def scene() -> tuple[np.ndarray, np.ndarray]:
    semantic = np.full((H, W), DRIVEABLE, dtype=np.int64)
    instance = np.zeros((H, W), dtype=np.int64)
    for k, (cls, rows, cols) in enumerate(
        [
            (CAR, slice(0, 4), slice(0, 4)),
            (PEDESTRIAN, slice(0, 4), slice(4, 6)),
            (CONE, slice(4, 8), slice(8, 11)),
            (MOTORCYCLE, slice(4, 8), slice(12, 14)),
            (BARRIER, slice(6, 7), slice(0, 2)),  # 2 px: under min_pixels
        ],
        start=1,
    ):
        semantic[rows, cols] = cls
        instance[rows, cols] = k
    # Rows 1 and 3 of the car hold no point (unlabelled): a segment over its whole box has IoU 8 / 16 with it on
    # all pixels, 1 on the labelled ones, which are the only ones a point reads.
    semantic[1:4:2, 0:4], instance[1:4:2, 0:4] = 0, 0
    return semantic, instance


def detections() -> dict[str, torch.Tensor]:
    # (box, challenge class, score, mask logit): the car; a false truck beside it; the pedestrian, which the
    # truck covers (dropped by the overlap filter); the motorcycle with an empty mask (kept, wins nothing); a
    # barrier on the cone's box (the cone is located, as a barrier, but not boxed).
    rows = [
        ([0, 0, 4, 4], CAR, 0.9, 2.0),
        ([4, 0, 8, 4], 10, 0.8, 2.0),
        ([4, 0, 6, 4], PEDESTRIAN, 0.6, 2.0),
        ([12, 4, 14, 8], MOTORCYCLE, 0.3, -3.0),
        ([8, 4, 11, 8], BARRIER, 0.2, 2.0),
    ]
    return {
        "boxes": torch.tensor([r[0] for r in rows], dtype=torch.float32),
        "labels": torch.tensor([r[1] - 1 for r in rows]),
        "scores": torch.tensor([r[2] for r in rows]),
        "mask_logits": torch.stack([torch.full((14, 14), r[3]) for r in rows]),
    }


def test_each_instance_is_counted_where_it_was_lost():
    semantic, instance = scene()
    logits = torch.zeros(16, H, W)
    logits[DRIVEABLE - 1] = 1.0
    det = detections()
    fused = PanopticFusion(min_stuff_area=1, reference_size=None)(
        logits, det["boxes"], det["scores"], det["labels"], det["mask_logits"]
    )
    assert fused.overlap_dropped.tolist() == [False, False, True, False, False]
    recall = ThingRecall(min_pixels=8)
    # Proposals: the car's box, a box over half the pedestrian (IoU 4 / 10), three of the cone's four rows
    # (IoU 9 / 12).
    proposals = torch.tensor([[0, 0, 4, 4], [4, 0, 7, 2], [8, 4, 11, 7]], dtype=torch.float32)
    recall.add(semantic, instance, proposals, det, fused)
    result = recall.compute()
    assert sorted(result) == [CAR, MOTORCYCLE, PEDESTRIAN, CONE]  # the 2-px barrier is not counted
    columns = ("instances", "proposed", "located", "boxed", "confident", "dropped", "unplaced", "found")
    row = {cls: [result[cls][c] for c in columns] for cls in result}
    assert row[CAR] == [1, 1, 1, 1, 1, 0, 0, 1]  # found: IoU over labelled pixels
    assert row[PEDESTRIAN] == [1, 0, 1, 1, 1, 1, 0, 0]
    assert row[MOTORCYCLE] == [1, 0, 1, 1, 0, 0, 1, 0]
    assert row[CONE] == [1, 1, 1, 0, 0, 0, 0, 0]
    assert result[CONE]["mistaken_for"] == {BARRIER: 1}
    assert all(result[cls]["mistaken_for"] == {} for cls in (CAR, PEDESTRIAN, MOTORCYCLE))
    json.dumps(result)  # experiments/thing_recall.py --json writes it: plain numbers only
    assert result[CAR]["mask_iou"] == 1.0 and result[PEDESTRIAN]["mask_iou"] == 1.0
    assert result[MOTORCYCLE]["mask_iou"] == 0.0 and math.isnan(result[CONE]["mask_iou"])
    # A second image adds to the counts.
    recall.add(semantic, instance, proposals[:0], det, fused)  # no proposal at all
    assert recall.compute()[PEDESTRIAN]["dropped"] == 2
    assert recall.compute()[CAR]["proposed"] == 1


def test_mask_iou_is_of_the_range_gated_mask_where_the_fusion_gates():
    # A pedestrian 3 rows x 2 columns at 10 m, the wall 30 m behind it in its box's last row, on a 1024-column
    # image: the box is 2 x 10 x 2 pi / 1024 = 0.12 m wide, narrower than the 1.5 m fill width. The network
    # draws nothing (logit -3): its own mask has IoU 0; the gate fills the 3 rows within 0.5 m of the box's
    # lower quartile range (10 m) and leaves the wall out: IoU 1.
    height, width = 4, 1024
    semantic = np.full((height, width), DRIVEABLE, dtype=np.int64)
    instance = np.zeros((height, width), dtype=np.int64)
    semantic[0:3, 100:102], instance[0:3, 100:102] = PEDESTRIAN, 1
    ranges = torch.full((height, width), 30.0)
    ranges[0:3, 100:102] = 10.0
    det = {
        "boxes": torch.tensor([[100.0, 0.0, 102.0, 4.0]]),
        "labels": torch.tensor([PEDESTRIAN - 1]),
        "scores": torch.tensor([0.9]),
        "mask_logits": torch.full((1, 14, 14), -3.0),
    }
    logits = torch.zeros(16, height, width)
    logits[DRIVEABLE - 1] = 1.0
    ious = []
    for gate in (0.0, 0.5):
        fused = PanopticFusion(min_stuff_area=1, reference_size=None, range_gate=gate)(
            logits, det["boxes"], det["scores"], det["labels"], det["mask_logits"], ranges if gate else None
        )
        recall = ThingRecall(min_pixels=6, range_gate=gate)
        recall.add(semantic, instance, det["boxes"], det, fused, ranges if gate else None)
        result = recall.compute()[PEDESTRIAN]
        ious.append(result["mask_iou"])
        assert result["found"] == (1 if gate else 0)  # the fusion placed the gated mask, nothing without it
    assert ious == [0.0, 1.0]
    with pytest.raises(ValueError, match="ranges"):
        ThingRecall(range_gate=0.5).add(semantic, instance, det["boxes"], det, fused)
