"""One synthetic scene, from its seed to its files and records.

Plan (seeded by the dataset seed and the scene name): street grid, ego route and speed, world layout,
showcase objects and traffic, overlaps resolved. Then the keyframes are simulated, their objects get
instance ids and boxes, and the labels are checked: every one of the 16 challenge classes must be in
the scene's labelled keyframes (the showcase makes sure; if an unlucky occlusion hides one, the
scene is planned again with the next attempt number, deterministically). Then the files and records
are written, sweeps (if asked for) are simulated and written between the keyframes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lptpipe.data.synth import classes as C
from lptpipe.data.synth import naming
from lptpipe.data.synth.actors import Actors, place_showcase, place_traffic, resolve_overlaps
from lptpipe.data.synth.labels import annotated_keyframes, first_keyframe, instance_ids, panoptic_from_boxes
from lptpipe.data.synth.lidar import HDL32E, LidarModel, ScanReturns, simulate_scan
from lptpipe.data.synth.route import Route, SpeedProfile, plan_route, random_speed
from lptpipe.data.synth.shapes import ShapeBuilder, Shapes, place_rows
from lptpipe.data.synth.streets import make_street_grid
from lptpipe.data.synth.world import Showcase, World, build_world, semantic_prior_mask
from lptpipe.data.synth.writer import DatasetWriter, round_list, visibility_token
from lptpipe.geometry.transforms import make_transform, matrix_to_quaternion, quaternion_to_matrix, yaw_to_quaternion

# nuScenes' LIDAR_TOP mount (a real calibration): 0.94 m ahead of the rear axle, 1.84 m up, yawed -90 deg.
LIDAR_TRANSLATION = (0.943713, 0.0, 1.84023)
LIDAR_ROTATION = (0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817)
MAX_ATTEMPTS = 6
CHECK_CLASSES = tuple(range(1, 17))


@dataclass(frozen=True)
class SceneSpec:
    name: str
    seed: int
    keyframes: int
    traffic: str
    sweeps: bool
    labelled: bool
    model: LidarModel = HDL32E
    # 20 Hz scans from one labelled keyframe to the next: 10 is nuScenes' 2 Hz, 2 is KITTI's 10 Hz (where every scan
    # is labelled).
    keyframe_stride: int = naming.SCANS_PER_KEYFRAME


@dataclass
class Plan:
    world: World
    route: Route
    speed: SpeedProfile
    actors: Actors
    ego: Shapes  # the ego body in the ego frame (vehicle.ego)
    location: tuple[str, bool, str, int]


def ego_body() -> Shapes:
    """The ego car (a Renault Zoe's size) in the ego frame: origin at the rear axle on the ground."""
    sb = ShapeBuilder()
    sb.box(C.EGO, 40.0, 1.05, 0.0, 0.25, 3.5, 1.75, 0.65)  # body: bonnet and boot at 0.9 m
    sb.box(C.EGO, 25.0, 1.0, 0.0, 0.9, 1.4, 1.36, 0.48)  # cabin under the sensor mount
    return sb.build()


def scan_time(index: int) -> float:
    """Seconds after the scene's first keyframe of scan `index` (20 Hz)."""
    return index * naming.SCAN_PERIOD_US / 1e6


def scan_times(spec: SceneSpec) -> tuple[np.ndarray, np.ndarray]:
    """Scan indices (20 Hz, 0 = first keyframe) to simulate and whether each is a keyframe."""
    n = (spec.keyframes - 1) * spec.keyframe_stride + 1
    idx = np.arange(n) if spec.sweeps else np.arange(0, n, spec.keyframe_stride)
    return idx, idx % spec.keyframe_stride == 0


def plan_scene(spec: SceneSpec, attempt: int) -> Plan:
    rng = naming.scene_rng(spec.seed, spec.name, attempt, 0)
    location = naming.LOCATIONS[int(rng.integers(0, len(naming.LOCATIONS)))]
    duration = (spec.keyframes - 1) * 0.5 * spec.keyframe_stride / naming.SCANS_PER_KEYFRAME  # 0.5 s at 2 Hz
    speed = random_speed(rng)
    drive = float(speed.distance(np.array([duration]))[0])
    grid = make_street_grid(rng, span=drive + 250.0, right_hand=location[1])
    start = grid.along_y[[s.coord for s in grid.along_y].index(0.0)].half_width + 14.0
    route, _ = plan_route(rng, grid, drive + 10.0, start)
    xy = route.polyline(2.0)
    xy = xy[np.cumsum(np.r_[0.0, np.hypot(*np.diff(xy, axis=0).T)]) <= drive + 2.0]
    margin = spec.model.max_range + 12.0
    bounds = (
        float(xy[:, 0].min() - margin),
        float(xy[:, 1].min() - margin),
        float(xy[:, 0].max() + margin),
        float(xy[:, 1].max() + margin),
    )
    street = next(s for s in grid.along_x if s.coord == 0.0)
    showcase = Showcase(street=street, ego_side=grid.lane_side(0, 1), start=start)
    world = build_world(
        naming.scene_rng(spec.seed, spec.name, attempt, 1), grid, bounds, showcase, float(rng.uniform(-np.pi, np.pi))
    )
    times = np.arange(0.0, duration + 1e-9, 0.1)
    ex, ey, eyaw = route.pose(speed.distance(times))
    actor_rng = naming.scene_rng(spec.seed, spec.name, attempt, 2)
    candidates = place_showcase(actor_rng, world) + place_traffic(
        actor_rng, world, np.stack([ex, ey], axis=1), times, spec.traffic
    )
    actors = Actors(resolve_overlaps(candidates, (ex, ey, eyaw), times))
    actors.track(np.array([scan_time(i) for i in scan_times(spec)[0].tolist()]), world.ground)
    return Plan(world, route, speed, actors, ego_body(), location)


def sensor_calibration(spec: SceneSpec) -> tuple[list[float], list[float]]:
    """The LIDAR_TOP mount of this scene's log: the real one, off by a few millimetres and a tenth of a degree."""
    rng = naming.scene_rng(spec.seed, spec.name, 99)
    t = np.asarray(LIDAR_TRANSLATION) + rng.uniform(-0.005, 0.005, 3)
    a = rng.uniform(-0.002, 0.002, 3)
    cx, sx, cy, sy, cz, sz = np.cos(a[0]), np.sin(a[0]), np.cos(a[1]), np.sin(a[1]), np.cos(a[2]), np.sin(a[2])
    jitter = (
        np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    )
    q = matrix_to_quaternion(jitter @ quaternion_to_matrix(LIDAR_ROTATION))
    return round_list(t, 6), round_list(q, 8)


@dataclass
class _Scan:
    index: int
    timestamp: int
    key: bool
    translation: list[float]  # ego pose, global
    rotation: list[float]
    sensor_to_world: np.ndarray  # sensor -> grid frame, from the rounded records
    sensor_to_global: np.ndarray
    returns: ScanReturns | None = None


def _ego_pose(plan: Plan, t: float) -> tuple[list[float], list[float], tuple[float, float, float]]:
    x, y, yaw = plan.route.pose(plan.speed.distance(np.array([t])))
    gx, gy, gyaw = plan.world.to_global(x[0], y[0], yaw[0])
    return (
        round_list([gx, gy, 0.0], 6),
        round_list(yaw_to_quaternion(float(gyaw)), 8),
        (float(x[0]), float(y[0]), float(yaw[0])),
    )


def _global_to_grid(world: World) -> np.ndarray:
    inv2 = np.linalg.inv(world.grid_to_global)
    m = np.eye(4)
    m[:2, :2] = inv2[:2, :2]
    m[:2, 3] = inv2[:2, 2]
    return m


def simulate(spec: SceneSpec, plan: Plan, scan: _Scan) -> ScanReturns:
    t = scan_time(scan.index)
    world = plan.world
    shapes = plan.actors.shapes_at(t, world.ground)
    x, y, yaw = plan.route.pose(plan.speed.distance(np.array([t])))
    n = len(plan.ego)
    ego = place_rows(plan.ego.rows, np.full(n, x[0]), np.full(n, y[0]), np.zeros(n), np.full(n, yaw[0]), np.zeros(n))
    ego_shapes = Shapes(ego, plan.ego.label, plan.ego.actor, plan.ego.reflectivity)
    everything = Shapes.concat([world.shapes, shapes, ego_shapes])
    rng = naming.scene_rng(spec.seed, spec.name, 3, scan.index)
    return simulate_scan(spec.model, scan.sensor_to_world, everything, world.ground, world.ground_hmax, rng)


def _scans(spec: SceneSpec, plan: Plan, calib: tuple[list[float], list[float]]) -> list[_Scan]:
    start = naming.scene_start_us(spec.name)
    sensor_to_ego = make_transform(*calib)
    g2w = _global_to_grid(plan.world)
    out = []
    idx, key = scan_times(spec)
    for i, k in zip(idx.tolist(), key.tolist(), strict=True):
        t = scan_time(i)
        trans, rot, _ = _ego_pose(plan, t)
        ego_to_global = make_transform(trans, rot)
        s2g = ego_to_global @ sensor_to_ego
        out.append(_Scan(i, start + i * naming.SCAN_PERIOD_US, bool(k), trans, rot, g2w @ s2g, s2g))
    return out


@dataclass
class _Keyframe:
    scan: _Scan
    boxes: np.ndarray  # (A, 7) global: x, y, z, w, l, h, yaw (rounded)
    panoptic: np.ndarray | None = None


def _global_boxes(plan: Plan, t: float) -> np.ndarray:
    b = plan.actors.boxes_at(t, plan.world.ground)
    gx, gy, gyaw = plan.world.to_global(b[:, 0], b[:, 1], b[:, 6])
    out = np.stack([gx, gy, b[:, 2], b[:, 3], b[:, 4], b[:, 5], np.arctan2(np.sin(gyaw), np.cos(gyaw))], axis=1)
    out[:, :3] = np.round(out[:, :3], 6)
    out[:, 3:6] = np.round(out[:, 3:6], 3)
    out[:, 6] = np.round(out[:, 6], 8)
    return out


def label_keyframes(plan: Plan, keyframes: list[_Keyframe]) -> tuple[np.ndarray, np.ndarray]:
    """Instance id per actor and where it is annotated ((A, K) bool); sets every keyframe's panoptic labels."""
    n_actors = len(plan.actors)
    annotated = annotated_keyframes([kf.scan.returns.actor for kf in keyframes], n_actors)
    ids = instance_ids(first_keyframe(annotated))
    labels = np.array([a.label for a in plan.actors.actors], dtype=np.int64)
    for k, kf in enumerate(keyframes):
        ret = kf.scan.returns
        live = np.flatnonzero(annotated[:, k])
        pts = (
            ret.points[:, :3].astype(np.float64) @ kf.scan.sensor_to_global[:3, :3].T + kf.scan.sensor_to_global[:3, 3]
        )
        kf.panoptic = panoptic_from_boxes(ret.label, pts, kf.boxes[live], labels[live], ids[live])
    return ids, annotated


def classes_present(keyframes: list[_Keyframe]) -> set[int]:
    """Challenge classes with at least one labelled point (things: with an instance) in the keyframes."""
    found: set[int] = set()
    for kf in keyframes:
        sem = C.GENERAL_TO_CHALLENGE[kf.panoptic // 1000]
        found.update(int(c) for c in np.unique(sem[(sem > 0)]))
    return found


@dataclass
class SimulatedScene:
    """A scene planned, its keyframes simulated and labelled: what a dataset writer turns into files."""

    plan: Plan
    scans: list[_Scan]
    keyframes: list[_Keyframe]
    ids: np.ndarray  # instance id per actor (0: never labelled)
    annotated: np.ndarray  # (A, K) bool: actor a annotated in keyframe k
    calib: tuple[list[float], list[float]]
    attempts: int

    def stats(self) -> dict[str, float]:
        n_pts = [kf.scan.returns.points.shape[0] for kf in self.keyframes]
        return {
            "keyframes": len(self.keyframes),
            "actors": len(self.plan.actors),
            "instances": int((self.ids > 0).sum()),
            "points_mean": float(np.mean(n_pts)),
            "attempts": self.attempts,
        }


def simulate_scene(spec: SceneSpec) -> SimulatedScene:
    """Plan, simulate and label one scene's keyframes, planned again until every challenge class is in them."""
    calib = sensor_calibration(spec)
    for attempt in range(MAX_ATTEMPTS):
        plan = plan_scene(spec, attempt)
        scans = _scans(spec, plan, calib)
        keyframes = []
        for scan in scans:
            if scan.key:
                scan.returns = simulate(spec, plan, scan)
                keyframes.append(_Keyframe(scan, _global_boxes(plan, scan_time(scan.index))))
        ids, annotated = label_keyframes(plan, keyframes)
        missing = set(CHECK_CLASSES) - classes_present(keyframes)
        if not missing:
            return SimulatedScene(plan, scans, keyframes, ids, annotated, calib, attempt + 1)
    names = ", ".join(str(c) for c in sorted(missing))
    raise RuntimeError(f"{spec.name}: challenge classes {names} missing after {MAX_ATTEMPTS} attempts")


def make_scene(spec: SceneSpec, writer: DatasetWriter) -> dict[str, float]:
    """Plan, simulate, label and write one scene; returns a few statistics for the caller."""
    scene = simulate_scene(spec)
    _write_scene(spec, scene.plan, scene.scans, scene.keyframes, scene.ids, scene.annotated, scene.calib, writer)
    return scene.stats()


def _write_scene(
    spec: SceneSpec,
    plan: Plan,
    scans: list[_Scan],
    keyframes: list[_Keyframe],
    ids: np.ndarray,
    annotated: np.ndarray,
    calib: tuple[list[float], list[float]],
    writer: DatasetWriter,
) -> None:
    name = spec.name

    def tok(*parts: object) -> str:
        return naming.token(spec.seed, name, *parts)

    loc_name, _, vehicle, utc = plan.location
    start_us = naming.scene_start_us(name)
    logfile = naming.log_name(vehicle, utc, start_us)
    log_token, map_token, scene_token, cs_token = tok("log"), tok("map"), tok("scene"), tok("calibrated_sensor")
    map_file = f"maps/{tok('map-file')}.png"
    writer.write_map(map_file, semantic_prior_mask(plan.world))
    writer.add(
        "log",
        {
            "token": log_token,
            "logfile": logfile,
            "vehicle": vehicle,
            "date_captured": naming.date_captured(utc, start_us),
            "location": loc_name,
        },
    )
    writer.add(
        "map", {"category": "semantic_prior", "token": map_token, "filename": map_file, "log_tokens": [log_token]}
    )
    writer.add(
        "calibrated_sensor",
        {
            "token": cs_token,
            "sensor_token": writer.sensor_token,
            "translation": calib[0],
            "rotation": calib[1],
            "camera_intrinsic": [],
        },
    )
    sample_tokens = [tok("sample", k) for k in range(len(keyframes))]
    n_samples = len(sample_tokens)
    writer.add(
        "scene",
        {
            "token": scene_token,
            "log_token": log_token,
            "nbr_samples": n_samples,
            "first_sample_token": sample_tokens[0],
            "last_sample_token": sample_tokens[-1],
            "name": name,
            "description": f"Synthetic {plan.location[0]} drive, {spec.traffic} traffic.",
        },
    )
    for k, kf in enumerate(keyframes):
        writer.add(
            "sample",
            {
                "token": sample_tokens[k],
                "timestamp": kf.scan.timestamp,
                "prev": sample_tokens[k - 1] if k > 0 else "",
                "next": sample_tokens[k + 1] if k + 1 < n_samples else "",
                "scene_token": scene_token,
            },
        )
    # sample_data chain over all scans (keyframes and sweeps); a sweep belongs to the following keyframe
    sd_tokens = [tok("sample_data", s.index) for s in scans]
    key_counter = 0  # keyframes written so far: a sweep belongs to sample_tokens[key_counter], the next one
    for j, scan in enumerate(scans):
        filename = writer.scan_filename(logfile, scan.timestamp, scan.key)
        writer.add(
            "ego_pose",
            {
                "token": sd_tokens[j],
                "timestamp": scan.timestamp,
                "rotation": scan.rotation,
                "translation": scan.translation,
            },
        )
        writer.add(
            "sample_data",
            {
                "token": sd_tokens[j],
                "sample_token": sample_tokens[key_counter],
                "ego_pose_token": sd_tokens[j],
                "calibrated_sensor_token": cs_token,
                "timestamp": scan.timestamp,
                "fileformat": "pcd",
                "is_key_frame": scan.key,
                "height": 0,
                "width": 0,
                "filename": filename,
                "prev": sd_tokens[j - 1] if j > 0 else "",
                "next": sd_tokens[j + 1] if j + 1 < len(scans) else "",
            },
        )
        if scan.key:
            kf = keyframes[key_counter]
            writer.write_scan(filename, kf.scan.returns.points)
            if spec.labelled:
                writer.write_labels(sd_tokens[j], kf.scan.returns.label, kf.panoptic)
            key_counter += 1
        else:
            writer.write_scan(filename, simulate(spec, plan, scan).points)
    if not spec.labelled:
        return
    # instances (by id) and their annotations (per keyframe, sorted by id: the devkit's id order)
    order = [int(a) for a in np.argsort(np.where(ids > 0, ids, 10**9), kind="stable")[: int((ids > 0).sum())]]
    frames = {a: np.flatnonzero(annotated[a]).tolist() for a in order}
    ann_token = {(a, k): tok("ann", a, k) for a in order for k in frames[a]}
    prev_of = {(a, k): (frames[a][i - 1] if i > 0 else None) for a in order for i, k in enumerate(frames[a])}
    next_of = {
        (a, k): (frames[a][i + 1] if i + 1 < len(frames[a]) else None) for a in order for i, k in enumerate(frames[a])
    }
    for a in order:
        writer.add(
            "instance",
            {
                "token": tok("instance", a),
                "category_token": writer.category_token[plan.actors.actors[a].label],
                "nbr_annotations": len(frames[a]),
                "first_annotation_token": ann_token[(a, frames[a][0])],
                "last_annotation_token": ann_token[(a, frames[a][-1])],
            },
        )
    for k, kf in enumerate(keyframes):
        t = scan_time(kf.scan.index)
        pan_inst = kf.panoptic.astype(np.int64) % 1000
        for a in order:
            if not annotated[a, k]:
                continue
            box = kf.boxes[a]
            n_pts = int(np.count_nonzero(pan_inst == ids[a]))
            attr = plan.actors.actors[a].attribute(t)
            prev, nxt = prev_of[(a, k)], next_of[(a, k)]
            writer.add(
                "sample_annotation",
                {
                    "token": ann_token[(a, k)],
                    "sample_token": sample_tokens[k],
                    "instance_token": tok("instance", a),
                    "visibility_token": visibility_token(n_pts),
                    "attribute_tokens": [writer.attribute_token[attr]] if attr else [],
                    "translation": [float(box[0]), float(box[1]), float(box[2])],
                    "size": [float(box[3]), float(box[4]), float(box[5])],
                    "rotation": round_list(yaw_to_quaternion(float(box[6])), 8),
                    "prev": ann_token[(a, prev)] if prev is not None else "",
                    "next": ann_token[(a, nxt)] if nxt is not None else "",
                    "num_lidar_pts": n_pts,
                    "num_radar_pts": 0,
                },
            )
