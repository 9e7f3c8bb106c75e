"""Model configurations: the named ones load, round-trip and carry the paper's constants; clear errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from lptpipe.errors import ConfigError
from lptpipe.model.config import AnchorConfig, BackboneConfig, ModelConfig, load_model_config, model_config_names

LITE = "efficientlpt-lite"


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
    text = (Path(__file__).parents[2] / "manifests" / "models" / f"{LITE}.toml").read_text()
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
