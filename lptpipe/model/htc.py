"""Hybrid Task Cascade instance head (interleaved, with mask information flow) fed by the semantic head.

Training, per stage t (docs/method.md, "Instance head"; mmdet's HTC with interleaved=True, mask_info_flow=True):
1. Ground-truth boxes are added to the proposals; the candidates are assigned with stage t's IoU threshold and
   sampled (rois_per_image per image, at most positive_fraction of them positive).
2. Box head t scores and regresses them: cross-entropy over all sampled RoIs, SmoothL1 (beta 1) on the
   positives' deltas (normalised by the number of sampled RoIs, as mmdet does).
3. Without gradient, the sampled RoIs are regressed by stage t (clipped to the image); those that were
   ground-truth boxes are dropped. These refined boxes are re-assigned and re-sampled with stage t's rules.
4. Mask head t (after heads 1..t-1 on the same RoI features, for the information flow) is trained on the
   positive refined RoIs: per-pixel BCE on the ground-truth class channel against the ground-truth mask cropped
   by the RoI and resized to the mask head's output size with RoIAlign (binarised at 0.5).
5. The refined boxes are stage t+1's proposals. Stage losses are weighted by stage_loss_weights.
Inference: proposals -> stage 1 -> regress -> stage 2 -> ... -> last stage; the class logits of all stages are
averaged, then softmaxed; the boxes are the last stage's regression of its input RoIs; multiclass NMS; masks on
the final boxes from heads 1 -> 2 -> ... chained with information flow, their sigmoid maps averaged, and the mask
logit reported as logit(mean sigmoid) (docs/method.md, "Instance head").
Semantic feedback (SemanticFeedback) is added to the box and mask RoI features of every stage, in training and
inference.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from lptpipe.model.box_coder import BoxCoder
from lptpipe.model.box_head import Shared2FCBoxHead
from lptpipe.model.box_ops import box_dtype, box_iou, boxes_to_rois
from lptpipe.model.mask_head import HTCMaskHead
from lptpipe.model.matcher import MaxIoUMatcher
from lptpipe.model.nms import batched_nms
from lptpipe.model.roi_align import MultiLevelRoIAlign, as_feature_list, roi_align
from lptpipe.model.sampler import RandomSampler, add_gt_to_proposals
from lptpipe.model.semantic_feedback import SemanticFeedback

# Keeps logit(mean sigmoid) finite when the mask heads saturate: |logit| <= about 13.8.
MASK_PROBABILITY_EPS = 1e-6
PAPER_STAGE_STDS = ((0.1, 0.1, 0.2, 0.2), (0.05, 0.05, 0.1, 0.1), (0.033, 0.033, 0.067, 0.067))


@dataclass
class _Sample:
    """One image's sampled RoIs: positives first."""

    boxes: torch.Tensor  # (P + N, 4)
    num_pos: int
    gt_index: torch.Tensor  # (P,) matched ground truth of each positive
    is_gt: torch.Tensor  # (P + N,) the RoI is a ground-truth box added as a proposal


def _check_targets(
    targets: Sequence[Mapping[str, torch.Tensor]] | None, batch: int, image_size: tuple[int, int]
) -> None:
    if targets is None:
        raise ValueError("training needs targets: one dict with 'boxes', 'labels', 'masks' per image")
    if len(targets) != batch:
        raise ValueError(f"{len(targets)} target dicts for a batch of {batch} images")
    for i, target in enumerate(targets):
        missing = [key for key in ("boxes", "labels", "masks") if key not in target]
        if missing:
            raise ValueError(f"target {i}: missing {missing}")
        boxes, labels, masks = target["boxes"], target["labels"], target["masks"]
        count = boxes.shape[0] if boxes.ndim == 2 else -1
        if boxes.ndim != 2 or boxes.shape[1] != 4:
            raise ValueError(f"target {i}: 'boxes' must be (K, 4), got {tuple(boxes.shape)}")
        if labels.shape != (count,):
            raise ValueError(f"target {i}: 'labels' must be ({count},), got {tuple(labels.shape)}")
        if masks.shape != (count, *image_size):
            raise ValueError(f"target {i}: 'masks' must be ({count}, {image_size[0]}, {image_size[1]}), "
                             f"got {tuple(masks.shape)}")


def mask_targets(
    gt_masks: torch.Tensor, gt_index: torch.Tensor, boxes: torch.Tensor, mask_size: int = 28
) -> torch.Tensor:
    """Mask-head targets: gt_masks[gt_index[i]] cropped by boxes[i] and resized to mask_size x mask_size.

    The crop is RoIAlign (aligned, adaptive sampling) of the full-resolution mask, binarised at 0.5, as mmdet's
    BitmapMasks.crop_and_resize. gt_masks (K, H, W) bool / uint8 / float, gt_index (P,), boxes (P, 4) in pixels
    -> (P, mask_size, mask_size) float32 of 0 / 1.
    """
    rois = torch.cat((gt_index[:, None].to(torch.float32), boxes.to(torch.float32)), dim=1)
    crops = roi_align(gt_masks[:, None].to(torch.float32), rois, mask_size, 1.0, 0, True)
    return (crops[:, 0] >= 0.5).to(torch.float32)


def _image_mean(losses: list[torch.Tensor]) -> torch.Tensor:
    """The mean of the images' losses (image-wise training): every image weighs the same, whatever its RoIs."""
    return torch.stack(losses).mean()


def _box_sum(deltas: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    return F.smooth_l1_loss(deltas, targets, beta=1.0, reduction="sum") + 0.0 * deltas.sum()


class HybridTaskCascade(nn.Module):
    """The cascade of box and mask heads (module docstring for the algorithm).

    forward(features, proposals, semantic_feature, image_size, targets=None)
        features: FPN levels at box_roi_align.strides, finest first, as a list or an ordered mapping, each
            (B, C, H_l, W_l).
        proposals: one (N_i, 4) tensor per image [x1, y1, x2, y2] in input pixels (the RPN's output); detached.
        semantic_feature: (B, C_s, H / 4, W / 4), the semantic head's stride-4 concat; may be None only when the
            cascade has no semantic_feedback.
        image_size: (H, W) of the network input.
        targets: training only, per image {'boxes' (K, 4) float, 'labels' (K,) int64 thing index 0..9,
            'masks' (K, H, W) bool / uint8}.
    Returns in training a dict of losses 'loss_s{t}_cls', 'loss_s{t}_box', 'loss_s{t}_mask' for each stage t
    (1-based), already multiplied by the stage weights; a batch without any ground-truth instance gives zeros connected
    to every parameter and to the inputs (backward works, all gradients zero). In eval, a list of per-image
    dicts: 'boxes' (D, 4), 'scores' (D,), 'labels' (D,) int64 thing index, 'mask_logits' (D, M, M) float
    (logit of the mean of the mask heads' sigmoids for the detection's class), best score first.

    Args:
        box_roi_align, mask_roi_align: RoI poolers over the FPN levels.
        box_heads, mask_heads: one per stage; mask head 1 without and later ones with conv_res.
        box_coders, matchers: one per stage (stds and IoU thresholds per stage).
        sampler: RoI sampler of every stage.
        semantic_feedback: the semantic branch, or None for a cascade without it.
        stage_loss_weights: per-stage weights of the box and mask losses.
        score_thresh: test score a detection must exceed.
        nms_thresh, detections_per_image: multiclass NMS IoU and the kept maximum.
        generator: RNG of the samplers (the global RNG when None).
    """

    def __init__(
        self,
        box_roi_align: MultiLevelRoIAlign,
        mask_roi_align: MultiLevelRoIAlign,
        box_heads: Sequence[Shared2FCBoxHead],
        mask_heads: Sequence[HTCMaskHead],
        box_coders: Sequence[BoxCoder],
        matchers: Sequence[MaxIoUMatcher],
        sampler: RandomSampler,
        semantic_feedback: SemanticFeedback | None = None,
        stage_loss_weights: Sequence[float] = (1.0, 0.5, 0.25),
        score_thresh: float = 0.0,
        nms_thresh: float = 0.5,
        detections_per_image: int = 100,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        num_stages = len(box_heads)
        if num_stages == 0 or not (
            len(mask_heads) == len(box_coders) == len(matchers) == len(stage_loss_weights) == num_stages
        ):
            raise ValueError(
                "HybridTaskCascade: box_heads, mask_heads, box_coders, matchers and stage_loss_weights need one "
                f"entry per stage, got {len(box_heads)}, {len(mask_heads)}, {len(box_coders)}, {len(matchers)}, "
                f"{len(stage_loss_weights)}"
            )
        if mask_heads[0].with_conv_res or not all(h.with_conv_res for h in mask_heads[1:]):
            raise ValueError("HybridTaskCascade: mask head 1 must have no conv_res and every later head one")
        classes = {h.num_classes for h in box_heads} | {h.num_classes for h in mask_heads}
        if len(classes) != 1:
            raise ValueError(f"HybridTaskCascade: heads disagree on the number of classes: {sorted(classes)}")
        self.num_classes = classes.pop()
        self.box_roi_align = box_roi_align
        self.mask_roi_align = mask_roi_align
        self.box_heads = nn.ModuleList(box_heads)
        self.mask_heads = nn.ModuleList(mask_heads)
        self.box_coders = list(box_coders)
        self.matchers = list(matchers)
        self.sampler = sampler
        self.semantic_feedback = semantic_feedback
        self.stage_loss_weights = tuple(float(w) for w in stage_loss_weights)
        self.mask_size = 2 * mask_roi_align.output_size[0]
        self.score_thresh = float(score_thresh)
        self.nms_thresh = float(nms_thresh)
        self.detections_per_image = int(detections_per_image)
        self.generator = generator

    @property
    def num_stages(self) -> int:
        return len(self.box_heads)

    def forward(
        self,
        features: Sequence[torch.Tensor] | Mapping[str, torch.Tensor],
        proposals: Sequence[torch.Tensor],
        semantic_feature: torch.Tensor | None,
        image_size: Sequence[int],
        targets: Sequence[Mapping[str, torch.Tensor]] | None = None,
        generators: Sequence[torch.Generator] | None = None,
    ) -> dict[str, torch.Tensor] | list[dict[str, torch.Tensor]]:
        """Training: the losses of `targets`; evaluation: the detections of each image. generators, one per image,
        make the losses image-wise (each image's RoIs drawn from its own generator, its losses normalised by its
        own counts, the batch's the mean of its images': training.per_triplet); without them the sampler draws
        from self.generator and the losses are normalised over the batch's RoIs."""
        levels = as_feature_list(features, len(self.box_roi_align.strides))
        image_size = (int(image_size[0]), int(image_size[1]))
        batch = levels[0].shape[0]
        if len(proposals) != batch:
            raise ValueError(f"{len(proposals)} proposal tensors for a batch of {batch} images")
        projected = None
        if self.semantic_feedback is not None:
            if semantic_feature is None:
                raise ValueError("this cascade has semantic feedback: pass the semantic head's stride-4 feature")
            projected = self.semantic_feedback.project(semantic_feature)
        proposals = [p.detach().to(box_dtype(levels[0].dtype)) for p in proposals]
        if self.training:
            _check_targets(targets, batch, image_size)
            if generators is not None and len(generators) != batch:
                raise ValueError(f"{len(generators)} generators for a batch of {batch} images")
            return self._losses(levels, proposals, projected, image_size, targets, generators)
        return self._detect(levels, proposals, projected, image_size)

    # Shared pieces -------------------------------------------------------------------------------------------

    def _box_forward(
        self, stage: int, levels: list[torch.Tensor], projected: torch.Tensor | None, rois: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.box_roi_align(levels, rois)
        if projected is not None:
            features = features + self.semantic_feedback.box_features(projected, rois)
        return self.box_heads[stage](features)

    def _mask_features(
        self, levels: list[torch.Tensor], projected: torch.Tensor | None, rois: torch.Tensor
    ) -> torch.Tensor:
        features = self.mask_roi_align(levels, rois)
        if projected is not None:
            features = features + self.semantic_feedback.mask_features(projected, rois)
        return features

    # Training ------------------------------------------------------------------------------------------------

    def _sample(
        self, stage: int, proposals: torch.Tensor, gt_boxes: torch.Tensor, generator: torch.Generator | None
    ) -> _Sample:
        candidates, is_gt = add_gt_to_proposals(proposals, gt_boxes)
        assigned = self.matchers[stage](box_iou(gt_boxes, candidates))
        positives, negatives = self.sampler(assigned, generator if generator is not None else self.generator)
        chosen = torch.cat((positives, negatives))
        return _Sample(candidates[chosen], positives.shape[0], assigned[positives], is_gt[chosen])

    def _zero_losses(self, levels: list[torch.Tensor], projected: torch.Tensor | None) -> dict[str, torch.Tensor]:
        tie = sum(p.sum() for p in self.parameters()) + sum(f.sum() for f in levels)
        if projected is not None:
            tie = tie + projected.sum()
        losses = {}
        for stage in range(1, self.num_stages + 1):
            for name in ("cls", "box", "mask"):
                losses[f"loss_s{stage}_{name}"] = 0.0 * tie
        return losses

    def _mask_targets(
        self, samples: list[_Sample], gt_masks: list[torch.Tensor], like: torch.Tensor
    ) -> torch.Tensor:
        parts = [
            mask_targets(masks, sample.gt_index, sample.boxes[: sample.num_pos], self.mask_size).to(like.dtype)
            for sample, masks in zip(samples, gt_masks, strict=True)
            if sample.num_pos > 0
        ]
        if not parts:
            return like.new_zeros((0, self.mask_size, self.mask_size))
        return torch.cat(parts)

    def _losses(
        self,
        levels: list[torch.Tensor],
        proposals: list[torch.Tensor],
        projected: torch.Tensor | None,
        image_size: tuple[int, int],
        targets: Sequence[Mapping[str, torch.Tensor]],
        generators: Sequence[torch.Generator] | None = None,
    ) -> dict[str, torch.Tensor]:
        gt_boxes = [t["boxes"].to(box_dtype(levels[0].dtype)) for t in targets]
        gt_labels = [t["labels"].long() for t in targets]
        gt_masks = [t["masks"] for t in targets]
        image_wise = generators is not None
        draws = list(generators) if image_wise else [None] * len(targets)
        # Image-wise, an image without ground truth still teaches the background (its RoIs are negatives), so that
        # its loss does not depend on what shares its batch.
        if not image_wise and all(b.shape[0] == 0 for b in gt_boxes):
            return self._zero_losses(levels, projected)
        if any(bool(((lab < 0) | (lab >= self.num_classes)).any()) for lab in gt_labels):
            raise ValueError(f"target labels must be thing indices 0..{self.num_classes - 1}")
        losses: dict[str, torch.Tensor] = {}
        for stage, weight in enumerate(self.stage_loss_weights):
            name = f"loss_s{stage + 1}"
            samples = [self._sample(stage, p, g, d) for p, g, d in zip(proposals, gt_boxes, draws, strict=True)]
            rois = boxes_to_rois([s.boxes for s in samples])
            class_logits, deltas = self._box_forward(stage, levels, projected, rois)

            labels, box_targets, positive = [], [], []
            for sample, boxes, classes in zip(samples, gt_boxes, gt_labels, strict=True):
                num_neg = sample.boxes.shape[0] - sample.num_pos
                background = torch.full((num_neg,), self.num_classes, dtype=torch.int64, device=rois.device)
                labels.append(torch.cat((classes[sample.gt_index], background)))
                box_targets.append(
                    self.box_coders[stage].encode(sample.boxes[: sample.num_pos], boxes[sample.gt_index])
                )
                flags = torch.zeros(sample.boxes.shape[0], dtype=torch.bool, device=rois.device)
                flags[: sample.num_pos] = True
                positive.append(flags)
            labels = torch.cat(labels)
            positive = torch.cat(positive)
            if image_wise:
                counts = [sample.boxes.shape[0] for sample in samples]
                losses[f"{name}_cls"] = weight * _image_mean(
                    [F.cross_entropy(c, y) if y.numel() else 0.0 * c.sum()
                     for c, y in zip(class_logits.split(counts), labels.split(counts), strict=True)]
                )
                losses[f"{name}_box"] = weight * _image_mean(
                    [_box_sum(d[f], t) / max(d.shape[0], 1)
                     for d, f, t in zip(deltas.split(counts), positive.split(counts), box_targets, strict=True)]
                )
            else:
                losses[f"{name}_cls"] = weight * F.cross_entropy(class_logits, labels)
                box_sum = F.smooth_l1_loss(deltas[positive], torch.cat(box_targets), beta=1.0, reduction="sum")
                losses[f"{name}_box"] = weight * box_sum / max(rois.shape[0], 1)

            with torch.no_grad():
                refined = self.box_coders[stage].decode(rois[:, 1:], deltas.detach(), image_size)
                refined = refined.split([s.boxes.shape[0] for s in samples])
                proposals = [r[~s.is_gt] for r, s in zip(refined, samples, strict=True)]
                mask_samples = [
                    self._sample(stage, p, g, d) for p, g, d in zip(proposals, gt_boxes, draws, strict=True)
                ]

            mask_rois = boxes_to_rois([s.boxes[: s.num_pos] for s in mask_samples])
            mask_features = self._mask_features(levels, projected, mask_rois)
            previous = None
            for earlier in range(stage):
                _, previous = self.mask_heads[earlier](mask_features, previous, return_logits=False)
            mask_logits, _ = self.mask_heads[stage](mask_features, previous)
            target_masks = self._mask_targets(mask_samples, gt_masks, mask_logits)
            pos_labels = torch.cat([c[s.gt_index] for s, c in zip(mask_samples, gt_labels, strict=True)])
            if pos_labels.numel() == 0:
                losses[f"{name}_mask"] = 0.0 * mask_logits.sum()
            else:
                picked = mask_logits[torch.arange(pos_labels.shape[0], device=pos_labels.device), pos_labels]
                if image_wise:
                    counts = [sample.num_pos for sample in mask_samples]
                    losses[f"{name}_mask"] = weight * _image_mean(
                        [F.binary_cross_entropy_with_logits(p, t) if p.shape[0] else 0.0 * mask_logits.sum()
                         for p, t in zip(picked.split(counts), target_masks.split(counts), strict=True)]
                    )
                else:
                    losses[f"{name}_mask"] = weight * F.binary_cross_entropy_with_logits(picked, target_masks)
        return losses

    # Inference -----------------------------------------------------------------------------------------------

    def _multiclass_nms(self, boxes: torch.Tensor, probabilities: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Per-class NMS of class-agnostic boxes -> (boxes, scores, labels), best score first."""
        foreground = probabilities[:, : self.num_classes]
        candidate, label = torch.nonzero(foreground > self.score_thresh, as_tuple=True)
        scores = foreground[candidate, label]
        keep = batched_nms(boxes[candidate], scores, label, self.nms_thresh)[: self.detections_per_image]
        return boxes[candidate[keep]], scores[keep], label[keep]

    def _detect(
        self,
        levels: list[torch.Tensor],
        proposals: list[torch.Tensor],
        projected: torch.Tensor | None,
        image_size: tuple[int, int],
    ) -> list[dict[str, torch.Tensor]]:
        counts = [p.shape[0] for p in proposals]
        rois = boxes_to_rois(proposals)
        summed_logits = None
        for stage in range(self.num_stages):
            class_logits, deltas = self._box_forward(stage, levels, projected, rois)
            summed_logits = class_logits if summed_logits is None else summed_logits + class_logits
            if stage < self.num_stages - 1:
                rois = torch.cat((rois[:, :1], self.box_coders[stage].decode(rois[:, 1:], deltas, image_size)), 1)
        final_boxes = self.box_coders[-1].decode(rois[:, 1:], deltas, image_size)
        probabilities = F.softmax(summed_logits / self.num_stages, dim=1)

        detections = []
        for boxes, probs in zip(final_boxes.split(counts), probabilities.split(counts), strict=True):
            det_boxes, det_scores, det_labels = self._multiclass_nms(boxes, probs)
            detections.append({"boxes": det_boxes, "scores": det_scores, "labels": det_labels})

        mask_rois = boxes_to_rois([d["boxes"] for d in detections])
        # The mask heads' small 3x3 convs run about a fifth faster channels-last on the CPU.
        mask_features = self._mask_features(levels, projected, mask_rois).contiguous(memory_format=torch.channels_last)
        labels = torch.cat([d["labels"] for d in detections])
        rows = torch.arange(labels.shape[0], device=labels.device)
        probability_sum = None
        previous = None
        for head in self.mask_heads:
            logits, previous = head(mask_features, previous)
            probability = torch.sigmoid(logits[rows, labels])
            probability_sum = probability if probability_sum is None else probability_sum + probability
        mean = (probability_sum / self.num_stages).clamp(MASK_PROBABILITY_EPS, 1.0 - MASK_PROBABILITY_EPS)
        mask_logits = torch.logit(mean)
        for detection, logits in zip(detections, mask_logits.split([d["labels"].shape[0] for d in detections]),
                                     strict=True):
            detection["mask_logits"] = logits
        return detections


def build_htc(
    in_channels: int = 256,
    num_classes: int = 10,
    semantic_channels: int | None = 512,
    semantic_stride: int = 4,
    strides: Sequence[int] = (4, 8, 16, 32),
    finest_scale: float = 56.0,
    box_roi_size: int = 7,
    mask_roi_size: int = 14,
    sampling_ratio: int = 0,
    fc_channels: int = 1024,
    mask_channels: int = 256,
    num_mask_convs: int = 4,
    stage_iou_thresholds: Sequence[float] = (0.5, 0.6, 0.7),
    stage_stds: Sequence[Sequence[float]] = PAPER_STAGE_STDS,
    stage_loss_weights: Sequence[float] = (1.0, 0.5, 0.25),
    rois_per_image: int = 512,
    positive_fraction: float = 0.25,
    score_thresh: float = 0.0,
    nms_thresh: float = 0.5,
    detections_per_image: int = 100,
    generator: torch.Generator | None = None,
) -> HybridTaskCascade:
    """The paper's 3-stage HTC (defaults) or a smaller one; semantic_channels None builds it without feedback."""
    num_stages = len(stage_iou_thresholds)
    if len(stage_stds) != num_stages:
        raise ValueError(f"build_htc: {len(stage_stds)} stds for {num_stages} stages")
    feedback = None
    if semantic_channels is not None:
        feedback = SemanticFeedback(
            semantic_channels, in_channels, semantic_stride, mask_roi_size, box_roi_size, sampling_ratio
        )
    return HybridTaskCascade(
        box_roi_align=MultiLevelRoIAlign(box_roi_size, strides, sampling_ratio, finest_scale),
        mask_roi_align=MultiLevelRoIAlign(mask_roi_size, strides, sampling_ratio, finest_scale),
        box_heads=[Shared2FCBoxHead(in_channels, box_roi_size, fc_channels, num_classes) for _ in range(num_stages)],
        mask_heads=[
            HTCMaskHead(in_channels, mask_channels, num_classes, num_mask_convs, with_conv_res=stage > 0)
            for stage in range(num_stages)
        ],
        box_coders=[BoxCoder(stds=stds) for stds in stage_stds],
        matchers=[MaxIoUMatcher(t, t, t) for t in stage_iou_thresholds],
        sampler=RandomSampler(rois_per_image, positive_fraction),
        semantic_feedback=feedback,
        stage_loss_weights=stage_loss_weights,
        score_thresh=score_thresh,
        nms_thresh=nms_thresh,
        detections_per_image=detections_per_image,
        generator=generator,
    )
