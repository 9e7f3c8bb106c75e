"""The synthetic world in the SemanticKITTI odometry layout: `lptpipe synth --format kitti`.

The same procedural city and traffic as the nuScenes layout (a sequence "NN" is planned from the same seed as the
nuScenes scene numbered NN), seen by a simulated 64-beam sensor (an HDL-64E: +3 to -25 degrees, 2048 firings a
turn, RangeNet++'s 64 x 2048), and written as lptpipe/data/kitti.py reads it:

    sequences/NN/velodyne/%06d.bin   x, y, z, remission (the simulated intensity / 255), float32
    sequences/NN/labels/%06d.label   raw SemanticKITTI id | instance << 16 (not for the test sequences 11-21)
    sequences/NN/poses.txt           the left camera's pose in the first camera frame, 3 x 4 per line
    sequences/NN/calib.txt           P0..P3 (a KITTI-like camera; nothing here projects into it) and Tr
    sequences/NN/times.txt           seconds since the first scan

Every scan is a keyframe, as in SemanticKITTI, 0.1 s apart (10 Hz): the world's 20 Hz clock labels every other scan
here, where the nuScenes layout labels every tenth (2 Hz). The nuScenes general classes the world paints are given the
SemanticKITTI class of the same thing (RAW_ID_OF_GENERAL); the world has no poles, signs or trunks of their own
(static.manmade and static.vegetation hold them), so those classes are absent, and moving objects keep their
static class (the moving-* ids are not written).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lptpipe.data.kitti import SPLITS, load_label_map
from lptpipe.data.synth import TRAFFIC, _check_out, build_dataset_folder
from lptpipe.data.synth import classes as C
from lptpipe.data.synth.lidar import LidarModel
from lptpipe.data.synth.scene import SceneSpec, SimulatedScene, simulate_scene
from lptpipe.errors import ConfigError
from lptpipe.geometry.transforms import invert_transform

KITTI_LAYOUT = "semantic-kitti"  # the marker's "version" of a dataset in this layout
DEFAULT_SEQUENCES = ("00", "08")  # one of train, the validation sequence
KEYFRAME_STRIDE = 2  # of the world's 20 Hz scan clock: KITTI's 10 Hz, every scan labelled
HDL64E = LidarModel(elevation_deg=tuple(float(v) for v in np.linspace(-25.0, 3.0, 64)), firings_per_turn=2048)

# The simulated sensor's frame is nuScenes' LIDAR_TOP (x to the right of the car, y ahead); KITTI's LiDAR frame has
# x ahead and y to the left: a quarter turn about z, the same for every scan.
NUSCENES_TO_KITTI_LIDAR = np.array([[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                                    [0.0, 0.0, 0.0, 1.0]])
# LiDAR -> camera 0 as KITTI's calibrations have it (camera x right, y down, z ahead), with a plausible offset.
LIDAR_TO_CAMERA = np.array([[0.0, -1.0, 0.0, -0.004], [0.0, 0.0, -1.0, -0.076], [1.0, 0.0, 0.0, -0.272],
                            [0.0, 0.0, 0.0, 1.0]])
CAMERA_P = {  # rectified projections of a KITTI-like stereo rig: written for the layout's sake, not used
    "P0": [718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P1": [718.856, 0.0, 607.1928, -386.1448, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P2": [718.856, 0.0, 607.1928, 45.38225, 0.0, 718.856, 185.2157, -0.1130887, 0.0, 0.0, 1.0, 0.003779761],
    "P3": [718.856, 0.0, 607.1928, -337.2877, 0.0, 718.856, 185.2157, 2.369057, 0.0, 0.0, 1.0, 0.004915215],
}

_KITTI_ID_OF_GENERAL_NAME = {
    "noise": 0, "animal": 0, "vehicle.ego": 0,
    "human.pedestrian.adult": 30, "human.pedestrian.child": 30, "human.pedestrian.construction_worker": 30,
    "human.pedestrian.personal_mobility": 30, "human.pedestrian.police_officer": 30,
    "human.pedestrian.stroller": 30, "human.pedestrian.wheelchair": 30,
    "movable_object.barrier": 51, "movable_object.debris": 99, "movable_object.pushable_pullable": 99,
    "movable_object.trafficcone": 99, "static_object.bicycle_rack": 99,
    "vehicle.bicycle": 11, "vehicle.bus.bendy": 13, "vehicle.bus.rigid": 13, "vehicle.car": 10,
    "vehicle.construction": 20, "vehicle.emergency.ambulance": 20, "vehicle.emergency.police": 10,
    "vehicle.motorcycle": 15, "vehicle.trailer": 20, "vehicle.truck": 18,
    "flat.driveable_surface": 40, "flat.other": 49, "flat.sidewalk": 48, "flat.terrain": 72,
    "static.manmade": 50, "static.other": 52, "static.vegetation": 70,
}
RAW_ID_OF_GENERAL = np.array([_KITTI_ID_OF_GENERAL_NAME[name] for name in C.GENERAL_NAMES], dtype=np.uint32)
# Whether each general class becomes a SemanticKITTI thing: nuScenes' barriers, cones and debris have instances,
# SemanticKITTI's fences and other objects do not.
KITTI_THING_OF_GENERAL = load_label_map().is_thing(load_label_map().to_learning(RAW_ID_OF_GENERAL))


def kitti_labels(panoptic: np.ndarray) -> np.ndarray:
    """nuScenes panoptic labels (general class * 1000 + instance) as SemanticKITTI .label values (uint32: the raw
    class in the low 16 bits, the instance in the high 16, 0 where the SemanticKITTI class is not a thing)."""
    general = panoptic.astype(np.int64) // 1000
    instance = np.where(KITTI_THING_OF_GENERAL[general], panoptic.astype(np.int64) % 1000, 0).astype(np.uint32)
    return RAW_ID_OF_GENERAL[general] | (instance << np.uint32(16))


def lidar_trajectory(sensor_to_global: Sequence[np.ndarray]) -> np.ndarray:
    """The pose of each scan's KITTI LiDAR frame in that of the first scan, (n, 4, 4)."""
    to_nuscenes = invert_transform(NUSCENES_TO_KITTI_LIDAR)
    kitti_to_global = np.stack([s @ to_nuscenes for s in sensor_to_global])
    return invert_transform(kitti_to_global[0])[None] @ kitti_to_global


def camera_poses(lidar_poses: np.ndarray) -> np.ndarray:
    """poses.txt's camera poses for LiDAR poses: Tr @ L_i @ inv(Tr), the inverse of the reader's inv(Tr) P_i Tr."""
    return LIDAR_TO_CAMERA[None] @ lidar_poses @ invert_transform(LIDAR_TO_CAMERA)[None]


def _row(values: Sequence[float] | np.ndarray) -> str:
    return " ".join(f"{float(v):.9e}" for v in values)


def write_sequence(folder: Path, scene: SimulatedScene, labelled: bool) -> None:
    """The files of one sequence from a simulated scene: scans, labels, poses, calibration and times."""
    (folder / "velodyne").mkdir(parents=True)
    if labelled:
        (folder / "labels").mkdir()
    rotation = NUSCENES_TO_KITTI_LIDAR[:3, :3].astype(np.float32)
    for i, kf in enumerate(scene.keyframes):
        returns = kf.scan.returns
        points = np.empty((returns.points.shape[0], 4), dtype="<f4")
        points[:, :3] = returns.points[:, :3] @ rotation.T
        points[:, 3] = returns.points[:, 3] / np.float32(255.0)
        points.tofile(folder / "velodyne" / f"{i:06d}.bin")
        if labelled:
            kitti_labels(kf.panoptic).astype("<u4").tofile(folder / "labels" / f"{i:06d}.label")
    poses = camera_poses(lidar_trajectory([kf.scan.sensor_to_global for kf in scene.keyframes]))
    (folder / "poses.txt").write_text("".join(_row(p[:3].reshape(-1)) + "\n" for p in poses), encoding="ascii")
    calib = [f"{name}: {_row(values)}" for name, values in CAMERA_P.items()]
    calib.append(f"Tr: {_row(LIDAR_TO_CAMERA[:3].reshape(-1))}")
    (folder / "calib.txt").write_text("\n".join(calib) + "\n", encoding="ascii")
    start = scene.keyframes[0].scan.timestamp
    times = [(kf.scan.timestamp - start) / 1e6 for kf in scene.keyframes]
    (folder / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times), encoding="ascii")


def sequence_spec(name: str, seed: int, keyframes: int, traffic: str) -> SceneSpec:
    # The scene name picks the world (naming.scene_rng uses its number): "kitti-08" is the world of scene-0008.
    return SceneSpec(name=f"kitti-{name}", seed=seed, keyframes=keyframes, traffic=traffic, sweeps=False,
                     labelled=name not in SPLITS["test"], model=HDL64E, keyframe_stride=KEYFRAME_STRIDE)


def make_kitti_dataset(
    out: Path,
    *,
    seed: int = 0,
    sequences: Sequence[str] = DEFAULT_SEQUENCES,
    keyframes: int = 40,
    traffic: str = "normal",
    overwrite: bool = False,
    progress: Callable[[str, dict], None] | None = None,
) -> Path:
    """Write a synthetic SemanticKITTI-layout dataset of `sequences` ("00".."21") under `out`; returns `out`.

    The dataset is made in a folder beside `out` and moved into place when complete, as make_dataset does; an earlier
    one in `out` is replaced only with `overwrite`. progress(sequence, stats) is called after each sequence."""
    given, out = Path(out), Path(out).resolve()
    known = sorted(name for names in SPLITS.values() for name in names)
    unknown = [s for s in sequences if s not in known]
    if unknown or not sequences:
        raise ConfigError(f"sequences must be some of {', '.join(known)}; got {', '.join(sequences) or 'none'}")
    if len(set(sequences)) != len(sequences):
        raise ConfigError(f"a sequence is given twice: {', '.join(sequences)}")
    if traffic not in TRAFFIC:
        raise ConfigError(f"unknown traffic {traffic!r}; choose one of {', '.join(TRAFFIC)}")
    if not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    if keyframes < 3:
        raise ConfigError(f"keyframes must be at least 3 (a triplet), got {keyframes}")
    replace = _check_out(out, KITTI_LAYOUT, overwrite)

    def fill(tmp: Path) -> dict[str, Any]:
        for name in sorted(sequences):
            spec = sequence_spec(name, seed, keyframes, traffic)
            scene = simulate_scene(spec)
            write_sequence(tmp / "sequences" / name, scene, spec.labelled)
            if progress is not None:
                progress(name, scene.stats())
        return {"version": KITTI_LAYOUT, "seed": seed, "sequences": sorted(sequences), "keyframes": keyframes,
                "traffic": traffic}

    return build_dataset_folder(given, out, replace, fill)
