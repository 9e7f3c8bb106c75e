"""RPN: hand-derived proposals and losses from a head with fixed outputs, then the real head on random features."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from lptpipe.model.anchor_utils import AnchorGenerator
from lptpipe.model.rpn import RegionProposalNetwork, RPNHead, build_rpn


class FixedHead(nn.Module):
    """Returns given objectness / deltas (times a learnable 1.0, so gradients can be checked)."""

    def __init__(self, objectness: list[torch.Tensor], deltas: list[torch.Tensor]) -> None:
        super().__init__()
        self.objectness = objectness
        self.deltas = deltas
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, features):
        return [o * self.scale for o in self.objectness], [d * self.scale for d in self.deltas]


def one_level_rpn(objectness: torch.Tensor, deltas: torch.Tensor | None = None, **kwargs) -> RegionProposalNetwork:
    # Stride 8, one 16 x 16 anchor per location of a 2 x 2 map: centres (0, 0), (8, 0), (0, 8), (8, 8), i.e.
    # A0 [-8,-8,8,8], A1 [0,-8,16,8], A2 [-8,0,8,16], A3 [0,0,16,16].
    deltas = torch.zeros(1, 4, 2, 2) if deltas is None else deltas
    head = FixedHead([objectness], [deltas])
    return RegionProposalNetwork(head, AnchorGenerator((8,), (2.0,), (1.0,)), **kwargs)


FEATURES = [torch.zeros(1, 1, 2, 2)]
SCORES = torch.tensor([[[[0.1, 0.9], [0.5, 0.3]]]])  # A0 .1, A1 .9, A2 .5, A3 .3


def test_proposals_top_k_clip_and_nms():
    rpn = one_level_rpn(SCORES, pre_nms_top_n_test=3, post_nms_top_n_test=10).eval()
    proposals, losses = rpn(FEATURES, (16, 16))
    assert losses == {}
    # A1, A2, A3 clipped; A0 (lowest) is cut by the pre-NMS top 3; IoU(A1, A3) = 0.5 < 0.7 keeps all three.
    assert torch.equal(proposals[0], torch.tensor([[0.0, 0, 16, 8], [0, 0, 8, 16], [0, 0, 16, 16]]))
    rpn.nms_thresh = 0.4  # now A3 goes (IoU 0.5 with A1); IoU(A1, A2) = 1/3 stays
    assert torch.equal(rpn(FEATURES, (16, 16))[0][0], torch.tensor([[0.0, 0, 16, 8], [0, 0, 8, 16]]))
    rpn.post_nms_top_n["test"] = 1
    assert torch.equal(rpn(FEATURES, (16, 16))[0][0], torch.tensor([[0.0, 0, 16, 8]]))


def test_proposals_decode_deltas_and_drop_empty_boxes():
    scores = SCORES.clone()
    scores[0, 0, 0, 0] = 5.0  # A0 first ...
    deltas = torch.zeros(1, 4, 2, 2)
    deltas[0, 0, 0, 0] = -2.0  # ... but moved 32 px left, entirely outside: clipped to zero width, dropped
    deltas[0, 0, 0, 1] = 0.25  # A1 moves 4 px right: [4, -8, 20, 8] -> clipped [4, 0, 16, 8]
    rpn = one_level_rpn(scores, deltas).eval()
    proposals, _ = rpn(FEATURES, (16, 16))
    assert torch.equal(proposals[0], torch.tensor([[4.0, 0, 16, 8], [0, 0, 8, 16], [0, 0, 16, 16]]))


def test_nms_is_per_level():
    # Level 2 (stride 16, 1 x 1 map) has one 32 px anchor that clips to [0, 0, 16, 16], the same box as A3.
    head = FixedHead([SCORES, torch.tensor([[[[2.0]]]])], [torch.zeros(1, 4, 2, 2), torch.zeros(1, 4, 1, 1)])
    rpn = RegionProposalNetwork(head, AnchorGenerator((8, 16), (2.0,), (1.0,))).eval()
    proposals, _ = rpn([torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 1, 1)], (16, 16))
    boxes = proposals[0].tolist()
    assert boxes[0] == [0, 0, 16, 16] and boxes.count([0, 0, 16, 16]) == 2
    assert len(boxes) == 5


def test_training_losses_hand_computed():
    rpn = one_level_rpn(SCORES).train()
    # GT = A3 shifted 2 px right. IoUs: A3 224/288 = 0.78 (positive), A1 0.28, A2 0.23, A0 0.10 (negatives).
    targets = [{"boxes": torch.tensor([[2.0, 0, 18, 16]])}]
    _, losses = rpn(FEATURES, (24, 24), targets)
    softplus = lambda x: math.log1p(math.exp(x))  # noqa: E731  BCE with label 0; label 1 is softplus(-x)
    expected_cls = (softplus(0.1) + softplus(0.9) + softplus(0.5) + softplus(-0.3)) / 4
    # A3's target: dx = 2 / 16 = 0.125, the rest 0; SmoothL1 with beta 1/9: 0.125 - 0.5 / 9; over 4 samples.
    expected_box = (0.125 - 0.5 / 9) / 4
    assert losses["loss_rpn_cls"].item() == pytest.approx(expected_cls, rel=1e-6)
    assert losses["loss_rpn_box"].item() == pytest.approx(expected_box, rel=1e-5)
    sum(losses.values()).backward()
    assert rpn.head.scale.grad is not None and rpn.head.scale.grad.item() != 0.0


def lite_rpn(seed: int = 0) -> RegionProposalNetwork:
    torch.manual_seed(seed)
    return build_rpn(
        16, anchor_scales=(2.0,), pre_nms_top_n_train=300, post_nms_top_n_train=100,
        pre_nms_top_n_test=200, post_nms_top_n_test=50, generator=torch.Generator().manual_seed(seed),
    )


def random_features(batch: int = 2, channels: int = 16, size=(64, 128), seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(batch, channels, size[0] // s, size[1] // s, generator=gen) for s in (4, 8, 16, 32)]


def test_real_head_training_finite_losses_and_gradients_everywhere():
    rpn = lite_rpn().train()
    features = random_features()
    targets = [{"boxes": torch.tensor([[10.0, 8, 30, 40], [60, 20, 100, 50]])}, {"boxes": torch.zeros(0, 4)}]
    proposals, losses = rpn(features, (64, 128), targets)
    assert set(losses) == {"loss_rpn_cls", "loss_rpn_box"}
    assert all(torch.isfinite(v) and v.item() > 0 for v in losses.values())
    sum(losses.values()).backward()
    for name, param in rpn.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name
    for boxes in proposals:
        assert boxes.shape[0] <= 100 and not boxes.requires_grad
        assert bool((boxes[:, 0] >= 0).all() and (boxes[:, 2] <= 128).all() and (boxes[:, 3] <= 64).all())
        assert bool(((boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])).all())


def test_batch_without_boxes_gives_zero_losses_with_graph():
    rpn = lite_rpn().train()
    targets = [{"boxes": torch.zeros(0, 4)}, {"boxes": torch.zeros(0, 4)}]
    _, losses = rpn(random_features(), (64, 128), targets)
    assert all(v.item() == 0.0 and v.requires_grad for v in losses.values())
    sum(losses.values()).backward()
    assert all(p.grad is not None and p.grad.abs().sum() == 0 for p in rpn.parameters())


def test_eval_and_seeded_training_are_deterministic():
    features = random_features(seed=4)
    rpn = lite_rpn().eval()
    first, _ = rpn(features, (64, 128))
    second, _ = rpn(features, (64, 128))
    assert all(torch.equal(a, b) for a, b in zip(first, second, strict=True))
    assert [p.shape[0] for p in first] == [50, 50]
    targets = [{"boxes": torch.tensor([[10.0, 8, 30, 40]])}, {"boxes": torch.tensor([[50.0, 10, 90, 30]])}]
    runs = []
    for _ in range(2):
        rpn = lite_rpn(seed=1).train()
        runs.append(rpn(features, (64, 128), targets)[1])
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])


def test_bad_inputs_are_reported():
    rpn = lite_rpn().train()
    with pytest.raises(ValueError, match="targets"):
        rpn(random_features(), (64, 128))
    with pytest.raises(ValueError, match="'boxes'"):
        rpn(random_features(), (64, 128), [{"boxes": torch.zeros(3)}, {"boxes": torch.zeros(0, 4)}])
    with pytest.raises(ValueError, match="feature levels"):
        rpn(random_features()[:3], (64, 128), None)


def test_paper_rpn_parameter_count():
    rpn = build_rpn(256)
    # conv3x3 256->256, 1x1 256->3 objectness, 1x1 256->12 deltas (with biases).
    expected = (256 * 256 * 9 + 256) + (256 * 3 + 3) + (256 * 12 + 12)
    assert sum(p.numel() for p in rpn.parameters()) == expected == 593_935
    assert isinstance(rpn.head, RPNHead) and rpn.anchor_generator.num_anchors_per_location == 3
