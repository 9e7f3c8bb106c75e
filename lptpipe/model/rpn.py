"""Region proposal network: a head shared by all FPN levels, proposal decoding, training targets and losses.

Paper settings (docs/method.md, "RPN"): anchors scale 8, ratios 0.5 / 1 / 2 at strides 4 / 8 / 16 / 32;
a 3x3 conv + ReLU, then 1x1 objectness (sigmoid) and 1x1 box deltas; assignment pos IoU >= 0.7, neg < 0.3,
low-quality matches from 0.3; 256 anchors per image, half positive; BCE and SmoothL1 (beta 1/9); proposals: the
top 2000 (test 1000) anchors per level, decoded, clipped, boxes of size <= min_size dropped, NMS 0.7 within each
level, the best 2000 (test 1000) kept over all levels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from lptpipe.model.anchor_utils import AnchorGenerator
from lptpipe.model.box_coder import BoxCoder
from lptpipe.model.box_ops import box_dtype, box_iou, remove_small_boxes
from lptpipe.model.matcher import MaxIoUMatcher
from lptpipe.model.nms import batched_nms
from lptpipe.model.roi_align import as_feature_list
from lptpipe.model.sampler import RandomSampler
from lptpipe.model.topk import stable_top_k


class RPNHead(nn.Module):
    """3x3 conv + ReLU, then a 1x1 objectness logit and 1x1 deltas per anchor; the same weights on every level.

    forward(features) -> (objectness, deltas): per level, (B, A, H, W) logits and (B, 4 A, H, W) deltas whose
    channels are grouped per anchor (a * 4 + k for k in dx, dy, dw, dh).
    """

    def __init__(self, in_channels: int, num_anchors: int, feat_channels: int | None = None) -> None:
        super().__init__()
        feat_channels = in_channels if feat_channels is None else feat_channels
        self.conv = nn.Conv2d(in_channels, feat_channels, 3, padding=1)
        self.cls_logits = nn.Conv2d(feat_channels, num_anchors, 1)
        self.bbox_pred = nn.Conv2d(feat_channels, 4 * num_anchors, 1)
        for layer in (self.conv, self.cls_logits, self.bbox_pred):
            nn.init.normal_(layer.weight, std=0.01)
            nn.init.zeros_(layer.bias)

    def forward(self, features: Sequence[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        objectness, deltas = [], []
        for feature in features:
            hidden = F.relu(self.conv(feature))
            objectness.append(self.cls_logits(hidden))
            deltas.append(self.bbox_pred(hidden))
        return objectness, deltas


def _check_targets(targets: Sequence[Mapping[str, torch.Tensor]] | None, batch: int) -> None:
    if targets is None:
        raise ValueError("training needs targets: one dict with 'boxes' (K, 4) per image")
    if len(targets) != batch:
        raise ValueError(f"{len(targets)} target dicts for a batch of {batch} images")
    for i, target in enumerate(targets):
        boxes = target.get("boxes")
        if boxes is None or boxes.ndim != 2 or boxes.shape[1] != 4:
            shape = None if boxes is None else tuple(boxes.shape)
            raise ValueError(f"target {i}: 'boxes' must be a (K, 4) tensor [x1, y1, x2, y2], got {shape}")


class RegionProposalNetwork(nn.Module):
    """Proposals and (in training) RPN losses.

    forward(features, image_size, targets=None) -> (proposals, losses)
        features: the FPN levels at the anchor generator's strides, finest first, as a list or an ordered
            mapping, each (B, C, H_l, W_l).
        image_size: (H, W) of the network input in pixels; proposals are clipped to it.
        targets: training only, one dict per image with 'boxes' (K, 4) float [x1, y1, x2, y2] in input pixels
            (other keys are ignored).
        proposals: one (N_i, 4) detached tensor per image, sorted by objectness (best first).
        losses: {'loss_rpn_cls', 'loss_rpn_box'} in training (both normalised by the number of sampled
            anchors of the batch, as mmdet does), {} in eval. A batch without any ground-truth box gives zeros
            that are still connected to the head's outputs, so backward works.

    Args:
        head, anchor_generator: the parts above.
        box_coder: delta coding; (0,0,0,0) / (1,1,1,1) by default.
        matcher, sampler: default MaxIoUMatcher(0.7, 0.3, 0.3) and RandomSampler(256, 0.5).
        pre_nms_top_n_train / _test: anchors kept per level before NMS.
        post_nms_top_n_train / _test: proposals kept per image after NMS.
        nms_thresh, min_size: NMS IoU and the size a proposal must exceed in both width and height.
        smooth_l1_beta: SmoothL1 transition point.
        generator: RNG of the sampler (the global RNG when None).
    """

    def __init__(
        self,
        head: RPNHead,
        anchor_generator: AnchorGenerator,
        box_coder: BoxCoder | None = None,
        matcher: MaxIoUMatcher | None = None,
        sampler: RandomSampler | None = None,
        pre_nms_top_n_train: int = 2000,
        post_nms_top_n_train: int = 2000,
        pre_nms_top_n_test: int = 1000,
        post_nms_top_n_test: int = 1000,
        nms_thresh: float = 0.7,
        min_size: float = 0.0,
        smooth_l1_beta: float = 1.0 / 9.0,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.head = head
        self.anchor_generator = anchor_generator
        self.box_coder = box_coder if box_coder is not None else BoxCoder()
        self.matcher = matcher if matcher is not None else MaxIoUMatcher(0.7, 0.3, 0.3)
        self.sampler = sampler if sampler is not None else RandomSampler(256, 0.5)
        self.pre_nms_top_n = {"train": int(pre_nms_top_n_train), "test": int(pre_nms_top_n_test)}
        self.post_nms_top_n = {"train": int(post_nms_top_n_train), "test": int(post_nms_top_n_test)}
        self.nms_thresh = float(nms_thresh)
        self.min_size = float(min_size)
        self.smooth_l1_beta = float(smooth_l1_beta)
        self.generator = generator

    def _mode(self) -> str:
        return "train" if self.training else "test"

    def forward(
        self,
        features: Sequence[torch.Tensor] | Mapping[str, torch.Tensor],
        image_size: Sequence[int],
        targets: Sequence[Mapping[str, torch.Tensor]] | None = None,
        generators: Sequence[torch.Generator] | None = None,
    ) -> tuple[list[torch.Tensor], dict[str, torch.Tensor]]:
        """Proposals per image, and in training the losses of `targets`. generators, one per image, make the
        losses image-wise: each image's sample drawn from its own generator and its losses normalised by its own
        sample, the batch's the mean of its images' (training.per_triplet); without them the sampler draws from
        self.generator and the losses are normalised over the batch."""
        levels = as_feature_list(features, len(self.anchor_generator.strides))
        batch = levels[0].shape[0]
        objectness, deltas = self.head(levels)
        anchors = self.anchor_generator.grid_anchors(
            [f.shape[-2:] for f in levels], dtype=box_dtype(levels[0].dtype), device=levels[0].device
        )
        # (B, H, W, A) order matches the anchors' location-major, anchor-minor order.
        objectness = [o.permute(0, 2, 3, 1).reshape(batch, -1) for o in objectness]
        deltas = [d.permute(0, 2, 3, 1).reshape(batch, -1, 4) for d in deltas]
        proposals = self._proposals(
            anchors, [o.detach() for o in objectness], [d.detach() for d in deltas], image_size
        )
        losses: dict[str, torch.Tensor] = {}
        if self.training:
            _check_targets(targets, batch)
            if generators is None:
                losses = self._losses(torch.cat(anchors), torch.cat(objectness, 1), torch.cat(deltas, 1), targets)
            else:
                losses = self._image_losses(
                    torch.cat(anchors), torch.cat(objectness, 1), torch.cat(deltas, 1), targets, generators
                )
        return proposals, losses

    def _proposals(
        self,
        anchors: list[torch.Tensor],
        objectness: list[torch.Tensor],
        deltas: list[torch.Tensor],
        image_size: Sequence[int],
    ) -> list[torch.Tensor]:
        batch = objectness[0].shape[0]
        pre_n = self.pre_nms_top_n[self._mode()]
        boxes, scores, level_ids = [], [], []
        for level, (level_anchors, level_scores, level_deltas) in enumerate(
            zip(anchors, objectness, deltas, strict=True)
        ):
            count = min(pre_n, level_scores.shape[1])
            # As a stable sort orders them, so equal scores keep anchor order and the selection is reproducible.
            top = stable_top_k(level_scores, count)
            picked_deltas = torch.gather(level_deltas, 1, top[..., None].expand(-1, -1, 4))
            decoded = self.box_coder.decode(
                level_anchors[top.reshape(-1)], picked_deltas.reshape(-1, 4), image_size
            ).view(batch, count, 4)
            boxes.append(decoded)
            scores.append(torch.gather(level_scores, 1, top))
            level_ids.append(torch.full((count,), level, dtype=torch.int64, device=top.device))
        boxes = torch.cat(boxes, dim=1)
        scores = torch.cat(scores, dim=1)
        level_ids = torch.cat(level_ids)
        post_n = self.post_nms_top_n[self._mode()]
        proposals = []
        for image_boxes, image_scores in zip(boxes, scores, strict=True):
            keep = remove_small_boxes(image_boxes, self.min_size)
            keep = keep[batched_nms(image_boxes[keep], image_scores[keep], level_ids[keep], self.nms_thresh)]
            proposals.append(image_boxes[keep[:post_n]])
        return proposals

    def _losses(
        self,
        anchors: torch.Tensor,
        objectness: torch.Tensor,
        deltas: torch.Tensor,
        targets: Sequence[Mapping[str, torch.Tensor]],
    ) -> dict[str, torch.Tensor]:
        # Zeros tied to the outputs: the losses always have a graph, even with nothing to learn from.
        cls_loss = 0.0 * objectness.sum()
        box_loss = 0.0 * deltas.sum()
        if all(t["boxes"].shape[0] == 0 for t in targets):
            return {"loss_rpn_cls": cls_loss, "loss_rpn_box": box_loss}
        num_sampled = 0
        for image, target in enumerate(targets):
            gt_boxes = target["boxes"].to(anchors)
            assigned = self.matcher(box_iou(gt_boxes, anchors))
            positives, negatives = self.sampler(assigned, self.generator)
            sampled = torch.cat((positives, negatives))
            labels = torch.zeros(sampled.shape[0], dtype=objectness.dtype, device=objectness.device)
            labels[: positives.shape[0]] = 1.0
            cls_loss = cls_loss + F.binary_cross_entropy_with_logits(
                objectness[image, sampled], labels, reduction="sum"
            )
            if positives.numel() > 0:
                box_targets = self.box_coder.encode(anchors[positives], gt_boxes[assigned[positives]])
                box_loss = box_loss + F.smooth_l1_loss(
                    deltas[image, positives], box_targets, beta=self.smooth_l1_beta, reduction="sum"
                )
            num_sampled += sampled.shape[0]
        normaliser = max(num_sampled, 1)
        return {"loss_rpn_cls": cls_loss / normaliser, "loss_rpn_box": box_loss / normaliser}

    def _image_losses(
        self,
        anchors: torch.Tensor,
        objectness: torch.Tensor,
        deltas: torch.Tensor,
        targets: Sequence[Mapping[str, torch.Tensor]],
        generators: Sequence[torch.Generator],
    ) -> dict[str, torch.Tensor]:
        if len(generators) != len(targets):
            raise ValueError(f"{len(generators)} generators for {len(targets)} images")
        cls_losses, box_losses = [], []
        for image, (target, generator) in enumerate(zip(targets, generators, strict=True)):
            gt_boxes = target["boxes"].to(anchors)
            # An image without ground truth still teaches the background: all its anchors are negatives.
            assigned = self.matcher(box_iou(gt_boxes, anchors))
            positives, negatives = self.sampler(assigned, generator)
            sampled = torch.cat((positives, negatives))
            labels = torch.zeros(sampled.shape[0], dtype=objectness.dtype, device=objectness.device)
            labels[: positives.shape[0]] = 1.0
            normaliser = max(sampled.shape[0], 1)
            cls_sum = F.binary_cross_entropy_with_logits(objectness[image, sampled], labels, reduction="sum")
            box_sum = 0.0 * deltas[image].sum()  # tied to the outputs: the loss has a graph with no positives too
            if positives.numel() > 0:
                box_targets = self.box_coder.encode(anchors[positives], gt_boxes[assigned[positives]])
                box_sum = box_sum + F.smooth_l1_loss(
                    deltas[image, positives], box_targets, beta=self.smooth_l1_beta, reduction="sum"
                )
            cls_losses.append(cls_sum / normaliser)
            box_losses.append(box_sum / normaliser)
        return {"loss_rpn_cls": torch.stack(cls_losses).mean(), "loss_rpn_box": torch.stack(box_losses).mean()}


def build_rpn(
    in_channels: int = 256,
    strides: Sequence[int] = (4, 8, 16, 32),
    anchor_scales: Sequence[float] = (8.0,),
    anchor_ratios: Sequence[float] = (0.5, 1.0, 2.0),
    generator: torch.Generator | None = None,
    **kwargs,
) -> RegionProposalNetwork:
    """The paper's RPN for `in_channels`-wide FPN levels; kwargs go to RegionProposalNetwork."""
    anchor_generator = AnchorGenerator(strides, anchor_scales, anchor_ratios)
    head = RPNHead(in_channels, anchor_generator.num_anchors_per_location)
    return RegionProposalNetwork(head, anchor_generator, generator=generator, **kwargs)
