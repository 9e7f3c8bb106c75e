"""The composed EfficientLPT: configs, normalisation, preprocessing, targets, training samples, shapes at every
level (lite; B5 as a slow test), gradients from every loss, output invariants, determinism, and learning (a lite
network overfits one synthetic triplet)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lptpipe.errors import ConfigError
from lptpipe.geometry.accumulate import MemberScan, merge_scans
from lptpipe.geometry.projection import ProjectionParams, project_points
from lptpipe.inference.oracle import oracle_panoptic, oracle_rng
from lptpipe.model.config import (
    AnchorConfig,
    BackboneConfig,
    ModelConfig,
    load_model_config,
    model_config_names,
)
from lptpipe.model.efficientlpt import EfficientLPT, PanopticPrediction, build_efficientlpt
from lptpipe.model.normalisation import Normalisation, NormalisationStatistics, normalisation_from_images
from lptpipe.model.preprocess import (
    labels_to_native,
    nearest_indices,
    prepare_image,
    resize_labels,
    resize_panoptic,
)
from lptpipe.model.semantic_loss import IGNORE_LABEL
from lptpipe.model.targets import TrainingTarget, build_target, fill_mask_gaps
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.taxonomy import load_taxonomy
from lptpipe.training.sample import triplet_sample

LITE = "efficientlpt-lite"
CAR, PEDESTRIAN = 4, 7  # challenge ids
MIN_INSTANCE_PIXELS = 20  # at the lite input size: the instances the overfit test must recover


def project_params() -> ProjectionParams:
    return ProjectionParams.from_mapping(load_stage_defaults()["project"])


@pytest.fixture(scope="module")
def scene(mini_reader):
    return mini_reader.scene("scene-0103")


@pytest.fixture(scope="module")
def samples(scene) -> list[tuple[np.ndarray, object]]:
    """(image, panoptic) of every keyframe of one mini scene, native size."""
    params = project_params()
    return [triplet_sample(scene, t, params) for t in range(len(scene.keyframes))]


@pytest.fixture(scope="module")
def normalisation(samples) -> Normalisation:
    return normalisation_from_images([image for image, _ in samples])


def lite_model(normalisation: Normalisation, seed: int = 0) -> EfficientLPT:
    torch.manual_seed(seed)
    return build_efficientlpt(load_model_config(LITE), normalisation, generator=torch.Generator().manual_seed(seed))


def network_sample(sample, size: tuple[int, int]) -> tuple[np.ndarray, TrainingTarget]:
    """The native image and its training target at `size`."""
    image, panoptic = sample
    return image, build_target(*resize_panoptic(panoptic, size))


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# Configs -----------------------------------------------------------------------------------------------------


def test_named_configs_load_round_trip_and_carry_the_paper_constants() -> None:
    assert set(model_config_names()) >= {"efficientlpt-b5", LITE}
    b5 = load_model_config("efficientlpt-b5")
    assert b5.name == "efficientlpt-b5" and b5.input_size == (256, 4096)
    assert (b5.backbone.width_multiplier, b5.backbone.depth_multiplier, b5.backbone.proximity) == (1.6, 2.2, True)
    assert b5.fpn_channels == 256 and b5.semantic_head.channels == 128
    assert (b5.anchors.scales, b5.anchors.ratios, b5.anchors.strides) == ((8.0,), (0.5, 1.0, 2.0), (4, 8, 16, 32))
    r = b5.rpn
    assert (r.pre_nms_top_n_train, r.post_nms_top_n_train, r.pre_nms_top_n_test, r.post_nms_top_n_test) == (
        2000, 2000, 1000, 1000)
    assert (r.nms_thresh, r.pos_iou_thresh, r.neg_iou_thresh, r.batch_size_per_image) == (0.7, 0.7, 0.3, 256)
    assert math.isclose(r.smooth_l1_beta, 1 / 9)
    assert (b5.roi.box_size, b5.roi.mask_size, b5.roi.finest_scale) == (7, 14, 56.0)
    h = b5.htc
    assert h.stage_iou_thresholds == (0.5, 0.6, 0.7) and h.stage_loss_weights == (1.0, 0.5, 0.25)
    assert (h.rois_per_image, h.positive_fraction, h.fc_channels, h.mask_channels) == (512, 0.25, 1024, 256)
    assert h.stage_stds[2] == (0.033, 0.033, 0.067, 0.067) and h.semantic_feedback
    f = b5.fusion
    assert (f.score_thresh, f.overlap_thresh, f.min_stuff_area, f.reference_height, f.reference_width) == (
        0.0, 0.1, 4096.0, 256, 4096)
    assert b5 == ModelConfig("efficientlpt-b5", 256, 4096)  # the dataclass defaults are the paper's
    for name in model_config_names():
        config = load_model_config(name)
        assert config.name == name
        assert ModelConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    lite = load_model_config(LITE)
    assert lite.input_size == (64, 1024) and lite.htc.num_stages == 3


def test_config_by_path_and_clear_errors(tmp_path: Path) -> None:
    text = (Path(__file__).parents[1] / "manifests" / "models" / f"{LITE}.toml").read_text()
    path = tmp_path / "mine.toml"
    path.write_text(text.replace('name = "efficientlpt-lite"', 'name = "mine"'))
    assert load_model_config(path).name == "mine"
    assert load_model_config(str(path)) == load_model_config(path)

    path.write_text(text.replace("fpn_channels = 64", "fpn_channels = 64\nfpn_width = 3"))
    with pytest.raises(ConfigError, match=r"mine.toml.*unknown field\(s\) fpn_width"):
        load_model_config(path)
    path.write_text(text.replace("finest_scale = 14.0\n", ""))
    with pytest.raises(ConfigError, match=r"\[roi\]: missing field\(s\) finest_scale"):
        load_model_config(path)
    path.write_text(text.replace("box_size = 7", 'box_size = "7"'))
    with pytest.raises(ConfigError, match=r"roi\.box_size: expected an integer"):
        load_model_config(path)
    path.write_text(text.replace("stage_loss_weights = [1.0, 0.5, 0.25]", "stage_loss_weights = [1.0, 0.5]"))
    with pytest.raises(ConfigError, match="one entry per stage"):
        load_model_config(path)
    with pytest.raises(ConfigError, match=r"unknown model config 'efficientlpt-b9'.*efficientlpt-b5"):
        load_model_config("efficientlpt-b9")
    with pytest.raises(ConfigError, match="not found"):
        load_model_config(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="strides must be the feature strides"):
        AnchorConfig(strides=(8, 16, 32, 64))
    with pytest.raises(ConfigError, match="width_multiplier must be positive"):
        BackboneConfig(width_multiplier=0.0)


# Normalisation and preprocessing -------------------------------------------------------------------------------


def test_normalisation_statistics_over_valid_pixels_only(samples) -> None:
    images = [image for image, _ in samples[:3]]
    norm = normalisation_from_images(images)
    valid = np.concatenate([im[:, im[0] >= 0] for im in images], axis=1).astype(np.float64)
    np.testing.assert_allclose(norm.mean, valid.mean(axis=1), rtol=1e-9)
    np.testing.assert_allclose(norm.std, valid.std(axis=1), rtol=1e-6)
    assert norm.range_mean > 1.0  # the -1 of empty pixels is not averaged in
    # Grouping does not matter, and the dict form round-trips.
    stats = NormalisationStatistics()
    for image in reversed(images):
        stats.add(image)
    np.testing.assert_allclose(stats.compute().mean, norm.mean, rtol=1e-12)
    assert Normalisation.from_dict(json.loads(json.dumps(norm.to_dict()))) == norm
    with pytest.raises(ConfigError, match="stds positive"):
        Normalisation((0, 0, 0, 0, 0), (1, 1, 0, 1, 1))
    with pytest.raises(ConfigError, match="5 means"):
        Normalisation((0, 0), (1, 1))
    with pytest.raises(ConfigError, match="exactly the fields"):
        Normalisation.from_dict({"mean": [0] * 5})


def test_prepare_image_normalises_valid_pixels_and_zeroes_empty_ones() -> None:
    norm = Normalisation((10.0, 20.0, 0.0, 1.0, -1.0), (5.0, 10.0, 2.0, 4.0, 0.5))
    image = np.zeros((5, 4, 8), dtype=np.float32)
    image[0] = -1.0  # empty
    image[:, 1, 2] = [15.0, 40.0, 2.0, 5.0, -2.0]
    out = prepare_image(image, norm, (4, 8))
    assert out.dtype == torch.float32 and out.shape == (5, 4, 8)
    torch.testing.assert_close(out[:, 1, 2], torch.tensor([1.0, 2.0, 1.0, 1.0, -2.0]))
    assert int((out != 0).any(0).sum()) == 1
    # A uniform valid image stays uniform through the bilinear resize, up or down.
    flat = np.stack([np.full((6, 10), v, np.float32) for v in (20.0, 30.0, 2.0, 3.0, 0.0)])
    for size in ((3, 5), (12, 40), (7, 13)):
        resized = prepare_image(flat, norm, size)
        assert resized.shape == (5, *size)
        torch.testing.assert_close(resized, resized[:, :1, :1].expand(5, *size).contiguous())
    # Bilinear, align_corners=False: halving averages 2 x 2 blocks.
    ramp = np.stack([np.arange(8, dtype=np.float32).reshape(2, 4) + 10] * 5)
    halved = prepare_image(ramp, Normalisation((0,) * 5, (1,) * 5), (1, 2))
    torch.testing.assert_close(halved[0], torch.tensor([[12.5, 14.5]]))
    with pytest.raises(ValueError, match="not finite"):
        bad = flat.copy()
        bad[1, 0, 0] = np.nan
        prepare_image(bad, norm, (6, 10))
    with pytest.raises(ValueError, match=r"\(5, H, W\)"):
        prepare_image(flat[:4], norm, (6, 10))


def test_label_resizing_is_nearest_at_pixel_centres_and_inverts_integer_upsampling() -> None:
    np.testing.assert_array_equal(nearest_indices(4, 2), [1, 3])  # centres 1 and 3 of 0..3
    np.testing.assert_array_equal(nearest_indices(2, 4), [0, 0, 1, 1])
    np.testing.assert_array_equal(nearest_indices(3, 2), [0, 2])
    labels = np.arange(32, dtype=np.uint16).reshape(4, 8)
    small = resize_labels(labels, (2, 4))
    assert small.dtype == np.uint16
    np.testing.assert_array_equal(small, labels[1::2, 1::2])
    rng = np.random.default_rng(0)
    coarse = rng.integers(0, 17, (16, 64)).astype(np.uint8)
    native = labels_to_native(coarse, (64, 256))
    np.testing.assert_array_equal(native, np.repeat(np.repeat(coarse, 4, 0), 4, 1))
    np.testing.assert_array_equal(resize_labels(native, (16, 64)), coarse)
    stacked = resize_labels(np.stack([labels, labels + 1]), (2, 4))
    np.testing.assert_array_equal(stacked[1], small + 1)
    with pytest.raises(ValueError, match="integer dtype"):
        resize_labels(labels.astype(np.float32), (2, 4))


def test_shrinking_with_a_valid_mask_prefers_labelled_pixels_of_each_footprint() -> None:
    semantic = np.zeros((4, 6), dtype=np.uint8)
    instance = np.zeros((4, 6), dtype=np.uint16)
    semantic[0, 0], instance[0, 0] = CAR, 3  # block (0, 0): only its far corner is labelled
    semantic[1, 3] = 11  # block (0, 1): its nearest pixel (1, 3) is labelled and wins over (0, 2)
    semantic[0, 2], instance[0, 2] = PEDESTRIAN, 1
    semantic[2:4, 4:6] = 13  # block (1, 2): all labelled; the nearest pixel (3, 5) wins
    semantic[3, 5] = 14
    labelled = semantic > 0
    small_semantic = resize_labels(semantic, (2, 3), valid=labelled)
    small_instance = resize_labels(instance, (2, 3), valid=labelled)
    np.testing.assert_array_equal(small_semantic, [[CAR, 11, 0], [0, 0, 14]])
    np.testing.assert_array_equal(small_instance, [[3, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(resize_labels(semantic, (2, 3)), semantic[1::2, 1::2])  # plain nearest
    # Growing reads one pixel per footprint: valid changes nothing.
    np.testing.assert_array_equal(resize_labels(semantic, (8, 12), valid=labelled), resize_labels(semantic, (8, 12)))
    with pytest.raises(ValueError, match=r"valid must be \(4, 6\)"):
        resize_labels(semantic, (2, 3), valid=labelled[:2])


def test_shrinking_a_real_triplet_keeps_a_label_wherever_its_block_has_one(samples) -> None:
    _, panoptic = samples[2]
    labelled = panoptic.semantic > 0
    h, w = labelled.shape[0] // 2, labelled.shape[1] // 2
    small = resize_labels(panoptic.semantic, (h, w), valid=labelled)
    any_in_block = labelled.reshape(h, 2, w, 2).any(axis=(1, 3))
    np.testing.assert_array_equal(small > 0, any_in_block)
    assert (small > 0).mean() > 1.5 * (resize_labels(panoptic.semantic, (h, w)) > 0).mean()
    # Each output label is one of its block's labels.
    blocks = panoptic.semantic.reshape(h, 2, w, 2).transpose(0, 2, 1, 3).reshape(h, w, 4)
    assert (blocks == small[..., None]).any(axis=-1).all()
    # resize_panoptic reads the same pixel for both maps: every thing pixel keeps its instance.
    semantic, instance = resize_panoptic(panoptic, (h, w))
    np.testing.assert_array_equal(semantic, small)
    thing = (semantic >= 1) & (semantic <= 10)
    np.testing.assert_array_equal(thing, instance > 0)
    build_target(semantic, instance)  # one class per instance, or it raises


# Targets and samples ---------------------------------------------------------------------------------------------


def test_build_target_maps_classes_and_makes_tight_boxes() -> None:
    semantic = np.zeros((4, 6), dtype=np.uint8)
    instance = np.zeros((4, 6), dtype=np.uint16)
    semantic[0, :] = 11  # driveable surface
    semantic[1:3, 1:3] = CAR
    instance[1:3, 1:3] = 5
    semantic[3, 4] = PEDESTRIAN
    instance[3, 4] = 2
    semantic[2, 5] = 16  # vegetation; (3, 0) stays void
    target = build_target(semantic, instance)
    assert target.semantic.dtype == torch.int64
    assert target.semantic[0, 0] == 10 and target.semantic[2, 5] == 15 and target.semantic[1, 1] == CAR - 1
    assert target.semantic[3, 0] == IGNORE_LABEL and target.semantic[3, 4] == PEDESTRIAN - 1
    assert target.labels.tolist() == [PEDESTRIAN - 1, CAR - 1]  # ascending id: 2, then 5
    assert target.boxes.tolist() == [[4, 3, 5, 4], [1, 1, 3, 3]]
    assert target.boxes.dtype == torch.float32 and target.masks.dtype == torch.bool
    assert target.masks.shape == (2, 4, 6)
    assert target.masks[1].sum() == 4 and bool(target.masks[0, 3, 4])
    empty = build_target(semantic * 0 + 11, instance * 0)
    assert empty.boxes.shape == (0, 4) and empty.masks.shape == (0, 4, 6) and empty.num_instances == 0
    mixed = semantic.copy()
    mixed[1, 1] = PEDESTRIAN
    with pytest.raises(ValueError, match="instance 5 covers pixels of several classes"):
        build_target(mixed, instance)
    stuff = semantic.copy()
    stuff[instance == 2] = 13
    with pytest.raises(ValueError, match="instance 2 has class 13, not a thing class"):
        build_target(stuff, instance)


def test_mask_gaps_between_pixels_of_one_instance_are_filled() -> None:
    semantic = np.zeros((5, 5), dtype=np.uint8)
    instance = np.zeros((5, 5), dtype=np.uint16)
    semantic[[0, 2, 4], 1:4] = CAR  # a comb: rows 1 and 3 hold no point
    instance[[0, 2, 4], 1:4] = 6
    semantic[3, 2] = 11  # a road pixel between two car rows stays road
    semantic[2, 0] = 11
    target = build_target(semantic, instance)
    mask = target.masks[0].numpy()
    expected = np.zeros((5, 5), dtype=bool)
    expected[:, 1:4] = True
    expected[3, 2] = False
    np.testing.assert_array_equal(mask, expected)
    assert target.boxes.tolist() == [[1, 0, 4, 5]]
    assert (target.semantic[[1, 3]][:, 1:4] == IGNORE_LABEL).sum() == 5  # the semantic target still ignores them
    raw = build_target(semantic, instance, mask_gap=0)
    assert int(raw.masks[0].sum()) == 9
    np.testing.assert_array_equal(fill_mask_gaps(semantic, instance.astype(np.int64)) == 6, expected)


class _Context:
    """The part of a StageContext that the infer stage's triplet reader uses."""

    def __init__(self, resources, scene: str, work: Path) -> None:
        self.resources, self.scene, self.work = resources, scene, work

    def upstream_path(self, name: str) -> Path:
        return self.work / self.scene / f"{name}.parquet"


def test_triplet_sample_is_what_the_infer_stage_feeds_a_backend(mini_root: Path, mini_reader, tmp_path) -> None:
    # One code path: the pipeline's accumulate + project and the oracle give the same image and labels.
    from lptpipe.pipeline.run_config import RunSettings
    from lptpipe.workdir import execute
    from lptpipe_stages import infer
    from lptpipe_stages.resources import PipelineResources

    name = "scene-0103"
    settings = RunSettings(dataroot=str(mini_root), version="v1.0-mini", scenes=(name,),
                           overrides=("infer.backend=oracle",))
    result = execute(tmp_path, settings, only_stage=None, show_progress=False, from_stage=None)
    assert result.ok
    resources = PipelineResources(str(mini_root), "v1.0-mini")
    scene = mini_reader.scene(name)
    params = project_params()
    for item in infer._triplets(_Context(resources, name, tmp_path), needs_gt=True):
        image, panoptic = triplet_sample(scene, item.triplet, params)
        np.testing.assert_array_equal(image, item.image)
        oracle = oracle_panoptic(item.pixel_point, item.ground_truth, oracle_rng(0, name, item.triplet))
        np.testing.assert_array_equal(panoptic.semantic, oracle.semantic)
        np.testing.assert_array_equal(panoptic.instance, oracle.instance)
        np.testing.assert_array_equal(panoptic.instance_class, oracle.instance_class)


def test_triplet_sample_merges_past_scans_and_labels_kept_points(scene) -> None:
    params = project_params()
    image, panoptic = triplet_sample(scene, 2, params, rng=np.random.default_rng(7))
    assert image.shape == (5, params.height, params.width) and image.dtype == np.float32
    panoptic.validate()
    members = [scene.keyframes[i] for i in (0, 1, 2)]
    clouds = [s.load_points() for s in members]
    triplet = merge_scans([MemberScan(c.points, c.valid, s.sensor_to_ego, s.ego_to_global)
                           for c, s in zip(clouds, members, strict=True)])
    projection = project_points(np.concatenate((triplet.xyz, triplet.intensity[:, None]), 1), triplet.valid, params)
    np.testing.assert_array_equal(image, projection.image)
    kept = projection.pixel_point >= 0
    gt = np.concatenate([s.load_panoptic() for s in members])[projection.pixel_point[kept]]
    np.testing.assert_array_equal(panoptic.semantic[kept], load_taxonomy().to_challenge(gt))
    assert (panoptic.semantic[~kept] == 0).all()
    # Pixels from all three member scans are present.
    assert set(np.unique(triplet.member[projection.pixel_point[kept]])) == {0, 1, 2}
    with pytest.raises(IndexError, match="no keyframe 9"):
        triplet_sample(scene, 9, params)


# The composed network ---------------------------------------------------------------------------------------------


def test_lite_shapes_at_every_level(samples, normalisation) -> None:
    model = lite_model(normalisation).eval()
    config = model.config
    images = torch.stack([prepare_image(image, normalisation, config.input_size) for image, _ in samples[:2]])
    assert images.shape == (2, 5, 64, 1024)
    with torch.no_grad():
        dense = model.dense(images)
        proposals, losses = model.rpn(dense.pyramid, config.input_size)
        detections = model.roi_heads(dense.pyramid, proposals, dense.semantic_feature, config.input_size)
        predictions = model(images)
    assert {k: tuple(v.shape) for k, v in dense.pyramid.items()} == {
        "p4": (2, 64, 16, 256), "p8": (2, 64, 8, 128), "p16": (2, 64, 4, 64), "p32": (2, 64, 2, 32)}
    assert {k: tuple(v.shape) for k, v in dense.range_features.items()} == {
        "r4": (2, 8, 16, 256), "r8": (2, 8, 8, 128), "r16": (2, 16, 4, 64), "r32": (2, 128, 2, 32)}
    assert dense.semantic_logits.shape == (2, 16, 64, 1024)
    assert dense.semantic_feature.shape == (2, 128, 16, 256)
    assert losses == {} and all(p.shape[1] == 4 and 0 < p.shape[0] <= 300 for p in proposals)
    for detection in detections:
        d = detection["boxes"].shape[0]
        assert 0 < d <= 100
        assert detection["mask_logits"].shape == (d, 14, 14) and detection["labels"].max() < 10
    assert len(predictions) == 2
    for p in predictions:
        assert isinstance(p, PanopticPrediction)
        assert p.semantic.shape == p.instance.shape == (64, 1024)
        assert p.semantic.dtype == p.instance.dtype == p.instance_class.dtype == torch.int64
        assert p.instance_score.dtype == torch.float32
    assert 3.5e6 < count(model) < 5e6  # the lite TOML says "about 4.2 M"


def check_prediction_invariants(p: PanopticPrediction) -> None:
    k = p.num_instances
    assert p.instance_class.shape == p.instance_score.shape == (k,)
    ids = torch.unique(p.instance)
    assert ids.tolist() == list(range(0 if bool((p.instance == 0).any()) else 1, k + 1))  # compact 1..K
    thing = (p.semantic >= 1) & (p.semantic <= 10)
    assert torch.equal(thing, p.instance > 0)  # every thing pixel is in an instance, no stuff or void pixel is
    assert bool(((p.instance_class >= 1) & (p.instance_class <= 10)).all())
    if k:
        assert torch.equal(p.semantic[p.instance > 0], p.instance_class[p.instance[p.instance > 0] - 1])
    assert bool(((p.semantic == 0) | (p.semantic <= 16)).all())
    assert bool((p.instance[p.semantic == 0] == 0).all()) and bool((p.instance[p.semantic >= 11] == 0).all())
    assert bool((p.instance_score[:-1] >= p.instance_score[1:]).all())  # best score first


def test_output_invariants_and_eval_determinism(samples, normalisation) -> None:
    model = lite_model(normalisation, seed=3).eval()
    images = torch.stack([prepare_image(image, normalisation, model.input_size) for image, _ in samples[-2:]])
    with torch.no_grad():
        first = model(images)
        second = model(images)
    assert sum(p.num_instances for p in first) > 0  # a random network still claims instances (score 0.0)
    for a, b in zip(first, second, strict=True):
        check_prediction_invariants(a)
        for field in ("semantic", "instance", "instance_class", "instance_score"):
            assert torch.equal(getattr(a, field), getattr(b, field))


def test_every_parameter_gets_a_gradient_from_the_training_losses(samples, normalisation) -> None:
    model = lite_model(normalisation).train()
    size = model.input_size
    batch = [network_sample(s, size) for s in samples[2:4]]
    assert all(t.num_instances > 0 for _, t in batch)
    images = torch.stack([prepare_image(image, normalisation, size) for image, _ in batch])
    losses = model(images, [t for _, t in batch])
    assert set(losses) == {"loss_semantic", "loss_rpn_cls", "loss_rpn_box"} | {
        f"loss_s{s}_{kind}" for s in (1, 2, 3) for kind in ("cls", "box", "mask")}
    values = {k: float(v.detach()) for k, v in losses.items()}
    assert all(math.isfinite(v) and v > 0 for v in values.values()), values
    sum(losses.values()).backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not bool((p.grad != 0).any())]
    assert missing == []
    with pytest.raises(ValueError, match="training mode needs targets"):
        model(images)
    with pytest.raises(ValueError, match="2 targets for a batch of 1"):
        model(images[:1], [t for _, t in batch])
    with pytest.raises(ValueError, match=r"expected images \(B, 5, h, w\)"):
        model(images[:, :4])


# B5 ---------------------------------------------------------------------------------------------------------------

B5_SCRIPT = """
import json, time
import torch


def peak_gb():  # VmHWM: getrusage's ru_maxrss would carry pytest's own peak over fork + exec
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:")) / 2**20

from lptpipe.model.config import load_model_config
from lptpipe.model.efficientlpt import build_efficientlpt
from lptpipe.model.normalisation import Normalisation
torch.manual_seed(0)
config = load_model_config("efficientlpt-b5")
model = build_efficientlpt(config, Normalisation((12.0, 20.0, 0.0, 0.0, -1.0), (12.0, 20.0, 10.0, 12.0, 2.0)))
image = torch.randn(1, 5, 256, 4096, generator=torch.Generator().manual_seed(6))
# BatchNorm statistics of this image: a random B5 with its initial running statistics blows its activations up
# to ~1e6 in eval mode, and the RPN then decodes no box of positive size.
norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
for m in norms:
    m.momentum = 1.0
with torch.no_grad():
    model.train().dense(image)
for m in norms:
    m.momentum = 0.1
model.eval()
start = time.perf_counter()
with torch.no_grad():
    dense = model.dense(image)
    proposals, _ = model.rpn(dense.pyramid, config.input_size)
    detections = model.roi_heads(dense.pyramid, proposals, dense.semantic_feature, config.input_size)
    prediction = model.panoptic_prediction(dense.semantic_logits[0], detections[0])
seconds = time.perf_counter() - start
shapes = {k: list(v.shape) for k, v in {**dense.pyramid, **dense.range_features}.items()}
shapes["logits"] = list(dense.semantic_logits.shape)
shapes["feature"] = list(dense.semantic_feature.shape)
shapes["semantic"] = list(prediction.semantic.shape)
print(json.dumps({
    "seconds": seconds,
    "peak_gb": peak_gb(),
    "parameters": sum(p.numel() for p in model.parameters()),
    "proposals": proposals[0].shape[0],
    "detections": detections[0]["boxes"].shape[0],
    "mask_logits": list(detections[0]["mask_logits"].shape),
    "instances": prediction.num_instances,
    "shapes": shapes,
}))
"""


@pytest.mark.slow
def test_b5_full_forward_at_256_by_4096() -> None:
    # A fresh interpreter, so the peak memory is this forward's (the B5 backbone count is checked in
    # test_model_efficientnet.py).
    run = subprocess.run([sys.executable, "-c", B5_SCRIPT], capture_output=True, text=True, check=True)
    report = json.loads(run.stdout.strip().splitlines()[-1])
    print(f"B5 full forward 1x5x256x4096: {report['seconds']:.1f} s, peak RSS {report['peak_gb']:.2f} GB, "
          f"{report['parameters'] / 1e6:.1f} M parameters")
    assert report["shapes"] == {
        "p4": [1, 256, 64, 1024], "p8": [1, 256, 32, 512], "p16": [1, 256, 16, 256], "p32": [1, 256, 8, 128],
        "r4": [1, 8, 64, 1024], "r8": [1, 8, 32, 512], "r16": [1, 16, 16, 256], "r32": [1, 128, 8, 128],
        "logits": [1, 16, 256, 4096], "feature": [1, 512, 64, 1024], "semantic": [256, 4096],
    }
    assert 0 < report["proposals"] <= 1000 and 0 < report["detections"] <= 100
    assert report["mask_logits"] == [report["detections"], 28, 28]
    assert 78e6 < report["parameters"] < 81e6
    assert report["peak_gb"] < 8.0


# Learning (issue 4) ---------------------------------------------------------------------------------------------------


def mean_iou(predicted: torch.Tensor, target: torch.Tensor) -> tuple[float, dict[int, float]]:
    """Mean IoU over the classes present in the target, ignored pixels left out; and the per-class IoUs."""
    valid = target != IGNORE_LABEL
    ious = {}
    for c in torch.unique(target[valid]).tolist():
        p, t = (predicted == c) & valid, target == c
        ious[c] = float((p & t).sum()) / float((p | t).sum())
    return float(np.mean(list(ious.values()))), ious


def semantic_bound(target: torch.Tensor, steps: int = 300) -> tuple[float, dict[int, float]]:
    """The mIoU the semantic head's output form can reach at all: the best free stride-4 logit map, bilinearly
    upsampled as the head upsamples its logits, fitted to the target alone."""
    size = tuple(target.shape)
    free = torch.zeros(1, 16, -(-size[0] // 4), -(-size[1] // 4), requires_grad=True)
    optimiser = torch.optim.Adam([free], lr=0.5)
    for _ in range(steps):
        logits = torch.nn.functional.interpolate(free, size=size, mode="bilinear", align_corners=False)
        loss = torch.nn.functional.cross_entropy(logits, target[None], ignore_index=IGNORE_LABEL)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return mean_iou(logits.detach()[0].argmax(0), target)


def qualifying(target: TrainingTarget, labelled: torch.Tensor, challenge_class: int) -> list[int]:
    """Ground-truth instances of a class with MIN_INSTANCE_PIXELS labelled pixels that do not straddle the
    image seam (directly behind the car an object is cut in two and its tight box spans the whole width)."""
    width = target.masks.shape[-1]
    return [
        k for k in range(target.num_instances)
        if int(target.labels[k]) == challenge_class - 1
        and int((target.masks[k] & labelled).sum()) >= MIN_INSTANCE_PIXELS
        and float(target.boxes[k, 2] - target.boxes[k, 0]) <= width / 2
    ]


def best_instance_iou(prediction: PanopticPrediction, mask: torch.Tensor, labelled: torch.Tensor, cls: int) -> float:
    """Best IoU, over labelled pixels (void pixels count for neither, as in PQ), of a predicted instance of
    challenge class cls with the ground-truth mask."""
    mask = mask & labelled
    best = 0.0
    for j in torch.nonzero(prediction.instance_class == cls).flatten().tolist():
        predicted = (prediction.instance == j + 1) & labelled
        best = max(best, float((predicted & mask).sum()) / float((predicted | mask).sum()))
    return best


OVERFIT_STEPS = 200


@pytest.mark.slow
def test_lite_overfits_one_synthetic_triplet(scene, samples) -> None:
    # The full triplet (3 merged scans) of the keyframe with the most cars and pedestrians large enough to count.
    size = load_model_config(LITE).input_size
    candidates = []
    for t in range(2, len(samples)):
        image, target = network_sample(samples[t], size)
        labelled = target.semantic != IGNORE_LABEL
        cars, pedestrians = qualifying(target, labelled, CAR), qualifying(target, labelled, PEDESTRIAN)
        candidates.append((min(len(cars), 1) + min(len(pedestrians), 1), len(cars) + len(pedestrians), -t))
    t = -max(candidates)[2]
    image, target = network_sample(samples[t], size)
    labelled = target.semantic != IGNORE_LABEL
    cars, pedestrians = qualifying(target, labelled, CAR), qualifying(target, labelled, PEDESTRIAN)
    assert cars and pedestrians

    normalisation = normalisation_from_images([image])
    model = lite_model(normalisation).train()
    images = prepare_image(image, normalisation, size)[None]
    optimiser = torch.optim.AdamW(model.parameters(), lr=4e-3, weight_decay=0.0)
    warmup = 20

    def factor(step: int) -> float:  # linear warm-up from 0.1, then cosine down to 0.05
        if step < warmup:
            return 0.1 + 0.9 * step / warmup
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * (step - warmup) / (OVERFIT_STEPS - warmup)))

    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, factor)
    first = None
    for _ in range(OVERFIT_STEPS):
        losses = model(images, [target])
        loss = sum(losses.values())
        first = float(loss.detach()) if first is None else first
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    with torch.no_grad():
        for _ in range(5):  # BatchNorm running statistics of the final weights (momentum 0.1 lags them)
            model.dense(images)
    model.eval()
    with torch.no_grad():
        dense = model.dense(images)
        proposals, _ = model.rpn(dense.pyramid, size)
        detections = model.roi_heads(dense.pyramid, proposals, dense.semantic_feature, size)[0]
        prediction = model(images)[0]
    check_prediction_invariants(prediction)

    # Semantics: the stride-4 logits, bilinearly upsampled, cannot draw what is finer than 4 px; on this triplet
    # the best any network could do is about 0.84 mIoU (pedestrians about 0.4: a walking pedestrian seen by
    # three scans is interleaved with the background row by row). Require 85 % of that.
    miou, ious = mean_iou(dense.semantic_logits[0].argmax(0), target.semantic)
    bound, bound_ious = semantic_bound(target.semantic)
    print(f"keyframe {t}: loss {first:.2f} -> {float(loss.detach()):.2f}; mIoU {miou:.3f} of a possible {bound:.3f}")
    assert float(loss.detach()) < 0.3 * first
    assert miou >= 0.85 * bound, (ious, bound_ious)

    # Cars: each one matched by a predicted car instance at mask IoU > 0.5 (the PQ matching rule).
    car_ious = [best_instance_iou(prediction, target.masks[k], labelled, CAR) for k in cars]
    print("cars", [round(v, 2) for v in car_ious])
    assert min(car_ious) > 0.5, car_ious
    # Pedestrians: each one detected (a pedestrian box at IoU > 0.5, score > 0.5); their masks are capped like
    # their semantics, so a majority must reach mask IoU > 0.25 in the panoptic output.
    from lptpipe.model.box_ops import box_iou

    is_pedestrian = (detections["labels"] == PEDESTRIAN - 1) & (detections["scores"] > 0.5)
    box_ious = box_iou(target.boxes[pedestrians], detections["boxes"][is_pedestrian])
    assert box_ious.shape[1] > 0 and bool((box_ious.max(dim=1).values > 0.5).all()), box_ious.max(dim=1).values
    pedestrian_ious = [best_instance_iou(prediction, target.masks[k], labelled, PEDESTRIAN) for k in pedestrians]
    print("pedestrians", [round(v, 2) for v in pedestrian_ious])
    assert sum(v > 0.25 for v in pedestrian_ious) > len(pedestrian_ious) / 2, pedestrian_ious
