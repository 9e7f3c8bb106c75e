"""`lptpipe synth --format kitti`: the synthetic world in the SemanticKITTI layout, read back by lptpipe.data.kitti."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from conftest import cli

from lptpipe.data.kitti import KittiReader, load_label_map
from lptpipe.data.synth.kitti import (
    HDL64E,
    kitti_labels,
    lidar_trajectory,
    make_kitti_dataset,
    sequence_spec,
)
from lptpipe.data.synth.scene import simulate_scene
from lptpipe.errors import ConfigError, DatasetError

KEYFRAMES = 4


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_kitti_dataset(tmp_path_factory.mktemp("kitti") / "semantic-kitti", seed=3, sequences=["08", "11"],
                              keyframes=KEYFRAMES, traffic="sparse")


@pytest.fixture(scope="module")
def simulated_08():
    return simulate_scene(sequence_spec("08", 3, KEYFRAMES, "sparse"))


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_the_reader_reads_what_the_world_simulated(kitti_root: Path, simulated_08) -> None:
    reader = KittiReader(kitti_root)
    assert reader.sequence_names == ("08", "11")
    sequence = reader.sequence("08")
    assert len(sequence.scans) == KEYFRAMES
    assert [scan.timestamp for scan in sequence.scans] == [0.0, 0.1, 0.2, 0.3]  # 10 Hz, as KITTI records
    world = lidar_trajectory([kf.scan.sensor_to_global for kf in simulated_08.keyframes])
    for scan, pose, kf in zip(sequence.scans, world, simulated_08.keyframes, strict=True):
        np.testing.assert_allclose(scan.lidar_to_world, pose, atol=1e-6)  # poses.txt's 9 digits
        points = scan.load_points()
        assert points.shape == (kf.scan.returns.points.shape[0], 4) and points.shape[0] > 60_000  # 64 beams
        # x ahead: the nuScenes sensor's y; remission in [0, 1].
        np.testing.assert_allclose(points[:, 0], kf.scan.returns.points[:, 1], atol=1e-5)
        assert 0.0 <= points[:, 3].min() and points[:, 3].max() <= 1.0
        semantic, instance = scan.load_labels(points.shape[0])
        raw = kitti_labels(kf.panoptic)
        np.testing.assert_array_equal(semantic, raw & 0xFFFF)
        np.testing.assert_array_equal(instance, raw >> 16)
    # The ego drives ahead (+x) in the first scan's frame, about as far as the simulated route says.
    assert sequence.scans[-1].lidar_to_world[0, 3] > 3.0
    # The 64 beams span +3 to -25 degrees.
    assert HDL64E.num_beams == 64 and max(HDL64E.elevation_deg) == 3.0 and min(HDL64E.elevation_deg) == -25.0


def test_labels_are_semantickitti_classes_with_instances_on_things_only(kitti_root: Path) -> None:
    label_map = load_label_map()
    scan = KittiReader(kitti_root).sequence("08").scans[0]
    semantic, instance = scan.load_labels()
    learning = label_map.to_learning(semantic, unknown="raise")
    present = set(np.unique(learning).tolist())
    assert {1, 6, 9, 11, 13, 15, 17} <= present  # car, person, road, sidewalk, building, vegetation, terrain
    things = label_map.is_thing(learning)
    assert (instance[~things] == 0).all() and (instance[things] > 0).mean() > 0.9
    # The same object keeps its id from scan to scan: ids are those of the world's objects.
    later = KittiReader(kitti_root).sequence("08").scans[1].load_labels()[1]
    assert len(set(np.unique(instance[instance > 0])) & set(np.unique(later[later > 0]))) >= 3


def test_test_sequences_have_no_labels_and_the_same_seed_gives_the_same_bytes(kitti_root: Path,
                                                                              tmp_path: Path) -> None:
    test_sequence = KittiReader(kitti_root).sequence("11")
    assert all(scan.label_path is None for scan in test_sequence.scans)
    again = make_kitti_dataset(tmp_path / "again", seed=3, sequences=["11", "08"], keyframes=KEYFRAMES,
                               traffic="sparse")
    assert _digests(again) == _digests(kitti_root)


def test_synth_kitti_from_the_command_line_and_what_it_refuses(tmp_path: Path) -> None:
    code, output = cli("synth", "--format", "kitti", "--out", tmp_path / "k", "--sequences", "08",
                       "--keyframes", 3, "--seed", 1, "--quiet")
    assert code == 0, output
    assert KittiReader(tmp_path / "k").sequence_names == ("08",)
    code, output = cli("synth", "--format", "kitti", "--out", tmp_path / "k", "--sequences", "08", "--keyframes", 3)
    assert code == 2 and "already holds a synthetic semantic-kitti dataset; pass --overwrite" in output
    code, output = cli("synth", "--format", "kitti", "--out", tmp_path / "x", "--sequences", "08", "--scenes", 2)
    assert code == 2 and "--scenes and --sweeps are for the nuScenes layout" in output
    with pytest.raises(ConfigError, match="sequences must be some of 00, 01"):
        make_kitti_dataset(tmp_path / "y", sequences=["22"])
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.txt").write_text("a user's file")
    with pytest.raises(DatasetError, match="holds no lptpipe synthetic dataset"):
        make_kitti_dataset(tmp_path / "full", sequences=["08"], keyframes=3)


def test_ground_truth_as_a_submission_validates_and_scores_lstq_1(kitti_root: Path, tmp_path: Path) -> None:
    from lptpipe.evaluation.panoptic4d import Panoptic4D
    from lptpipe.submission.kitti import prediction_path, validate_kitti_submission, write_kitti_predictions

    label_map = load_label_map()
    reader = KittiReader(kitti_root)
    scans = reader.sequence("08").scans
    truth = []
    for scan in scans:
        semantic, instance = scan.load_labels()
        truth.append((label_map.to_learning(semantic), instance))
    write_kitti_predictions(tmp_path, reader, "08", ((i, c, k) for i, (c, k) in enumerate(truth)), label_map)
    assert validate_kitti_submission(tmp_path, reader, ["08"], label_map) == []
    # Without the size filter the truth scores 1. With the benchmark's (50 points), a tube's frames below 50 points
    # leave its gt but not its predicted tube, so even the truth loses some association, as on the benchmark.
    unfiltered, benchmark = Panoptic4D(label_map, min_points=0), Panoptic4D(label_map)
    for i, (learning, instance) in enumerate(truth):
        written = np.fromfile(prediction_path(tmp_path, "08", i), dtype="<u4")
        predicted_class = label_map.to_learning((written & 0xFFFF).astype(np.uint16))
        for metrics in (unfiltered, benchmark):
            metrics.add_frame("08", learning, instance, predicted_class, written >> 16)
    assert unfiltered.compute().lstq == 1.0 and unfiltered.compute().tubes_kept >= 5
    assert benchmark.compute().s_cls == 1.0 and 0.8 < benchmark.compute().s_assoc < 1.0
