"""The official check that the synthetic dataset has the real nuScenes layout: the devkit loads it, its
own tools read it, and its panoptic evaluator scores the ground truth, submitted as a tracking
result on mini_val, as perfect.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from lptpipe.taxonomy import load_taxonomy

nuscenes = pytest.importorskip("nuscenes")
from nuscenes.nuscenes import NuScenes  # noqa: E402
from nuscenes.utils.data_classes import LidarPointCloud  # noqa: E402
from nuscenes.utils.splits import create_splits_scenes  # noqa: E402


@pytest.fixture(scope="module")
def nusc(mini_root: Path) -> NuScenes:
    return NuScenes(version="v1.0-mini", dataroot=str(mini_root), verbose=False)


def test_devkit_loads_every_table(nusc):
    assert len(nusc.scene) == 10 and len(nusc.sample) == 50
    assert len(nusc.panoptic) == len(nusc.lidarseg) == 50
    assert len(nusc.sample_annotation) > 50 * 20
    # the reverse index found one LIDAR_TOP keyframe per sample and the annotations of each sample
    assert all(set(s["data"]) == {"LIDAR_TOP"} and s["anns"] for s in nusc.sample)
    assert sorted(s["name"] for s in nusc.scene) == sorted(
        create_splits_scenes()["mini_train"] + create_splits_scenes()["mini_val"]
    )
    assert {nusc.lidarseg_idx2name_mapping[i] for i in range(32)} == set(load_taxonomy().general_names)


def test_devkit_scores_the_ground_truth_as_perfect(nusc, tmp_path):
    from nuscenes.eval.panoptic.evaluate import NuScenesPanopticEval

    split = "mini_val"
    taxonomy = load_taxonomy()
    results = tmp_path / "results"
    (results / "panoptic" / split).mkdir(parents=True)
    (results / split).mkdir()
    meta = {
        "task": "tracking",
        "use_camera": False,
        "use_lidar": True,
        "use_radar": False,
        "use_map": False,
        "use_external": False,
    }
    (results / split / "submission.json").write_text(json.dumps({"meta": meta}))
    name_to_token = {s["name"]: s["token"] for s in nusc.scene}
    frames = 0
    for name in create_splits_scenes()[split]:
        token = nusc.get("scene", name_to_token[name])["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            sd = sample["data"]["LIDAR_TOP"]
            gt = np.load(os.path.join(nusc.dataroot, nusc.get("panoptic", sd)["filename"]))["data"]
            pred = taxonomy.general_label_to_challenge_label(gt)
            np.savez_compressed(results / "panoptic" / split / f"{sd}_panoptic.npz", data=pred)
            frames += 1
            token = sample["next"]
    assert frames == 10
    NuScenesPanopticEval(
        nusc,
        results_folder=str(results),
        eval_set=split,
        task="tracking",
        min_inst_points=15,
        out_dir=str(tmp_path / "eval"),
    ).evaluate()
    metrics = json.loads((tmp_path / "eval" / "tracking-result.json").read_text())
    seg, track = metrics["segmentation"]["all"], metrics["tracking"]["all"]
    # PQ and mIoU average all 16 classes, so 1.0 also proves every class is in mini_val
    assert seg["PQ"] == pytest.approx(1.0) and seg["mIoU"] == pytest.approx(1.0)
    assert track["PAT"] == pytest.approx(1.0) and track["TQ"] == pytest.approx(1.0)
    assert track["PQ"] == pytest.approx(1.0) and track["LSTQ"] == pytest.approx(1.0)


def test_devkit_builds_the_same_panoptic_labels_from_lidarseg_and_boxes(nusc, tmp_path):
    """generate_panoptic_labels.py (boxes + lidarseg -> instance ids per scene in first-appearance order)
    reproduces every panoptic file exactly: ids, boxes and the overlap rule are the real ones."""
    from nuscenes.panoptic.generate_panoptic_labels import generate_panoptic_labels

    generate_panoptic_labels(nusc, str(tmp_path))
    for rec in nusc.panoptic:
        ours = np.load(os.path.join(nusc.dataroot, rec["filename"]))["data"]
        theirs = np.load(tmp_path / rec["filename"])["data"]
        np.testing.assert_array_equal(ours, theirs, err_msg=rec["token"])


def test_devkit_reads_scans_boxes_and_maps(nusc):
    sample = nusc.get("sample", nusc.scene[1]["first_sample_token"])
    sample = nusc.get("sample", sample["next"])
    sd_token = sample["data"]["LIDAR_TOP"]
    pc = LidarPointCloud.from_file(nusc.get_sample_data_path(sd_token))
    n = pc.points.shape[1]
    assert n > 25_000
    _, boxes, _ = nusc.get_sample_data(sd_token)
    assert len(boxes) == len(sample["anns"])
    # a box with points really holds them, in the sensor frame where get_sample_data puts it
    from nuscenes.utils.geometry_utils import points_in_box

    labels = np.load(os.path.join(nusc.dataroot, nusc.get("panoptic", sd_token)["filename"]))["data"]
    inst = labels % 1000
    full = [nusc.get("sample_annotation", b.token) for b in boxes]
    biggest = max(range(len(boxes)), key=lambda i: full[i]["num_lidar_pts"])
    inside = points_in_box(boxes[biggest], pc.points[:3])
    ids = np.unique(inst[inside & (labels // 1000 == nusc.lidarseg_name2idx_mapping[boxes[biggest].name])])
    assert ids.size == 1 and np.count_nonzero(inst == ids[0]) == full[biggest]["num_lidar_pts"] > 50
    # multi-sweep aggregation over the previous keyframes (there are no sweeps in this dataset)
    cloud, times = LidarPointCloud.from_file_multisweep(nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=3)
    assert np.allclose(np.unique(times), [0.0, 0.5])
    assert cloud.points.shape[1] > n
    # every ego pose lies on its log's map mask of driveable surface
    for sd in nusc.sample_data:
        scene = nusc.get("scene", nusc.get("sample", sd["sample_token"])["scene_token"])
        mask = nusc.get("map", nusc.get("log", scene["log_token"])["map_token"])["mask"]
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        assert mask.is_on_mask(pose["translation"][0], pose["translation"][1])[0]


def test_devkit_reads_sweeps_and_the_test_split(tmp_path):
    from lptpipe.data.synth import make_dataset

    root = make_dataset(tmp_path / "sw", version="v1.0-mini", seed=7, scenes=1, keyframes=2, sweeps=True)
    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    last = nusc.get("sample", nusc.scene[0]["last_sample_token"])
    cloud, times = LidarPointCloud.from_file_multisweep(nusc, last, "LIDAR_TOP", "LIDAR_TOP", nsweeps=10)
    assert np.allclose(np.unique(times), np.arange(10) * 0.05) and cloud.points.shape[1] == times.shape[1]
    sweep = nusc.get("sample_data", nusc.get("sample_data", last["data"]["LIDAR_TOP"])["prev"])
    assert not sweep["is_key_frame"] and sweep["sample_token"] == last["token"]
    assert len(nusc.get_boxes(sweep["token"])) == len(last["anns"])  # boxes interpolated to the sweep

    test = make_dataset(tmp_path / "test", version="v1.0-test", seed=7, scenes=2, keyframes=2)
    nt = NuScenes(version="v1.0-test", dataroot=str(test), verbose=False)
    assert len(nt.scene) == 2 and len(nt.sample_annotation) == 0 and not hasattr(nt, "panoptic")
