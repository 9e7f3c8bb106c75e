"""Hybrid Task Cascade: hand-derived inference with fixed heads, mask targets, training losses and gradients,
zero-instance batches, determinism, parameter counts and a small overfit run together with the RPN."""

from __future__ import annotations

import math

import pytest
import torch

from lptpipe.model.box_head import Shared2FCBoxHead
from lptpipe.model.htc import HybridTaskCascade, build_htc, mask_targets
from lptpipe.model.mask_head import HTCMaskHead
from lptpipe.model.rpn import build_rpn
from lptpipe.model.semantic_feedback import SemanticFeedback

H, W = 64, 128
C, SEM = 16, 32


def lite_htc(seed: int = 0, **kwargs) -> HybridTaskCascade:
    torch.manual_seed(seed)
    options = dict(
        semantic_channels=SEM, fc_channels=32, mask_channels=16, rois_per_image=64, finest_scale=16.0,
        generator=torch.Generator().manual_seed(seed),
    )
    options.update(kwargs)
    return build_htc(C, **options)


def inputs(batch: int = 2, seed: int = 0) -> tuple[list[torch.Tensor], torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    features = [torch.randn(batch, C, H // s, W // s, generator=gen) for s in (4, 8, 16, 32)]
    return features, torch.randn(batch, SEM, H // 4, W // 4, generator=gen)


def target(boxes: list[list[float]], labels: list[int]) -> dict[str, torch.Tensor]:
    masks = torch.zeros(len(boxes), H, W, dtype=torch.bool)
    for i, (x1, y1, x2, y2) in enumerate(boxes):
        masks[i, int(y1) : int(y2), int(x1) : int((x1 + x2) / 2) + 2] = True  # the left part of the box
    return {
        "boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4),
        "labels": torch.tensor(labels, dtype=torch.int64),
        "masks": masks,
    }


def jittered_proposals(targets, count: int = 40, seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for t in targets:
        xy = torch.rand(count, 2, generator=gen) * torch.tensor([W - 20.0, H - 20.0])
        random_boxes = torch.cat((xy, xy + 8 + torch.rand(count, 2, generator=gen) * 30), 1)
        near = t["boxes"].repeat(4, 1) + torch.randn(4 * t["boxes"].shape[0], 4, generator=gen) * 2
        out.append(torch.cat((near, random_boxes)).clamp(min=0))
    return out


TARGETS = [target([[10, 8, 40, 40], [60, 20, 100, 50]], [1, 3]), target([[5, 5, 25, 30]], [0])]


def test_mask_targets_crop_and_resize():
    masks = torch.zeros(2, 56, 56, dtype=torch.uint8)
    masks[1, 4:32, 4:18] = 1  # the left half of the box [4, 4, 32, 32]
    # A 28 px box: 1 px bins, one sample per bin exactly on a pixel centre, so the target is the mask's crop.
    out = mask_targets(masks, torch.tensor([1, 0]), torch.tensor([[4.0, 4, 32, 32], [4, 4, 32, 32]]))
    assert out.shape == (2, 28, 28) and out.dtype == torch.float32
    assert torch.equal(out[0], masks[1, 4:32, 4:32].float())
    assert torch.equal(out[1], torch.zeros(28, 28))  # the other ground truth's (empty) mask
    # A 56 px box: adaptive sampling takes 2 x 2 samples per bin, on the 4 pixels of a 2 x 2 block; the bin is the
    # block's mean, binarised at >= 0.5.
    blocks = torch.zeros(1, 56, 56)
    blocks[0, 0, 0] = 1  # block (0, 0): 1 of 4 -> 0
    blocks[0, 0, 2:4] = 1  # block (0, 1): 2 of 4 -> 1
    blocks[0, 0:2, 4] = 1
    blocks[0, 0, 5] = 1  # block (0, 2): 3 of 4 -> 1
    out = mask_targets(blocks, torch.tensor([0]), torch.tensor([[0.0, 0, 56, 56]]))
    expected = torch.zeros(28, 28)
    expected[0, 1:3] = 1
    assert torch.equal(out[0], expected)


def test_mask_head_information_flow_contract():
    first = HTCMaskHead(8, 8, num_classes=3)
    second = HTCMaskHead(8, 8, num_classes=3, with_conv_res=True)
    x = torch.randn(5, 8, 14, 14)
    logits, feature = first(x)
    assert logits.shape == (5, 3, 28, 28) and feature.shape == (5, 8, 14, 14)
    assert first(x, return_logits=False)[0] is None
    with pytest.raises(ValueError, match="previous"):
        second(x)
    with pytest.raises(ValueError, match="no conv_res"):
        first(x, feature)
    with_flow, _ = second(x, feature)
    assert not torch.allclose(with_flow, second(x, torch.zeros_like(feature))[0])


def test_training_losses_finite_with_gradients_to_every_parameter():
    htc = lite_htc().train()
    features, semantic = inputs()
    features = [f.requires_grad_() for f in features]
    semantic.requires_grad_()
    losses = htc(features, jittered_proposals(TARGETS), semantic, (H, W), TARGETS)
    assert set(losses) == {f"loss_s{s}_{n}" for s in (1, 2, 3) for n in ("cls", "box", "mask")}
    assert all(torch.isfinite(v) and v.item() > 0 for v in losses.values())
    sum(losses.values()).backward()
    for name, param in htc.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name
    # Gradients reach the inputs: the semantic feature and the finest level (where these small RoIs are pooled).
    assert semantic.grad.abs().sum() > 0 and features[0].grad.abs().sum() > 0


def test_stage_loss_weights_scale_each_stage():
    features, semantic = inputs()
    proposals = jittered_proposals(TARGETS)
    htc = lite_htc().train()
    runs = {}
    for weights in ((1.0, 1.0, 1.0), (1.0, 0.5, 0.25)):
        htc.stage_loss_weights = weights
        htc.generator = torch.Generator().manual_seed(7)
        runs[weights] = htc(features, proposals, semantic, (H, W), TARGETS)
    plain, weighted = runs[(1.0, 1.0, 1.0)], runs[(1.0, 0.5, 0.25)]
    for name in ("cls", "box", "mask"):
        assert weighted[f"loss_s1_{name}"].item() == pytest.approx(plain[f"loss_s1_{name}"].item(), rel=1e-6)
        assert weighted[f"loss_s2_{name}"].item() == pytest.approx(0.5 * plain[f"loss_s2_{name}"].item(), rel=1e-6)
        assert weighted[f"loss_s3_{name}"].item() == pytest.approx(0.25 * plain[f"loss_s3_{name}"].item(), rel=1e-6)


def test_batch_without_instances_gives_zero_losses_with_graph():
    htc = lite_htc().train()
    features, semantic = inputs()
    empty = [target([], []), target([], [])]
    losses = htc(features, jittered_proposals(empty), semantic, (H, W), empty)
    assert all(v.item() == 0.0 and v.requires_grad for v in losses.values())
    sum(losses.values()).backward()
    assert all(p.grad is not None and p.grad.abs().sum() == 0 for p in htc.parameters())


def test_mixed_batch_image_without_instances_adds_negatives_only():
    htc = lite_htc().train()
    features, semantic = inputs()
    mixed = [TARGETS[0], target([], [])]
    losses = htc(features, jittered_proposals(mixed), semantic, (H, W), mixed)
    assert all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()


def test_eval_is_deterministic_and_outputs_are_well_formed():
    htc = lite_htc().eval()
    features, semantic = inputs(seed=3)
    proposals = jittered_proposals(TARGETS, count=60, seed=3)
    with torch.no_grad():
        first = htc(features, proposals, semantic, (H, W))
        second = htc(features, proposals, semantic, (H, W))
    assert len(first) == 2
    for a, b in zip(first, second, strict=True):
        assert a.keys() == {"boxes", "scores", "labels", "mask_logits"}
        assert all(torch.equal(a[k], b[k]) for k in a)
        count = a["boxes"].shape[0]
        assert 0 < count <= 100
        assert a["mask_logits"].shape == (count, 28, 28) and torch.isfinite(a["mask_logits"]).all()
        assert torch.equal(a["scores"], a["scores"].sort(descending=True, stable=True).values)
        assert a["labels"].dtype == torch.int64 and int(a["labels"].min()) >= 0 and int(a["labels"].max()) < 10
        assert bool((a["boxes"][:, 0::2] >= 0).all() and (a["boxes"][:, 0::2] <= W).all())
        assert bool((a["boxes"][:, 1::2] >= 0).all() and (a["boxes"][:, 1::2] <= H).all())
    # The semantic feedback reaches the detections.
    with torch.no_grad():
        other = htc(features, proposals, semantic + 1.0, (H, W))
    assert not torch.equal(first[0]["scores"], other[0]["scores"])


def test_eval_without_proposals_and_without_feedback():
    htc = lite_htc(semantic_channels=None).eval()
    features, _ = inputs()
    with torch.no_grad():
        out = htc(features, [torch.zeros(0, 4), jittered_proposals(TARGETS)[1]], None, (H, W))
    assert out[0]["boxes"].shape == (0, 4) and out[0]["mask_logits"].shape == (0, 28, 28)
    assert out[0]["labels"].dtype == torch.int64 and out[1]["boxes"].shape[0] > 0
    with pytest.raises(ValueError, match="semantic"):
        lite_htc().eval()(features, [torch.zeros(0, 4)] * 2, None, (H, W))


def fixed_cascade(num_classes: int = 3) -> HybridTaskCascade:
    """A cascade whose heads ignore their input: class logits, deltas and mask logits are set by biases."""
    htc = lite_htc(num_classes=num_classes, semantic_channels=None, score_thresh=0.05).eval()
    class_biases = ([3.0, 0.0, 0.0, 0.0], [0.0, 3.0, 0.0, 0.0], [0.0, 0.0, 0.0, 3.0])
    mask_biases = ([0.0, 1.0, 0.0], [2.0, 1.0, 0.0], [-1.0, 1.0, 0.0])
    with torch.no_grad():
        for stage, (box_head, mask_head) in enumerate(zip(htc.box_heads, htc.mask_heads, strict=True)):
            box_head.cls_score.weight.zero_()
            box_head.cls_score.bias.copy_(torch.tensor(class_biases[stage]))
            box_head.bbox_pred.weight.zero_()
            box_head.bbox_pred.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))  # dx = +1 std of that stage
            mask_head.conv_logits.weight.zero_()
            mask_head.conv_logits.bias.copy_(torch.tensor(mask_biases[stage]))
    return htc


def test_inference_averages_logits_regresses_through_stages_and_averages_mask_sigmoids():
    htc = fixed_cascade()
    features, _ = inputs(batch=1)
    proposal = torch.tensor([[20.0, 10.0, 40.0, 30.0]])  # width 20
    with torch.no_grad():
        (out,) = htc(features, [proposal], None, (H, W))
    # Mean logits (1, 1, 0, 1) -> softmax: e / (3e + 1) for classes 0 and 1, 1 / (3e + 1) for class 2 (and
    # background); the tie between classes 0 and 1 keeps class order.
    e = math.e
    assert out["labels"].tolist() == [0, 1, 2]
    assert out["scores"].tolist() == pytest.approx([e / (3 * e + 1), e / (3 * e + 1), 1 / (3 * e + 1)], rel=1e-5)
    # Each stage moves the box by dx * std * width: 20 * (0.1 + 0.05 + 0.033).
    shift = 20 * (0.1 + 0.05 + 0.033)
    expected_box = torch.tensor([20.0 + shift, 10.0, 40.0 + shift, 30.0])
    assert torch.allclose(out["boxes"], expected_box.expand(3, 4), atol=1e-4)
    # Mask logit = logit(mean of the three sigmoids) of the detection's class.
    sig = lambda x: 1 / (1 + math.exp(-x))  # noqa: E731
    means = [(sig(0.0) + sig(2.0) + sig(-1.0)) / 3, sig(1.0), 0.5]
    expected = [math.log(m / (1 - m)) for m in means]
    assert out["mask_logits"][:, 0, 0].tolist() == pytest.approx(expected, abs=1e-5)
    assert torch.equal(out["mask_logits"][0], out["mask_logits"][0, 0, 0].expand(28, 28))


def test_detections_per_image_and_score_threshold():
    htc = fixed_cascade()
    htc.score_thresh = 0.2  # class 2's 1 / (3e + 1) = 0.109 falls out
    features, _ = inputs(batch=1)
    with torch.no_grad():
        (out,) = htc(features, [torch.tensor([[20.0, 10.0, 40.0, 30.0]])], None, (H, W))
    assert out["labels"].tolist() == [0, 1]
    htc.detections_per_image = 1
    with torch.no_grad():
        (out,) = htc(features, [torch.tensor([[20.0, 10.0, 40.0, 30.0]])], None, (H, W))
    assert out["labels"].tolist() == [0]


def test_bad_targets_are_reported():
    htc = lite_htc().train()
    features, semantic = inputs()
    proposals = jittered_proposals(TARGETS)
    bad_label = [target([[10, 8, 40, 40]], [10]), TARGETS[1]]
    with pytest.raises(ValueError, match="thing indices"):
        htc(features, proposals, semantic, (H, W), bad_label)
    bad_masks = [dict(TARGETS[0], masks=torch.zeros(2, H // 2, W, dtype=torch.bool)), TARGETS[1]]
    with pytest.raises(ValueError, match="'masks'"):
        htc(features, proposals, semantic, (H, W), bad_masks)
    with pytest.raises(ValueError, match="targets"):
        htc(features, proposals, semantic, (H, W), None)


def test_overfit_one_scene_losses_fall():
    torch.manual_seed(0)
    rpn = build_rpn(C, anchor_scales=(2.0,), pre_nms_top_n_train=100, post_nms_top_n_train=30,
                    generator=torch.Generator().manual_seed(0))
    htc = lite_htc(rois_per_image=32)
    features, semantic = inputs(batch=1, seed=11)
    scene = [target([[10, 8, 40, 40], [60, 20, 100, 50]], [1, 3])]
    params = list(rpn.parameters()) + list(htc.parameters())
    optimiser = torch.optim.Adam(params, lr=5e-3)
    history = []
    for _ in range(25):
        proposals, rpn_losses = rpn(features, (H, W), scene)
        losses = {**rpn_losses, **htc(features, proposals, semantic, (H, W), scene)}
        total = sum(losses.values())
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        history.append({k: v.item() for k, v in losses.items()} | {"total": total.item()})
    start = {k: sum(h[k] for h in history[:3]) / 3 for k in history[0]}
    end = {k: sum(h[k] for h in history[-3:]) / 3 for k in history[0]}
    assert end["total"] < 0.5 * start["total"], (start, end)
    for key in ("loss_rpn_cls", "loss_s1_cls", "loss_s1_mask", "loss_s3_mask"):
        assert end[key] < 0.7 * start[key], (key, start[key], end[key])


def test_paper_head_parameter_counts():
    box = Shared2FCBoxHead(256, 7, 1024, 10)
    box_expected = (256 * 49 * 1024 + 1024) + (1024 * 1024 + 1024) + (1024 * 11 + 11) + (1024 * 4 + 4)
    assert sum(p.numel() for p in box.parameters()) == box_expected == 13_911_055
    convs = 4 * (256 * 256 * 9 + 256) + (256 * 256 * 4 + 256) + (256 * 10 + 10)
    conv_res = 256 * 256 + 256
    assert sum(p.numel() for p in HTCMaskHead(256).parameters()) == convs == 2_625_290
    assert sum(p.numel() for p in HTCMaskHead(256, with_conv_res=True).parameters()) == convs + conv_res
    htc = build_htc()
    count = lambda module: sum(p.numel() for p in module.parameters())  # noqa: E731
    assert count(htc.box_heads) == 3 * box_expected == 41_733_165
    assert count(htc.mask_heads) == 3 * convs + 2 * conv_res == 8_007_454
    assert isinstance(htc.semantic_feedback, SemanticFeedback)
    assert count(htc.semantic_feedback) == 512 * 256 + 256 == 131_328
    assert count(htc) == 41_733_165 + 8_007_454 + 131_328
