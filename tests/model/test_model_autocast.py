"""Under bf16 autocast (AMP on CUDA, the protocol's amp = "bf16") boxes stay float32: bf16 holds a coordinate of
about 1000 only to within 4 pixels, coarser than a pedestrian at the lite input size. The CPU's bf16 autocast
takes the same code paths as CUDA's, so these run here."""

from __future__ import annotations

import pytest
import torch

from lptpipe.geometry.projection import ProjectionParams
from lptpipe.inference.model_backend import DEFAULT_CHECKPOINT
from lptpipe.model import roi_align as roi_align_module
from lptpipe.model.checkpoint import load_checkpoint
from lptpipe.model.roi_align import MultiLevelRoIAlign, roi_align, roi_align_torch
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.training.data import TripletDataset, collate, split_samples


def test_roi_align_of_bf16_features_samples_at_the_float32_box():
    torch.manual_seed(0)
    features = torch.randn(1, 3, 8, 1024).to(torch.bfloat16)
    # A box at x about 1000, 1.25 px from a bf16 step (bf16 has steps of 4 there): rounding it moves the samples.
    rois = torch.tensor([[0.0, 1001.25, 2.0, 1004.5, 6.0]])
    expected = roi_align_torch(features.float(), rois, 2, 1.0, 2, True)
    for align in (roi_align_torch, roi_align):
        found = align(features, rois, 2, 1.0, 2, True)
        assert found.dtype == torch.bfloat16
        torch.testing.assert_close(found.float(), expected, atol=0.02, rtol=0.01)
    rounded = roi_align_torch(features.float(), rois.to(torch.bfloat16).float(), 2, 1.0, 2, True)
    assert (rounded - expected).abs().max() > 0.1  # what sampling at the bf16 box gives instead
    pooled = MultiLevelRoIAlign(2, (4, 8), sampling_ratio=2)([features, features[..., ::2, ::2]], rois * 4)
    assert pooled.dtype == torch.bfloat16 and pooled.shape == (1, 3, 2, 2)


def test_a_plain_torch_roi_align_is_used_where_torchvision_is_missing(monkeypatch):
    monkeypatch.setattr(roi_align_module, "_torchvision_roi_align", None)
    features = torch.randn(1, 2, 8, 1024).to(torch.bfloat16)
    rois = torch.tensor([[0.0, 1001.25, 2.0, 1004.5, 6.0]])
    torch.testing.assert_close(roi_align(features, rois, 2, 1.0, 2, True),
                               roi_align_torch(features, rois, 2, 1.0, 2, True))


@pytest.fixture(scope="module")
def batch(mini_reader):
    model = load_checkpoint(DEFAULT_CHECKPOINT)
    projection = ProjectionParams.from_mapping(load_stage_defaults()["project"])
    # A triplet of the last mini_train scene, where the first keyframes of a scene hold all its showcase objects.
    dataset = TripletDataset(mini_reader, split_samples(mini_reader, "mini_train")[2:3], projection, 3,
                             model.input_size, normalisation=model.normalisation)
    return model, collate([dataset[0]])


def test_a_training_step_under_bf16_autocast_gives_the_losses_of_fp32(batch):
    model, (images, targets) = batch
    model.train()
    torch.manual_seed(0)
    full = model(images, targets)
    torch.manual_seed(0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = model(images, targets)
        sum(mixed.values()).backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    model.zero_grad(set_to_none=True)
    # The RPN sees the same anchors and targets in both: its losses agree to bf16's precision. (With anchors in
    # bf16 its objectness loss was 26 % higher.) The cascade's sampled RoIs may differ, so looser there.
    mixed = {name: float(value.detach()) for name, value in mixed.items()}
    full = {name: float(value.detach()) for name, value in full.items()}
    for name in ("loss_rpn_cls", "loss_rpn_box", "loss_semantic"):
        assert mixed[name] == pytest.approx(full[name], rel=0.02), name
    for name in full:
        assert mixed[name] == pytest.approx(full[name], rel=0.3, abs=0.02), name


def test_detections_under_bf16_autocast_are_float32_and_agree_with_fp32(batch):
    model, (images, _) = batch
    model.eval()
    with torch.no_grad():
        full = model(images[:1])[0]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mixed = model(images[:1])[0]
    assert mixed.instance_score.dtype == torch.float32
    assert float((mixed.semantic == full.semantic).float().mean()) > 0.97

