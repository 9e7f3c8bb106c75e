"""Prediction sources and checks, segment counting, and the table: the evaluator's parts without a dataset."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lptpipe.evaluation import (
    PanopticEvaluator,
    PredictionError,
    SubmissionFolder,
    check_prediction,
    render_table,
    segment_frame,
)
from lptpipe.taxonomy import load_taxonomy

G2C = load_taxonomy().general_to_challenge.astype(np.int64)


def test_submission_folder_reads_data_key(tmp_path) -> None:
    folder = tmp_path / "panoptic" / "mini_val"
    folder.mkdir(parents=True)
    labels = np.array([0, 4001, 11000], dtype=np.uint16)
    np.savez_compressed(folder / "tok_panoptic.npz", data=labels)
    source = SubmissionFolder(tmp_path, "mini_val")
    np.testing.assert_array_equal(source("tok"), labels)
    assert source.describe("tok").endswith("panoptic/mini_val/tok_panoptic.npz")


@pytest.mark.parametrize(("content", "message"), [
    (None, "missing; every keyframe"),
    ({"labels": np.zeros(3, np.uint16)}, "no array under key 'data' (keys: labels)"),
    (b"not a zip", "not a readable .npz"),
])
def test_submission_folder_errors_name_the_file(tmp_path, content, message) -> None:
    folder = tmp_path / "panoptic" / "val"
    folder.mkdir(parents=True)
    path = folder / "tok_panoptic.npz"
    if isinstance(content, dict):
        np.savez_compressed(path, **content)
    elif isinstance(content, bytes):
        path.write_bytes(content)
    with pytest.raises(PredictionError) as err:
        SubmissionFolder(tmp_path, "val")("tok")
    assert str(path) in str(err.value) and message in str(err.value)


@pytest.mark.parametrize(("labels", "message"), [
    ([1, 2, 3], "must be a numpy array"),
    (np.zeros((3, 1), np.uint16), "must be 1-D"),
    (np.zeros(3, np.float32), "must be uint16"),
    (np.zeros(3, np.uint8), "must be uint16"),
    (np.zeros(3, np.uint64), "must be uint16"),
    (np.zeros(4, np.uint16), "4 labels for a keyframe of 3 points"),
    (np.array([0, -5, 1], np.int32), "negative label -5"),
    (np.array([0, 17000, 1], np.int32), "label 17000 has class 17"),
])
def test_check_prediction_rejects(labels, message) -> None:
    with pytest.raises(PredictionError, match="where: ") as err:
        check_prediction(labels, 3, "where")
    assert message in str(err.value)


@pytest.mark.parametrize("dtype", [np.uint16, np.int16, np.int32, np.int64, np.uint32])
def test_check_prediction_accepts_what_the_devkit_reads(dtype) -> None:
    labels = np.array([0, 16999, 4001], dtype=dtype)
    assert check_prediction(labels, 3, "x") is labels


def test_segment_frame_counts_segments_and_pairs() -> None:
    # gt: car 17001 (4 pts), noise 0 (2 pts, ignored), road 24000 (3 pts); pred: car 4001 on 3 of the car
    # points and 1 road point, void on the rest, and a prediction on an ignored point.
    gt = np.array([17001, 17001, 17001, 17001, 0, 0, 24000, 24000, 24000], dtype=np.uint16)
    pred = np.array([4001, 4001, 4001, 0, 4001, 7003, 4001, 11000, 11000], dtype=np.uint16)
    f = segment_frame(pred, gt, G2C)
    assert f.gt_label.tolist() == [17001, 24000] and f.gt_class.tolist() == [4, 11] and f.gt_area.tolist() == [4, 3]
    assert f.pred_label.tolist() == [0, 4001, 11000] and f.pred_area.tolist() == [1, 4, 2]
    pairs = {(int(f.gt_label[g]), int(f.pred_label[p])): int(n)
             for g, p, n in zip(f.pair_gt, f.pair_pred, f.pair_inter, strict=True)}
    assert pairs == {(17001, 0): 1, (17001, 4001): 3, (24000, 4001): 1, (24000, 11000): 2}
    assert f.confusion[4, 4] == 3 and f.confusion[0, 4] == 1 and f.confusion[4, 11] == 1 and f.confusion.sum() == 7
    m = f.matches(np.float64)
    assert [int(f.gt_label[f.pair_gt[i]]) for i in m.pair] == [17001, 24000]
    assert m.iou.tolist() == pytest.approx([3 / 5, 2 / 3])


def test_segment_frame_all_ignored() -> None:
    f = segment_frame(np.full(5, 4001, np.uint16), np.zeros(5, np.uint16), G2C)
    assert f.gt_label.shape == (0,) and f.pred_label.shape == (0,) and f.confusion.sum() == 0


def test_table_lists_every_class_and_marks_nan() -> None:
    ev = PanopticEvaluator("tracking", 15)
    gt = np.array([24000] * 20, dtype=np.uint16)
    ev.add("s", segment_frame(np.array([11000] * 20, dtype=np.uint16), gt, G2C))
    result = ev.result()
    assert math.isnan(result["tracking"]["all"]["TQ"])
    text = render_table(result, title="t")
    for name in load_taxonomy().challenge_names[1:]:
        assert name in text
    assert "TQ n/a" in text and "PAT n/a" in text and "driveable_surface" in text
    assert "PQ 6.25" in text  # one class of 16 is perfect
