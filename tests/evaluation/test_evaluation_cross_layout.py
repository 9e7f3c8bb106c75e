"""The same labels in the nuScenes and the SemanticKITTI label spaces: where the two benchmarks define a score the
same way, our two evaluators give the same number.

Both associate ground-truth tubes per sequence over frames where a tube has more than min_points points, and both
score a class by its IoU over all frames. They differ elsewhere (nuScenes keys a predicted tube by its class and
drops predicted segments of min_points or fewer; SemanticKITTI pools predicted ids over classes and counts them
whole; the classes averaged differ), so the frames here keep every segment above min_points and every predicted id
on one class: S_assoc and the IoU of each shared class must then agree."""

from __future__ import annotations

import numpy as np

from lptpipe.data.synth import classes as C
from lptpipe.evaluation.frame import segment_frame
from lptpipe.evaluation.lstq import LSTQ
from lptpipe.evaluation.panoptic4d import Panoptic4D
from lptpipe.evaluation.semantic import SemanticIoU
from lptpipe.taxonomy import load_taxonomy

MIN_POINTS = 50
# (nuScenes general class, SemanticKITTI learning class) of the classes the frames hold.
CAR, PERSON, ROAD, SIDEWALK = (C.CAR, 1), (C.ADULT, 6), (C.DRIVEABLE, 9), (C.SIDEWALK, 11)


def _frames() -> list[list[tuple[tuple[int, int], int, tuple[int, int], int, int]]]:
    """Per frame, runs of points: (gt class, gt instance, predicted class, predicted instance, points)."""
    frames = []
    for t in range(6):
        runs = [
            (CAR, 1, CAR, 7 if t < 3 else 8, 120),  # one car tracked as two tubes: split in time
            (CAR, 2, CAR, 9, 80 if t != 4 else 40),  # too small in frame 4: that frame does not count for it
            (PERSON, 3, PERSON, 10, 70),
            (PERSON, 3, SIDEWALK, 0, 6),  # part of the person labelled sidewalk
            (ROAD, 0, ROAD, 0, 300),
            (SIDEWALK, 0, SIDEWALK, 0, 150),
            (SIDEWALK, 0, ROAD, 0, 20),
        ]
        if t == 4:  # the prediction of the small car stays above min_points, with road points
            runs.append((ROAD, 0, CAR, 9, 20))
        if t >= 4:
            runs.append((PERSON, 4, PERSON, 10, 60))  # a second person whom the prediction merges with the first
        frames.append(runs)
    return frames


def _expand(runs, pick: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per point: gt class, gt instance, predicted class, predicted instance, in one label space (0: nuScenes
    general classes, 1: SemanticKITTI learning classes)."""
    count = [r[4] for r in runs]
    gt_class = np.repeat([r[0][pick] for r in runs], count)
    gt_instance = np.repeat([r[1] for r in runs], count)
    pred_class = np.repeat([r[2][pick] for r in runs], count)
    pred_instance = np.repeat([r[3] for r in runs], count)
    order = np.random.default_rng(len(gt_class)).permutation(len(gt_class))  # the point order must not matter
    return gt_class[order], gt_instance[order], pred_class[order], pred_instance[order]


def test_s_assoc_and_the_shared_classes_iou_agree_between_the_nuscenes_and_kitti_evaluators() -> None:
    taxonomy = load_taxonomy()
    general_to_challenge = taxonomy.general_to_challenge
    lstq, semantic, kitti = LSTQ(MIN_POINTS), SemanticIoU(), Panoptic4D(min_points=MIN_POINTS)
    for runs in _frames():
        gt_class, gt_instance, pred_general, pred_instance = _expand(runs, 0)
        gt_label = gt_class * 1000 + gt_instance
        pred_label = general_to_challenge[pred_general].astype(np.int64) * 1000 + pred_instance
        frame = segment_frame(pred_label, gt_label, general_to_challenge)
        lstq.add("scene-0008", frame)
        semantic.add(frame)
        kitti.add_frame("08", *_expand(runs, 1))
    ours = kitti.compute()
    nuscenes = lstq.compute(semantic.compute().miou)
    assert 0.3 < ours.s_assoc < 0.9  # the split and the merge cost something
    assert abs(ours.s_assoc - nuscenes.s_assoc) < 1e-12
    assert ours.tubes_kept == 4 and ours.tubes_dropped == 0
    nuscenes_iou = semantic.compute().iou
    for general, learning in (CAR, PERSON, ROAD, SIDEWALK):
        assert abs(ours.iou[learning - 1] - nuscenes_iou[general_to_challenge[general]]) < 1e-12
