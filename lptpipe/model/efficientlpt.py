"""EfficientLPT: the dense part, the region proposal network, the Hybrid Task Cascade and panoptic fusion composed.

forward(images (B, 5, h, w) from lptpipe.model.preprocess.prepare_image, targets):
- training (model.train() and targets): the dense part gives the FPN pyramid, the REN maps, the semantic logits
  and the stride-4 semantic feature; the semantic OHEM loss, the RPN losses and the three cascade stages' box and
  mask losses (stage weights applied) come back as a dict of named losses. Their sum is the training loss.
- eval (model.eval()): the RPN's test proposals go through the cascade; fusion turns each image's semantic logits
  and detections into a PanopticPrediction at the input size (targets, if given, are not used).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from lptpipe.data.dataset import label_space_named
from lptpipe.model.anchor_utils import AnchorGenerator
from lptpipe.model.box_coder import BoxCoder
from lptpipe.model.config import ModelConfig
from lptpipe.model.dense import EfficientLPTDense, efficientlpt_dense
from lptpipe.model.flip_inference import merge_flipped
from lptpipe.model.fusion import PanopticFusion, PanopticFusionResult
from lptpipe.model.htc import HybridTaskCascade, build_htc
from lptpipe.model.matcher import MaxIoUMatcher
from lptpipe.model.normalisation import Normalisation
from lptpipe.model.range_guided_conv import RangeGuidedDepthwiseConv
from lptpipe.model.rpn import RegionProposalNetwork, RPNHead
from lptpipe.model.sampler import RandomSampler
from lptpipe.model.semantic_loss import semantic_ohem_loss
from lptpipe.model.targets import TrainingTarget


@dataclass
class PanopticPrediction:
    """One image's panoptic output at the network input size.

    semantic (h, w) int64 challenge class 0..16 (0 = void); instance (h, w) int64 compact ids 1..K, 0 for stuff
    and void; instance k has challenge class instance_class[k - 1] (1..10) and score instance_score[k - 1].
    """

    semantic: torch.Tensor
    instance: torch.Tensor
    instance_class: torch.Tensor
    instance_score: torch.Tensor

    @property
    def num_instances(self) -> int:
        return int(self.instance_class.shape[0])


class EfficientLPT(nn.Module):
    """The composed network (module docstring). Built by build_efficientlpt from a ModelConfig.

    Args:
        dense: backbone with PCM, REN, range-aware FPN and semantic head.
        rpn: proposals from the FPN levels.
        roi_heads: the cascade, fed with the semantic head's stride-4 feature.
        fusion: the parameter-free panoptic fusion.
        config, normalisation: what the network was built for; saved with a checkpoint.
        semantic_ohem_fraction, semantic_loss_weight: the semantic loss (0.25 and 1 in the paper).
    """

    def __init__(
        self,
        dense: EfficientLPTDense,
        rpn: RegionProposalNetwork,
        roi_heads: HybridTaskCascade,
        fusion: PanopticFusion,
        config: ModelConfig,
        normalisation: Normalisation,
        semantic_ohem_fraction: float = 0.25,
        semantic_loss_weight: float = 1.0,
    ) -> None:
        super().__init__()
        if dense.num_classes != fusion.num_thing_classes + fusion.num_stuff_classes:
            raise ValueError(f"the semantic head has {dense.num_classes} classes, fusion expects "
                             f"{fusion.num_thing_classes} + {fusion.num_stuff_classes}")
        if roi_heads.num_classes != fusion.num_thing_classes:
            raise ValueError(f"the cascade has {roi_heads.num_classes} classes, fusion expects "
                             f"{fusion.num_thing_classes} thing classes")
        self.dense = dense
        self.rpn = rpn
        self.roi_heads = roi_heads
        self.fusion = fusion
        self.config = config
        self.normalisation = normalisation
        self.semantic_ohem_fraction = float(semantic_ohem_fraction)
        self.semantic_loss_weight = float(semantic_loss_weight)
        self.per_triplet = False

    def set_per_triplet(self, on: bool) -> None:
        """Train image by image (training.per_triplet): each image's hard pixels, offset normalisation, anchor and
        RoI draws (from its target's draw_seed) and loss normalisation are its own and the batch's loss is the mean
        of its images', so that a batch split over processes or micro-batches gives the gradient of the whole.
        Off, the batch is one pool for all of them (the runs from before the option). Inference is unchanged."""
        self.per_triplet = bool(on)
        for module in self.modules():
            if isinstance(module, RangeGuidedDepthwiseConv):
                module.per_image_in_training = self.per_triplet

    @property
    def input_size(self) -> tuple[int, int]:
        return self.config.input_size

    def _check_images(self, images: torch.Tensor) -> None:
        if images.dim() != 4 or images.shape[1] != self.dense.in_channels:
            raise ValueError(f"expected images (B, {self.dense.in_channels}, h, w), got {tuple(images.shape)}")

    def forward(
        self,
        images: torch.Tensor,
        targets: Sequence[TrainingTarget] | None = None,
        ranges: torch.Tensor | None = None,
        flipped: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor] | list[PanopticPrediction]:
        """Training: the losses for targets. Evaluation: one prediction per image; ranges (B, h, w), the images'
        ranges at the input size (mask_redraw.input_ranges), are needed where the fusion gates masks by range;
        flipped, the images of the flipped scans, adds the flip test (detect_flipped)."""
        if self.training:
            self._check_images(images)
            return self._losses(self.dense(images), tuple(images.shape[-2:]), targets)
        if flipped is None:
            semantic_logits, detections = self.detect(images)
        else:
            semantic_logits, detections = self.detect_flipped(images, flipped)
        if ranges is not None and ranges.shape[0] != images.shape[0]:
            raise ValueError(f"{ranges.shape[0]} range images for a batch of {images.shape[0]} images")
        per_image = [None] * len(detections) if ranges is None else list(ranges)
        return [
            self.panoptic_prediction(logits, detection, image_ranges)
            for logits, detection, image_ranges in zip(semantic_logits, detections, per_image, strict=True)
        ]

    def detect(self, images: torch.Tensor) -> tuple[torch.Tensor, list[dict[str, torch.Tensor]]]:
        """What the fusion takes, in evaluation mode: semantic logits (B, T + S, h, w) and per image the
        cascade's detections (boxes, scores, labels, mask_logits) from the RPN's test proposals. forward() fuses
        them; diagnosis reads them."""
        self._check_images(images)
        dense = self.dense(images)
        image_size = tuple(images.shape[-2:])
        proposals, _ = self.rpn(dense.pyramid, image_size)
        return dense.semantic_logits, self.roi_heads(dense.pyramid, proposals, dense.semantic_feature, image_size)

    def detect_flipped(
        self, images: torch.Tensor, flipped: torch.Tensor
    ) -> tuple[torch.Tensor, list[dict[str, torch.Tensor]]]:
        """detect() of the images and of their flipped scans (flip_inference.flip_range_image, prepared as the
        images are), run as one batch and merged into the images' coordinates (lptpipe.model.flip_inference)."""
        if flipped.shape != images.shape:
            raise ValueError(f"flipped images {tuple(flipped.shape)} for images {tuple(images.shape)}")
        logits, detections = self.detect(torch.cat((images, flipped)))
        batch = images.shape[0]
        return self.merge_flipped_views(logits[:batch], detections[:batch], logits[batch:], detections[batch:])

    def merge_flipped_views(
        self,
        semantic_logits: torch.Tensor,
        detections: list[dict[str, torch.Tensor]],
        flipped_logits: torch.Tensor,
        flipped_detections: list[dict[str, torch.Tensor]],
    ) -> tuple[torch.Tensor, list[dict[str, torch.Tensor]]]:
        """detect() outputs of images and of their flipped scans merged into the images' coordinates, with the
        cascade's own NMS threshold and detection limit (flip_inference.merge_flipped)."""
        return merge_flipped(
            semantic_logits, detections, flipped_logits, flipped_detections,
            self.roi_heads.nms_thresh, self.roi_heads.detections_per_image,
        )

    def _losses(self, dense, image_size: tuple[int, int], targets: Sequence[TrainingTarget] | None):
        batch = dense.semantic_logits.shape[0]
        if targets is None:
            raise ValueError("training mode needs targets (one TrainingTarget per image); call model.eval() to predict")
        if len(targets) != batch:
            raise ValueError(f"{len(targets)} targets for a batch of {batch} images")
        for i, target in enumerate(targets):
            if tuple(target.semantic.shape) != image_size:
                raise ValueError(f"target {i}: semantic labels {tuple(target.semantic.shape)} but images {image_size}")
        device = dense.semantic_logits.device
        semantic = torch.stack([t.semantic for t in targets]).to(device)
        instances = [
            {k: v.to(device) for k, v in t.instance_targets().items()} for t in targets
        ]
        generators = None
        if self.per_triplet:
            unseeded = [i for i, t in enumerate(targets) if t.draw_seed is None]
            if unseeded:
                raise ValueError(f"image-wise training (per_triplet) needs every target's draw_seed; targets "
                                 f"{unseeded} have none")
            generators = [torch.Generator().manual_seed(int(t.draw_seed)) for t in targets]
        losses = {
            "loss_semantic": self.semantic_loss_weight
            * semantic_ohem_loss(dense.semantic_logits, semantic, top_fraction=self.semantic_ohem_fraction,
                                 per_image=self.per_triplet)
        }
        proposals, rpn_losses = self.rpn(dense.pyramid, image_size, instances, generators)
        losses.update(rpn_losses)
        losses.update(
            self.roi_heads(dense.pyramid, proposals, dense.semantic_feature, image_size, instances, generators)
        )
        return losses

    def fusion_result(
        self, semantic_logits: torch.Tensor, detection: dict[str, torch.Tensor], ranges: torch.Tensor | None = None
    ) -> PanopticFusionResult:
        """The panoptic fusion of one image's semantic logits (T + S, h, w) and detections (from detect());
        ranges (h, w) where the fusion gates masks by range (PanopticFusion.range_gate)."""
        return self.fusion(
            semantic_logits.float(),
            detection["boxes"].float(),
            detection["scores"].float(),
            detection["labels"],
            detection["mask_logits"].float(),
            ranges,
        )

    def panoptic_prediction(
        self, semantic_logits: torch.Tensor, detection: dict[str, torch.Tensor], ranges: torch.Tensor | None = None
    ) -> PanopticPrediction:
        """fusion_result() as the PanopticPrediction forward() returns."""
        fused = self.fusion_result(semantic_logits, detection, ranges)
        return PanopticPrediction(
            semantic=fused.semantic,
            instance=fused.instance,
            instance_class=fused.instance_classes,
            instance_score=fused.instance_scores.float(),
        )


def build_efficientlpt(
    config: ModelConfig, normalisation: Normalisation, *, generator: torch.Generator | None = None
) -> EfficientLPT:
    """The network of `config`, randomly initialised (seed torch first for a reproducible init).

    normalisation: its range mean / std (channel 0) let the PCM recover metres from the normalised range.
    generator: RNG of the RPN and cascade samplers (the global torch RNG when None).
    The classes are those of config.label_space: a semantic channel per class but void, a box class per thing.
    """
    space = label_space_named(config.label_space)
    num_things, num_stuff = len(space.thing_classes), len(space.stuff_classes)
    dense = efficientlpt_dense(
        normalisation.range_mean,
        normalisation.range_std,
        num_classes=num_things + num_stuff,
        width_multiplier=config.backbone.width_multiplier,
        depth_multiplier=config.backbone.depth_multiplier,
        fpn_channels=config.fpn_channels,
        head_channels=config.semantic_head.channels,
        proximity=config.backbone.proximity,
        range_guided=config.semantic_head.range_guided,
    )
    anchors = AnchorGenerator(config.anchors.strides, config.anchors.scales, config.anchors.ratios)
    r = config.rpn
    rpn = RegionProposalNetwork(
        RPNHead(config.fpn_channels, anchors.num_anchors_per_location, r.feat_channels),
        anchors,
        box_coder=BoxCoder(),
        matcher=MaxIoUMatcher(r.pos_iou_thresh, r.neg_iou_thresh, r.min_pos_iou),
        sampler=RandomSampler(r.batch_size_per_image, r.positive_fraction),
        pre_nms_top_n_train=r.pre_nms_top_n_train,
        post_nms_top_n_train=r.post_nms_top_n_train,
        pre_nms_top_n_test=r.pre_nms_top_n_test,
        post_nms_top_n_test=r.post_nms_top_n_test,
        nms_thresh=r.nms_thresh,
        min_size=r.min_size,
        smooth_l1_beta=r.smooth_l1_beta,
        generator=generator,
    )
    h = config.htc
    roi_heads = build_htc(
        in_channels=config.fpn_channels,
        num_classes=num_things,
        semantic_channels=dense.semantic_feature_channels if h.semantic_feedback else None,
        semantic_stride=config.anchors.strides[0],
        strides=config.anchors.strides,
        finest_scale=config.roi.finest_scale,
        box_roi_size=config.roi.box_size,
        mask_roi_size=config.roi.mask_size,
        sampling_ratio=config.roi.sampling_ratio,
        fc_channels=h.fc_channels,
        mask_channels=h.mask_channels,
        num_mask_convs=h.num_mask_convs,
        stage_iou_thresholds=h.stage_iou_thresholds,
        stage_stds=h.stage_stds,
        stage_loss_weights=h.stage_loss_weights,
        rois_per_image=h.rois_per_image,
        positive_fraction=h.positive_fraction,
        score_thresh=h.score_thresh,
        nms_thresh=h.nms_thresh,
        detections_per_image=h.detections_per_image,
        generator=generator,
    )
    f = config.fusion
    fusion = PanopticFusion(
        num_thing_classes=num_things,
        num_stuff_classes=num_stuff,
        score_thresh=f.score_thresh,
        overlap_thresh=f.overlap_thresh,
        min_stuff_area=f.min_stuff_area,
        reference_size=(f.reference_height, f.reference_width),
        mask_thresh=f.mask_thresh,
        confine_to_box=f.confine_to_box,
    )
    return EfficientLPT(
        dense,
        rpn,
        roi_heads,
        fusion,
        config,
        normalisation,
        semantic_ohem_fraction=config.semantic_head.ohem_fraction,
        semantic_loss_weight=config.semantic_head.loss_weight,
    )
