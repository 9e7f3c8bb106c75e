"""The dataset interface the stages use: a SemanticKITTI root and a nuScenes version answer it alike, and the label
space and the sensor defaults come with the dataset."""

from __future__ import annotations

import numpy as np
import pytest

from lptpipe.data.dataset import DatasetFormat, detect_format, open_dataset, select_scenes, sensor_of
from lptpipe.data.kitti import read_labels, read_points, semantic_kitti_label_space
from lptpipe.data.kitti_dataset import KITTI_TO_SENSOR, KittiDataset
from lptpipe.errors import ConfigError, DatasetError
from lptpipe.label_space import LabelSpace, ground_truth_labels, nuscenes_label_space, split_ground_truth
from lptpipe.panoptic_image import PanopticImage, panoptic_ids
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.taxonomy import load_taxonomy
from lptpipe.tracking.stitch import TrackStitcher


def test_the_format_is_told_from_the_folders(kitti_root, mini_root, tmp_path):
    assert detect_format(kitti_root) == DatasetFormat.kitti
    assert detect_format(mini_root) == DatasetFormat.nuscenes
    with pytest.raises(DatasetError, match=r"neither a nuScenes layout .* nor a SemanticKITTI one"):
        detect_format(tmp_path)
    with pytest.raises(DatasetError, match="dataset root not found"):
        detect_format(tmp_path / "nowhere")
    assert open_dataset(kitti_root).format == "kitti"
    assert open_dataset(mini_root, version="v1.0-mini").format == "nuscenes"
    with pytest.raises(ConfigError, match="needs --version"):
        open_dataset(mini_root)
    with pytest.raises(ConfigError, match="no table versions"):
        open_dataset(kitti_root, version="v1.0-mini")


def test_a_kitti_scan_is_turned_into_the_stages_sensor_frame(kitti_root):
    dataset = KittiDataset(kitti_root)
    scene = dataset.scene("08")
    assert scene.name == "08" and len(scene.keyframes) == 40 and scene.sweeps == ((),) * 40
    scan = scene.keyframes[5]
    raw = read_points(scan.path)
    cloud = scan.load_points()
    assert cloud.points.shape == (raw.shape[0], 5) and cloud.valid.all() and scan.num_points == raw.shape[0]
    # x ahead in KITTI is y ahead for the stages; the ring column is 0, remission is the intensity.
    np.testing.assert_array_equal(cloud.points[:, 0], -raw[:, 1])
    np.testing.assert_array_equal(cloud.points[:, 1], raw[:, 0])
    np.testing.assert_array_equal(cloud.points[:, 2:4], raw[:, 2:4])
    assert not cloud.points[:, 4].any()
    # Through sensor_to_global a point lands where the KITTI pose puts the KITTI point: the frame turn cancels.
    homogeneous = np.c_[cloud.points[:, :3].astype(np.float64), np.ones(len(raw))]
    ours = (homogeneous @ scan.sensor_to_global.T)[:, :3]
    theirs = (np.c_[raw[:, :3].astype(np.float64), np.ones(len(raw))] @ scan.scan.lidar_to_world.T)[:, :3]
    np.testing.assert_allclose(ours, theirs, atol=1e-5)
    np.testing.assert_array_equal(scan.sensor_to_ego @ KITTI_TO_SENSOR, np.eye(4))
    assert scan.token == "08/000005" and scan.timestamp == 500_000


def test_kitti_ground_truth_is_in_the_learning_classes_with_instances_on_things_only(kitti_root):
    dataset = KittiDataset(kitti_root)
    scan = dataset.scene("08").keyframes[0]
    raw, instance = read_labels(scan.ground_truth_path, scan.num_points)
    semantic, ours = split_ground_truth(scan.load_ground_truth())
    np.testing.assert_array_equal(semantic, dataset.label_map.to_learning(raw))
    thing = dataset.label_space.is_thing(semantic)
    np.testing.assert_array_equal(ours[thing], instance[thing])
    assert not ours[~thing].any() and thing.any() and (~thing).any()
    assert dataset.ground_truth_files("08")[-1] == dataset.label_map.source
    assert len(dataset.ground_truth_files("08")) == 41
    assert dataset.has_ground_truth("08") and not dataset.has_ground_truth("11")
    with pytest.raises(DatasetError, match="sequence 11 has no labels"):
        dataset.ground_truth_files("11")
    assert [p.name for p in dataset.scene_input_files("08")] == ["poses.txt", "calib.txt", "times.txt"]


def test_nuscenes_ground_truth_is_the_challenge_labels(mini_reader):
    scan = mini_reader.scene("scene-0103").keyframes[2]
    semantic, instance = split_ground_truth(scan.load_ground_truth())
    challenge = load_taxonomy().general_label_to_challenge_label(scan.load_panoptic())
    np.testing.assert_array_equal(semantic.astype(np.int64) * 1000 + instance, challenge)
    assert mini_reader.label_space is nuscenes_label_space() and mini_reader.has_ground_truth("scene-0103")


def test_scenes_are_named_as_the_dataset_names_them(kitti_root, mini_reader):
    dataset = KittiDataset(kitti_root)
    assert select_scenes(dataset, ["8", "11", "11"]) == ["08", "11"]
    with pytest.raises(ConfigError, match="sequence 08 is given twice"):
        select_scenes(dataset, ["8", "08"])
    with pytest.raises(ConfigError, match="09"):
        select_scenes(dataset, ["09"])
    with pytest.raises(ConfigError, match="no scene named 'scene-9999'"):
        select_scenes(mini_reader, ["scene-9999"])


def test_the_label_spaces_number_things_first():
    kitti, nuscenes = semantic_kitti_label_space(), nuscenes_label_space()
    assert (kitti.num_classes, kitti.thing_classes, kitti.stuff_classes[0], kitti.class_names[9]) == (
        20, tuple(range(1, 9)), 9, "road")
    assert (nuscenes.num_classes, nuscenes.last_thing, nuscenes.stuff_classes) == (17, 10, tuple(range(11, 17)))
    np.testing.assert_array_equal(kitti.is_thing(np.array([0, 1, 8, 9, 19])), [False, True, True, False, False])
    with pytest.raises(ValueError, match="things"):
        LabelSpace("x", ("void", "a"), 2)
    labels = ground_truth_labels(np.array([3, 19]), np.array([70000 % 65536, 0]))
    assert labels.dtype == np.uint32
    np.testing.assert_array_equal(split_ground_truth(labels)[0], [3, 19])


def test_class_9_is_a_thing_on_nuscenes_and_stuff_on_kitti():
    # Class 9 is road on KITTI, which gets no track, and trailer on nuScenes, which gets one.
    semantic = np.array([9, 9, 1], dtype=np.uint8)
    instance = np.array([1, 1, 2], dtype=np.uint16)
    on_nuscenes = TrackStitcher().push([(0, semantic, instance)])
    on_kitti = TrackStitcher(label_space=semantic_kitti_label_space()).push([(0, semantic, instance)])
    assert on_nuscenes.panoptic.tolist() == [9001, 9001, 1001]
    assert on_kitti.panoptic.tolist() == [9000, 9000, 1001]
    image = PanopticImage(semantic=np.array([[9, 19, 1]], np.uint8), instance=np.array([[0, 0, 1]], np.uint16),
                          instance_class=np.array([1], np.uint8), instance_score=np.ones(1, np.float32))
    ids = panoptic_ids(image, semantic_kitti_label_space())
    assert ids.id_class[ids.image[0]].tolist() == [9, 19, 1]
    image.validate(semantic_kitti_label_space())
    with pytest.raises(ValueError, match="thing-class pixel has no instance"):
        image.validate(nuscenes_label_space())  # 9 is a nuScenes thing


def test_the_sensor_of_the_dataset_sets_the_projection():
    assert sensor_of("nuscenes") == "hdl32e" and sensor_of("kitti") == "hdl64e"
    assert load_stage_defaults(sensor="hdl32e") == load_stage_defaults()
    kitti = load_stage_defaults(sensor="hdl64e")
    assert kitti["project"] == {"height": 256, "width": 4096, "fov_up_deg": 3.2778, "fov_down_deg": -25.1667}
    assert {k: v for k, v in kitti.items() if k != "project"} == {
        k: v for k, v in load_stage_defaults().items() if k != "project"}
    with pytest.raises(ConfigError, match="no sensor \\[vlp16\\]"):
        load_stage_defaults(sensor="vlp16")
