"""The flip test (lptpipe.model.flip_inference) on hand-made images and detections, and on a real synthetic scan.

Through the network and the model backend: tests/inference/test_inference_model_backend.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lptpipe.geometry.transforms import yaw_mirror_transform
from lptpipe.model.flip_inference import flip_range_image, merge_detections, merge_flipped, unflip_detection
from lptpipe.training.sample import triplet_sample


def detection(boxes, scores, labels, masks=None):
    boxes = torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4)
    n = boxes.shape[0]
    masks = torch.arange(n * 4 * 4, dtype=torch.float32).reshape(n, 4, 4) if masks is None else masks
    return {"boxes": boxes, "scores": torch.tensor(scores), "labels": torch.tensor(labels), "mask_logits": masks}


def test_flipped_image_reverses_columns_and_negates_x():
    image = np.arange(5 * 2 * 3, dtype=np.float32).reshape(5, 2, 3)
    image[0, 1, 2] = -1.0  # an empty pixel
    flipped = flip_range_image(image)
    np.testing.assert_array_equal(flipped[0], [[2, 1, 0], [-1, 4, 3]])
    np.testing.assert_array_equal(flipped[2], [[-14, -13, -12], [-17, -16, -15]])
    np.testing.assert_array_equal(flipped[[1, 3, 4]], image[[1, 3, 4]][:, :, ::-1])
    np.testing.assert_array_equal(flip_range_image(flipped), image)
    assert image[2, 0, 0] == 12  # the input is not changed


def test_the_flipped_image_is_the_image_of_the_mirrored_points(mini_reader):
    from lptpipe.geometry.projection import ProjectionParams
    from lptpipe.pipeline.params import load_stage_defaults

    params = ProjectionParams.from_mapping(load_stage_defaults()["project"])
    scene = mini_reader.scene(mini_reader.split_scene_names("mini_val")[0])
    image, _ = triplet_sample(scene, 2, params)
    mirrored_points, _ = triplet_sample(scene, 2, params, view=yaw_mirror_transform(0.0, True))
    np.testing.assert_allclose(flip_range_image(image), mirrored_points, atol=1e-5)


def test_detections_of_the_flipped_image_come_back_to_its_own_coordinates():
    masks = torch.tensor([[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]])
    own = unflip_detection(detection([[10, 2, 30, 6]], [0.9], [3], masks), width=100)
    np.testing.assert_array_equal(own["boxes"].numpy(), [[70, 2, 90, 6]])
    np.testing.assert_array_equal(own["mask_logits"].numpy(), [[[3, 2, 1], [6, 5, 4]]])
    assert own["scores"].tolist() == pytest.approx([0.9]) and own["labels"].tolist() == [3]
    twice = unflip_detection(own, width=100)
    assert torch.equal(twice["boxes"], torch.tensor([[10.0, 2, 30, 6]])) and torch.equal(twice["mask_logits"], masks)


def test_the_pool_keeps_one_of_each_thing_at_its_better_score():
    first = detection([[0, 0, 10, 10], [50, 0, 60, 10]], [0.6, 0.5], [1, 1])
    second = detection([[1, 0, 11, 10], [0, 0, 10, 10], [80, 0, 90, 10]], [0.8, 0.7, 0.4], [1, 2, 1])
    merged = merge_detections(first, second, nms_thresh=0.5, limit=100)
    # (1, 0, 11, 10) of class 1 at 0.8 suppresses (0, 0, 10, 10) of class 1 at 0.6 (IoU 9/11); class 2 is apart.
    assert merged["scores"].tolist() == pytest.approx([0.8, 0.7, 0.5, 0.4])
    assert merged["labels"].tolist() == [1, 2, 1, 1]
    np.testing.assert_array_equal(merged["boxes"][0].numpy(), [1, 0, 11, 10])
    assert torch.equal(merged["mask_logits"][0], second["mask_logits"][0])
    assert merge_detections(first, second, nms_thresh=0.5, limit=2)["scores"].tolist() == pytest.approx([0.8, 0.7])
    tie = merge_detections(first, detection([[0, 0, 10, 10]], [0.6], [1], torch.zeros(1, 4, 4)), 0.5, 100)
    assert torch.equal(tie["mask_logits"][0], first["mask_logits"][0])  # a tie keeps the image's own


def test_semantic_logits_are_averaged_in_the_images_coordinates():
    logits = torch.arange(2 * 3 * 2 * 4, dtype=torch.float32).reshape(2, 3, 2, 4)
    other = torch.ones_like(logits) * torch.tensor([0.0, 0.0, 0.0, 8.0])  # the flipped view sees column 3
    empty = detection(np.zeros((0, 4)), [], [])
    empty["labels"] = empty["labels"].long()
    merged, detections = merge_flipped(logits, [empty, empty], other, [empty, empty], 0.5, 100)
    expected = 0.5 * (logits + torch.ones_like(logits) * torch.tensor([8.0, 0.0, 0.0, 0.0]))
    assert torch.equal(merged, expected) and len(detections) == 2 and detections[0]["boxes"].shape == (0, 4)
    with pytest.raises(ValueError, match="flipped pass"):
        merge_flipped(logits, [empty, empty], other[:1], [empty], 0.5, 100)
