"""`lptpipe train --format kitti`: a network of SemanticKITTI's classes trained on the synthetic KITTI layout, then
run by the pipeline's model backend on it, end to end, with a tiny network."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import cli
from safetensors.torch import load_file
from test_training_run import FAST, TINY, write_toml

from lptpipe.data.kitti import semantic_kitti_label_space
from lptpipe.model.checkpoint import read_checkpoint_config
from lptpipe.model.config import ModelConfig, load_model_config

TINY_KITTI = dataclasses.replace(TINY, name="efficientlpt-lite-kitti", label_space="semantic-kitti")


def _train(out, data, config, *extra):
    args = ["train", "--out", out, "--data", data, "--split", "valid", "--config", config, "--iters", 2,
            "--batch-size", 2, "--threads", 1, "--quiet", *extra]
    for item in FAST:
        args += ["--set", item]
    return cli(*args)


@pytest.fixture(scope="module")
def kitti_model(kitti_root, tmp_path_factory):
    config = write_toml(TINY_KITTI.to_dict(), tmp_path_factory.mktemp("config") / "tiny-kitti.toml")
    out = tmp_path_factory.mktemp("train-kitti") / "run"
    code, output = _train(out, kitti_root, config)
    assert code == 0, output
    return out / "model.safetensors"


def test_the_kitti_config_labels_the_19_classes():
    config = load_model_config("efficientlpt-lite-kitti")
    assert (config.label_space, config.input_size) == ("semantic-kitti", (128, 2048))
    assert config.to_dict()["label_space"] == "semantic-kitti"
    # A nuScenes config writes no label_space, so configs and checkpoints from before it read the same.
    lite = load_model_config("efficientlpt-lite")
    assert "label_space" not in lite.to_dict() and ModelConfig.from_dict(lite.to_dict()) == lite
    with pytest.raises(Exception, match="label_space must be one of nuscenes, semantic-kitti"):
        dataclasses.replace(lite, label_space="cityscapes")


def test_a_network_trained_on_kitti_runs_through_the_pipeline(kitti_root, kitti_model, tmp_path):
    config, _ = read_checkpoint_config(kitti_model)
    assert config.label_space == "semantic-kitti"
    run = json.loads((kitti_model.parent / "run.json").read_text())
    assert run["identity"]["format"] == "kitti" and run["identity"]["split"] == "valid"
    assert run["identity"]["project"]["height"] == 256  # the HDL-64E's projection (manifests/sensors.toml)
    weights = load_file(kitti_model)
    assert weights["dense.semantic_head.logits.bias"].shape == (19,)  # a channel per class but void
    assert weights["roi_heads.box_heads.0.cls_score.bias"].shape == (9,)  # 8 things and the background

    # On the test sequence 11 (5 scans, no labels): the model backend needs none.
    work = tmp_path / "work"
    code, output = cli("run", "--data", kitti_root, "--scene", "11", "--work", work, "--backend", "model",
                       "--checkpoint", kitti_model, "--quiet")
    assert code == 0, output
    from lptpipe.data.kitti_dataset import KittiDataset
    from lptpipe.workdir import iter_scene_labels

    dataset = KittiDataset(kitti_root)
    frames = list(iter_scene_labels(work, dataset, "11"))
    assert [token for token, _ in frames] == [f"11/{i:06d}" for i in range(5)]
    classes = np.concatenate([labels // 1000 for _, labels in frames])
    assert classes.max() < semantic_kitti_label_space().num_classes
    code, output = cli("status", "--work", work)
    assert code == 0, output


def test_a_config_of_the_other_label_space_is_refused(kitti_root, mini_root, tmp_path):
    nuscenes_config = write_toml(TINY.to_dict(), tmp_path / "tiny.toml")
    code, output = _train(tmp_path / "run", kitti_root, nuscenes_config)
    assert code == 2 and "labels the nuscenes classes" in output and "efficientlpt-lite-kitti" in output, output
    kitti_config = write_toml(TINY_KITTI.to_dict(), tmp_path / "tiny-kitti.toml")
    code, output = cli("train", "--out", tmp_path / "run2", "--data", mini_root, "--version", "v1.0-mini", "--split",
                       "mini_train", "--config", kitti_config, "--iters", 1, "--quiet")
    assert code == 2 and "labels the semantic-kitti classes" in output, output
    code, output = _train(tmp_path / "run3", kitti_root, kitti_config, "--version", "v1.0-mini")
    assert code == 2 and "no table versions" in output, output


def test_the_shipped_nuscenes_model_is_refused_on_kitti(kitti_root, kitti_model, mini_root, tmp_path):
    code, output = cli("run", "--data", kitti_root, "--scene", "08", "--work", tmp_path / "w", "--backend", "model")
    assert code == 2 and "shipped model" in output and "nuscenes classes" in output, output
    code, output = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--scene", "scene-0103", "--work",
                       tmp_path / "w2", "--backend", "model", "--checkpoint", kitti_model)
    assert code == 2 and "semantic-kitti" in output, output
    assert not (tmp_path / "w").exists() and not (tmp_path / "w2").exists()


def test_a_kitti_prediction_keeps_its_stuff_classes_9_and_10():
    # Road (9) and parking (10) are stuff on SemanticKITTI and things on nuScenes: a network of KITTI's classes must
    # hand them on without instances, and its backend must take them so.
    import torch

    from lptpipe.inference.model_backend import prediction_to_native
    from lptpipe.model.efficientlpt import PanopticPrediction

    semantic = torch.tensor([[9, 10], [1, 19]])
    instance = torch.tensor([[0, 0], [1, 0]])
    prediction = PanopticPrediction(semantic, instance, torch.tensor([1]), torch.tensor([0.9]))
    image = np.full((5, 2, 2), 10.0, dtype=np.float32)
    out = prediction_to_native(prediction, image, semantic_kitti_label_space())
    np.testing.assert_array_equal(out.semantic, [[9, 10], [1, 19]])
    np.testing.assert_array_equal(out.instance, [[0, 0], [1, 0]])
    with pytest.raises(ValueError, match="thing-class pixel has no instance"):
        prediction_to_native(prediction, image)  # read as nuScenes' classes, 9 and 10 would be things
