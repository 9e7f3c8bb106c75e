"""A SemanticKITTI root seen as the stages see every dataset: scenes of keyframes (lptpipe/data/dataset.py).

A sequence is a scene and every scan a keyframe (no sweeps), named by the sequence ("08"), each scan's token
"08/000123". Two things differ from nuScenes and are made alike here, so that no stage knows which dataset it reads:

- The frame. The stages' sensor frame is nuScenes' LIDAR_TOP (x to the right, y ahead, z up): the range image's
  azimuth 0, the middle of the image, is straight ahead (lptpipe/geometry/projection.py). KITTI's LiDAR frame has x
  ahead and y to the left, so a scan's points are turned a quarter about z on reading (KITTI_TO_SENSOR), and its
  sensor_to_ego turns them back: the "ego" frame of a KITTI scan is its own LiDAR frame (x ahead, as nuScenes' ego
  frame), and ego_to_global is the scan's pose in the LiDAR frame of scan 0.
- The points. A KITTI scan has four columns (x, y, z, remission in 0..1) and no ring index; the stages take five
  (x, y, z, intensity, ring), so the ring column is 0. Nothing reads it but the accumulate stage, which keeps it.

Ground truth comes in the benchmark's learning classes (the label space of lptpipe/label_space.py), with instance ids
kept only on thing classes, as class << 16 | instance.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from lptpipe.data.kitti import KittiReader, KittiScan, KittiSequence, LabelMap, read_labels, read_points
from lptpipe.data.kitti import scan_point_count as kitti_point_count
from lptpipe.data.nuscenes import PointCloud, Scene
from lptpipe.errors import DatasetError
from lptpipe.label_space import LabelSpace, ground_truth_labels

# KITTI LiDAR (x ahead, y left) -> the stages' sensor frame (x right, y ahead): x' = -y, y' = x.
KITTI_TO_SENSOR = np.array([[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
SENSOR_TO_KITTI = KITTI_TO_SENSOR.T.copy()


def sensor_points(kitti_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) KITTI points [x, y, z, remission] as the stages' (N, 5) [x, y, z, intensity, ring = 0] in their
    sensor frame, and (N,) valid: the points whose four values are finite."""
    n = kitti_points.shape[0]
    points = np.zeros((n, 5), dtype=np.float32)
    points[:, 0] = -kitti_points[:, 1]
    points[:, 1] = kitti_points[:, 0]
    points[:, 2:4] = kitti_points[:, 2:4]
    return points, np.isfinite(kitti_points).all(axis=1)


@dataclass(frozen=True, eq=False)  # eq=False: == on the ndarray fields would be ambiguous
class KittiKeyframe:
    """One scan of a sequence, with the fields and methods of a nuScenes keyframe (lptpipe.data.nuscenes.Scan)."""

    scan: KittiScan
    label_map: LabelMap = field(repr=False)
    sensor_to_ego: np.ndarray = field(repr=False, default_factory=lambda: SENSOR_TO_KITTI)
    is_key_frame: ClassVar[bool] = True

    @property
    def token(self) -> str:
        return f"{self.scan.sequence}/{self.scan.index:06d}"

    @property
    def sample_token(self) -> str:
        return self.token

    @property
    def timestamp(self) -> int:
        """Microseconds from the sequence's start (times.txt)."""
        return round(self.scan.timestamp * 1e6)

    @property
    def path(self) -> Path:
        return self.scan.path

    @property
    def ego_to_global(self) -> np.ndarray:
        return self.scan.lidar_to_world

    @property
    def sensor_to_global(self) -> np.ndarray:
        return self.ego_to_global @ self.sensor_to_ego

    @property
    def ground_truth_path(self) -> Path | None:
        return self.scan.label_path

    @property
    def num_points(self) -> int:
        return kitti_point_count(self.scan.path)

    def load_points(self) -> PointCloud:
        points, valid = sensor_points(read_points(self.scan.path))
        return PointCloud(points=points, valid=valid, path=self.scan.path)

    def load_ground_truth(self, num_points: int | None = None) -> np.ndarray:
        """(N,) uint32 learning class << 16 | instance; instance 0 on stuff and ignored points. Raw ids the label map
        does not know are ignored (class 0), as the benchmark's remapping does."""
        if self.scan.label_path is None:
            raise DatasetError(self.scan.path, f"scan {self.token} has no label file (a test sequence, or labels/ "
                                               f"missing)")
        if num_points is None:
            num_points = kitti_point_count(self.scan.path)
        raw, instance = read_labels(self.scan.label_path, num_points)
        learning = self.label_map.to_learning(raw)
        return ground_truth_labels(learning, np.where(self.label_map.is_thing(learning), instance, 0))


class KittiDataset:
    """The sequences of a SemanticKITTI odometry root as scenes (the pipeline's dataset interface)."""

    format: ClassVar[str] = "kitti"
    sensor: ClassVar[str] = "hdl64e"  # manifests/sensors.toml
    version: ClassVar[str] = ""  # a KITTI root has no table versions

    def __init__(self, root: str | Path, *, label_map: LabelMap | None = None,
                 allow_symlinks_outside: bool = False) -> None:
        self.reader = KittiReader(root, label_map=label_map, allow_symlinks_outside=allow_symlinks_outside)
        self.label_map = self.reader.label_map
        self._label_space = self.label_map.label_space()
        self._sequences: dict[str, KittiSequence] = {}

    @property
    def dataroot(self) -> Path:
        return self.reader.root

    @property
    def allow_symlinks_outside(self) -> bool:
        return self.reader.allow_symlinks_outside

    @property
    def location(self) -> Path:
        return self.reader.root / "sequences"

    @property
    def label_space(self) -> LabelSpace:
        return self._label_space

    @property
    def scene_names(self) -> tuple[str, ...]:
        return self.reader.sequence_names

    def sequence(self, name: str) -> KittiSequence:
        """The reader's sequence, read once per dataset object (its poses and times are parsed on reading)."""
        if name not in self._sequences:
            self._sequences[name] = self.reader.sequence(name)
        return self._sequences[name]

    def scene(self, name: str) -> Scene:
        sequence = self.sequence(name)
        keyframes = tuple(KittiKeyframe(scan, self.label_map) for scan in sequence.scans)
        return Scene(name=name, token=name, keyframes=keyframes, sweeps=tuple(() for _ in keyframes))

    def split_scene_names(self, split: str) -> list[str]:
        return self.reader.split_sequence_names(split)

    def whole_split_scene_names(self, split: str) -> list[str]:
        """Every sequence of a standard split; DatasetError unless the root holds them all (a submission needs
        every one)."""
        from lptpipe.data.kitti import SPLITS

        names = self.split_scene_names(split)
        missing = [s for s in SPLITS[split] if s not in names]
        if missing:
            raise DatasetError(self.location, f"split {split} has {len(SPLITS[split])} sequences; "
                                              f"{', '.join(missing)} are not here, and a submission takes them all")
        return names

    def has_ground_truth(self, name: str) -> bool:
        """Whether the sequence has labels (the test sequences have none)."""
        return self.sequence(name).has_labels

    def scene_input_files(self, name: str) -> list[Path]:
        """The files besides the scans that a sequence's stages read: its poses, calibration and times."""
        folder = self.location / name
        return [folder / "poses.txt", folder / "calib.txt", folder / "times.txt"]

    def ground_truth_files(self, name: str) -> list[Path]:
        """The label files of every scan and the label map that turns them into classes; DatasetError where the
        sequence has none."""
        sequence = self.sequence(name)
        if not sequence.has_labels:
            raise DatasetError(sequence.path / "labels", f"sequence {name} has no labels (a test sequence); the "
                                                         f"oracle backend needs ground truth: use --backend model")
        return [scan.label_path for scan in sequence.scans if scan.label_path is not None] + [self.label_map.source]
