"""Things of the synthetic world (every nuScenes thing category) and their motion.

An actor is a shape template in its own frame (x forward, y left, z up from the ground under it), an
annotation box around it, and a path: a polyline it follows at a constant speed after a start time
(a single point for parked and standing objects). Vehicles drive their lanes straight through the
crossings, cyclists ride at the lane edge, pedestrians walk the sidewalks (and cross the side streets on
the zebras) with striding legs, some with a dog, a stroller or a child; cars, trucks, motorcycles and
trailers are parked at the kerbs and in parking lots; barriers, cones, a construction vehicle and
workers form a work zone. A few objects of the ignored thing classes (animal, stroller, wheelchair,
personal mobility, debris, pushable_pullable, bicycle rack, emergency vehicles) are mixed in.

Showcase: whatever the seed, one object of each of the ten challenge thing classes is placed along the
first 60 m of the start street (parked or in the work zone), so even a scene of a few keyframes
contains all of them.

Overlaps are resolved once for the whole scene: footprints are tested against each other (and the ego)
at sampled times and the lower-priority actor of every colliding pair is dropped, deterministically.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lptpipe.data.synth import classes as C
from lptpipe.data.synth.lidar import Ground
from lptpipe.data.synth.shapes import ShapeBuilder, Shapes, local_extent, place_rows
from lptpipe.data.synth.streets import Street
from lptpipe.data.synth.world import PARKING_SHOWCASE, RACK_WINDOW, WORKZONE_WINDOW, World

BOX_MARGIN = 0.08  # annotation boxes are this much larger than the shape on every side
EGO_LENGTH, EGO_WIDTH = 4.6, 1.9
TRAFFIC_DENSITY = {"sparse": 0.5, "normal": 1.0, "dense": 1.6}
MAX_ACTORS = 900  # instance ids must stay below 1000 per scene
# How close actors come to the ego at some time to be placed at all (see _comes_near), metres.
MOVING_VEHICLE_REACH, PARKED_VEHICLE_REACH, SMALL_REACH = 70.0, 40.0, 30.0
START_CLEAR = (-30.0, 75.0)  # no moving vehicle starts on this stretch of the start street (ego start = 0)

VEHICLE_LABELS = {
    C.CAR,
    C.TRUCK,
    C.BUS_RIGID,
    C.BUS_BENDY,
    C.TRAILER,
    C.CONSTRUCTION_VEHICLE,
    C.AMBULANCE,
    C.POLICE_CAR,
}
CYCLE_LABELS = {C.BICYCLE, C.MOTORCYCLE}
PEDESTRIAN_LABELS = {C.ADULT, C.CHILD, C.CONSTRUCTION_WORKER, C.POLICE_OFFICER}


@dataclass(frozen=True)
class Template:
    """A shape in the actor's frame and its annotation box (centre in that frame, nuScenes w, l, h)."""

    label: int
    shapes: Shapes
    box_center: tuple[float, float, float]
    box_size: tuple[float, float, float]
    rider: bool = False

    @property
    def length(self) -> float:
        return self.box_size[1]

    @property
    def width(self) -> float:
        return self.box_size[0]


def _template(label: int, sb: ShapeBuilder, rider: bool = False) -> Template:
    shapes = sb.build()
    x0, x1, y0, y1, _, z1 = local_extent(shapes.rows)
    m = BOX_MARGIN
    size = (y1 - y0 + 2 * m, x1 - x0 + 2 * m, z1 + m)
    center = ((x0 + x1) / 2, (y0 + y1) / 2, (z1 + m) / 2)
    return Template(label, shapes, center, size, rider)


# --------------------------------------------------------------------------------------------
# Shape templates (x forward, origin at the middle of the footprint, z = 0 on the ground)


def _wheels(
    sb: ShapeBuilder, label: int, xs: tuple[float, ...], half_track: float, r: float, width: float = 0.24
) -> None:
    for x in xs:
        for y in (-half_track, half_track):
            sb.box(label, 6.0, x, y, 0.0, 2 * r, width, 2 * r)


def car_template(rng: np.random.Generator, label: int = C.CAR) -> Template:
    sb = ShapeBuilder()
    length, width = float(rng.uniform(3.9, 4.9)), float(rng.uniform(1.72, 1.95))
    tall = rng.random() < 0.3
    height = float(rng.uniform(1.62, 1.85) if tall else rng.uniform(1.40, 1.58))
    paint = float(rng.uniform(8, 75))
    sb.box(label, paint, 0.0, 0.0, 0.32, length, width, 0.6)
    cab = length * float(rng.uniform(0.5, 0.62) if tall else rng.uniform(0.42, 0.52))
    sb.box(label, paint * 0.55 + 4, -length * 0.06, 0.0, 0.92, cab, width * 0.9, height - 0.92)
    _wheels(sb, label, (length / 2 - 0.8, -length / 2 + 0.75), width / 2 - 0.16, 0.32)
    for x in (length / 2 + 0.01, -length / 2 - 0.01):
        sb.box(label, 200.0, x, 0.0, 0.4, 0.02, 0.52, 0.12)
    if label == C.POLICE_CAR:
        sb.box(label, 120.0, -length * 0.06, 0.0, height, 0.3, 1.1, 0.12)
    return _template(label, sb)


def van_template(rng: np.random.Generator, label: int) -> Template:
    """Ambulances and delivery vans: a tall box with a short bonnet."""
    sb = ShapeBuilder()
    length, width, height = float(rng.uniform(5.2, 6.2)), float(rng.uniform(1.95, 2.15)), float(rng.uniform(2.3, 2.7))
    paint = float(rng.uniform(50, 110))
    sb.box(label, paint, -0.45, 0.0, 0.35, length - 0.9, width, height - 0.35)
    sb.box(label, paint, length / 2 - 0.45, 0.0, 0.35, 0.9, width * 0.95, 0.8)
    _wheels(sb, label, (length / 2 - 0.9, -length / 2 + 1.0), width / 2 - 0.17, 0.35)
    return _template(label, sb)


def truck_template(rng: np.random.Generator) -> Template:
    sb = ShapeBuilder()
    width = float(rng.uniform(2.3, 2.55))
    cab_l, cargo_l = float(rng.uniform(2.0, 2.4)), float(rng.uniform(4.5, 8.0))
    cab_h, cargo_h = float(rng.uniform(2.6, 3.1)), float(rng.uniform(3.0, 3.8))
    total = cab_l + 0.3 + cargo_l
    front = total / 2
    paint = float(rng.uniform(20, 90))
    sb.box(C.TRUCK, paint, front - cab_l / 2, 0.0, 0.45, cab_l, width, cab_h - 0.45)
    sb.box(
        C.TRUCK,
        float(rng.uniform(30, 90)),
        front - cab_l - 0.3 - cargo_l / 2,
        0.0,
        0.95,
        cargo_l,
        width,
        cargo_h - 0.95,
    )
    sb.box(C.TRUCK, 25.0, front - cab_l - 0.15 - cargo_l / 2, 0.0, 0.45, cargo_l + 0.3, width * 0.6, 0.5)
    _wheels(sb, C.TRUCK, (front - 1.1, -total / 2 + 1.6, -total / 2 + 0.55), width / 2 - 0.2, 0.48, 0.32)
    return _template(C.TRUCK, sb)


def bus_template(rng: np.random.Generator, bendy: bool = False) -> Template:
    sb = ShapeBuilder()
    label = C.BUS_BENDY if bendy else C.BUS_RIGID
    width, height = 2.55, float(rng.uniform(3.0, 3.35))
    paint = float(rng.uniform(30, 90))
    if bendy:
        a, b = 9.6, 7.6
        total = a + 0.7 + b
        sb.box(label, paint, total / 2 - a / 2, 0.0, 0.32, a, width, height - 0.32)
        sb.box(label, 20.0, total / 2 - a - 0.35, 0.0, 0.5, 0.8, width * 0.9, height - 0.7)
        sb.box(label, paint, -total / 2 + b / 2, 0.0, 0.32, b, width, height - 0.32)
        _wheels(sb, label, (total / 2 - 2.6, total / 2 - a + 1.0, -total / 2 + 1.8), width / 2 - 0.2, 0.5, 0.3)
    else:
        total = float(rng.uniform(10.5, 12.5))
        sb.box(label, paint, 0.0, 0.0, 0.32, total, width, height - 0.32)
        _wheels(sb, label, (total / 2 - 2.6, -total / 2 + 2.8), width / 2 - 0.2, 0.5, 0.3)
    return _template(label, sb)


def trailer_template(rng: np.random.Generator) -> Template:
    sb = ShapeBuilder()
    length, width, height = float(rng.uniform(7.0, 12.0)), 2.5, float(rng.uniform(3.5, 4.0))
    sb.box(C.TRAILER, float(rng.uniform(35, 95)), 0.0, 0.0, 1.15, length, width, height - 1.15)
    _wheels(sb, C.TRAILER, (-length / 2 + 1.0, -length / 2 + 2.3), width / 2 - 0.25, 0.5, 0.3)
    for y in (-0.8, 0.8):
        sb.box(C.TRAILER, 25.0, length / 2 - 1.6, y, 0.0, 0.15, 0.15, 1.15)
    return _template(C.TRAILER, sb)


def construction_template(rng: np.random.Generator) -> Template:
    """An excavator: tracks, turntable body, cab, a boom of stepped boxes and a bucket."""
    sb = ShapeBuilder()
    paint = float(rng.uniform(60, 110))
    for y in (-1.0, 1.0):
        sb.box(C.CONSTRUCTION_VEHICLE, 12.0, -0.2, y, 0.0, 3.6, 0.6, 0.85)
    sb.box(C.CONSTRUCTION_VEHICLE, paint, -0.5, 0.0, 0.85, 3.0, 2.5, 1.2)
    sb.box(C.CONSTRUCTION_VEHICLE, paint * 0.7, 0.4, 0.6, 2.05, 1.0, 1.0, 1.5)
    for x, z, h in ((1.4, 1.6, 0.9), (2.2, 2.3, 0.7), (3.0, 2.1, 0.7), (3.6, 1.3, 1.0)):
        sb.box(C.CONSTRUCTION_VEHICLE, paint, x, -0.2, z, 0.9, 0.4, h)
    sb.box(C.CONSTRUCTION_VEHICLE, 30.0, 3.8, -0.2, 0.2, 0.7, 1.0, 1.0)
    return _template(C.CONSTRUCTION_VEHICLE, sb)


def _rider(sb: ShapeBuilder, label: int, x: float, seat: float, refl: float) -> None:
    sb.ellipsoid(label, refl, x, 0.0, seat + 0.32, 0.2, 0.22, 0.32)
    sb.ellipsoid(label, 35.0, x + 0.08, 0.0, seat + 0.78, 0.13, 0.12, 0.14)
    for y in (-0.17, 0.17):
        sb.box(label, refl, x + 0.25, y, seat - 0.45, 0.45, 0.14, 0.5)


def motorcycle_template(rng: np.random.Generator, rider: bool) -> Template:
    sb = ShapeBuilder()
    length = float(rng.uniform(1.9, 2.2))
    paint = float(rng.uniform(15, 80))
    sb.box(C.MOTORCYCLE, paint, 0.0, 0.0, 0.35, length - 0.5, 0.42, 0.55)
    for x in (length / 2 - 0.32, -length / 2 + 0.32):
        sb.box(C.MOTORCYCLE, 8.0, x, 0.0, 0.0, 0.62, 0.14, 0.62)
    sb.box(C.MOTORCYCLE, 30.0, length / 2 - 0.45, 0.0, 1.0, 0.08, 0.75, 0.06)
    if rider:
        _rider(sb, C.MOTORCYCLE, -0.15, 0.85, float(rng.uniform(10, 50)))
    return _template(C.MOTORCYCLE, sb, rider)


def bicycle_template(rng: np.random.Generator, rider: bool) -> Template:
    sb = ShapeBuilder()
    paint = float(rng.uniform(15, 70))
    for x in (0.54, -0.54):
        sb.box(C.BICYCLE, 10.0, x, 0.0, 0.0, 0.68, 0.05, 0.68, 0.0, 0.45)
    sb.box(C.BICYCLE, paint, 0.0, 0.0, 0.52, 1.05, 0.06, 0.1)
    sb.box(C.BICYCLE, paint, -0.12, 0.0, 0.34, 0.08, 0.06, 0.5)
    sb.box(C.BICYCLE, 25.0, 0.48, 0.0, 0.98, 0.06, 0.6, 0.05)
    if rider:
        _rider(sb, C.BICYCLE, -0.12, 0.95, float(rng.uniform(10, 50)))
    return _template(C.BICYCLE, sb, rider)


def pedestrian_template(rng: np.random.Generator, label: int, moving: bool) -> Template:
    sb = ShapeBuilder()
    h = float(rng.uniform(1.0, 1.38) if label == C.CHILD else rng.uniform(1.55, 1.95))
    cloth = float(rng.uniform(170, 210)) if label == C.CONSTRUCTION_WORKER else float(rng.uniform(8, 60))
    swing = 0.2 * h / 1.75 if moving else 0.0
    leg = 0.47 * h
    for y, sgn in ((-0.1, 1.0), (0.1, -1.0)):
        sb.frustum(label, float(rng.uniform(8, 40)), 0.0, y * h / 1.75, 0.0, leg, 0.065, 0.085, swing * sgn)
    sb.ellipsoid(label, cloth, 0.0, 0.0, 0.66 * h, 0.14, 0.21 * h / 1.75, 0.2 * h)
    for y, sgn in ((-0.26, -1.0), (0.26, 1.0)):
        sb.ellipsoid(label, cloth, 0.0, y * h / 1.75, 0.6 * h, 0.055, 0.055, 0.15 * h, 0.0, 0.0, 0.6 * swing * sgn)
    sb.ellipsoid(label, 35.0, 0.0, 0.0, 0.93 * h, 0.1, 0.09, 0.11)
    return _template(label, sb)


def barrier_template(rng: np.random.Generator) -> Template:
    sb = ShapeBuilder()
    length = float(rng.uniform(1.9, 2.5))
    if rng.random() < 0.6:  # concrete jersey barrier
        refl = float(rng.uniform(35, 55))
        sb.box(C.BARRIER, refl, 0.0, 0.0, 0.0, length, 0.6, 0.3)
        sb.box(C.BARRIER, refl, 0.0, 0.0, 0.3, length, 0.32, float(rng.uniform(0.5, 0.7)))
    else:  # striped plastic barrier on feet
        sb.box(C.BARRIER, float(rng.uniform(90, 150)), 0.0, 0.0, 0.45, length, 0.08, 0.55)
        for x in (-length / 2 + 0.15, length / 2 - 0.15):
            sb.box(C.BARRIER, 30.0, x, 0.0, 0.0, 0.1, 0.5, 0.45)
    return _template(C.BARRIER, sb)


def cone_template(rng: np.random.Generator) -> Template:
    sb = ShapeBuilder()
    height = float(rng.uniform(0.65, 0.9))
    sb.box(C.TRAFFIC_CONE, 40.0, 0.0, 0.0, 0.0, 0.4, 0.4, 0.04)
    sb.frustum(C.TRAFFIC_CONE, float(rng.uniform(90, 140)), 0.0, 0.0, 0.04, height, 0.17, 0.03)
    return _template(C.TRAFFIC_CONE, sb)


def dog_template(rng: np.random.Generator) -> Template:
    sb = ShapeBuilder()
    s = float(rng.uniform(0.7, 1.2))
    fur = float(rng.uniform(10, 50))
    sb.ellipsoid(C.ANIMAL, fur, 0.0, 0.0, 0.45 * s, 0.36 * s, 0.13 * s, 0.15 * s)
    for x, sgn in ((0.22, 1.0), (-0.22, -1.0)):
        for y in (-0.08, 0.08):
            sb.frustum(C.ANIMAL, fur, x * s, y * s, 0.0, 0.38 * s, 0.035, 0.035, 0.08 * sgn)
    sb.ellipsoid(C.ANIMAL, fur, 0.38 * s, 0.0, 0.62 * s, 0.12 * s, 0.08 * s, 0.08 * s)
    return _template(C.ANIMAL, sb)


def small_object_template(rng: np.random.Generator, label: int) -> Template:
    """Bins, strollers, wheelchairs, scooters, debris and bicycle racks."""
    sb = ShapeBuilder()
    if label == C.PUSHABLE_PULLABLE:
        sb.box(label, float(rng.uniform(20, 70)), 0.0, 0.0, 0.0, 0.62, 0.72, float(rng.uniform(0.95, 1.1)))
    elif label == C.STROLLER:
        sb.box(label, float(rng.uniform(15, 50)), 0.0, 0.0, 0.3, 0.8, 0.55, 0.55)
        sb.box(label, 20.0, -0.45, 0.0, 0.85, 0.08, 0.5, 0.25)
        _wheels(sb, label, (0.3, -0.3), 0.24, 0.14, 0.05)
    elif label == C.WHEELCHAIR:
        sb.box(label, 20.0, 0.0, 0.0, 0.45, 0.5, 0.55, 0.1)
        sb.box(label, 20.0, -0.25, 0.0, 0.55, 0.08, 0.55, 0.5)
        for y in (-0.3, 0.3):
            sb.box(label, 10.0, -0.05, y, 0.0, 0.6, 0.04, 0.6)
        sb.ellipsoid(label, float(rng.uniform(10, 50)), 0.0, 0.0, 0.85, 0.16, 0.2, 0.3)
        sb.ellipsoid(label, 35.0, 0.02, 0.0, 1.3, 0.1, 0.09, 0.11)
    elif label == C.PERSONAL_MOBILITY:
        sb.box(label, 25.0, 0.0, 0.0, 0.08, 1.0, 0.2, 0.08)
        sb.box(label, 25.0, 0.45, 0.0, 0.16, 0.05, 0.05, 0.9)
        cloth = float(rng.uniform(8, 60))
        for y in (-0.1, 0.1):
            sb.frustum(label, cloth, -0.05, y, 0.16, 0.95, 0.065, 0.085)
        sb.ellipsoid(label, cloth, -0.05, 0.0, 1.3, 0.14, 0.21, 0.33)
        sb.ellipsoid(label, 35.0, -0.05, 0.0, 1.78, 0.1, 0.09, 0.11)
    elif label == C.DEBRIS:
        sb.box(
            label,
            float(rng.uniform(10, 60)),
            0.0,
            0.0,
            0.0,
            float(rng.uniform(0.25, 1.0)),
            float(rng.uniform(0.2, 0.8)),
            float(rng.uniform(0.08, 0.35)),
            float(rng.uniform(0, np.pi)),
        )
    elif label == C.BICYCLE_RACK:
        length = float(rng.uniform(2.0, 3.0))
        sb.box(label, 60.0, 0.0, 0.0, 0.7, length, 0.05, 0.06)
        for x in (-length / 2 + 0.05, length / 2 - 0.05):
            sb.box(label, 60.0, x, 0.0, 0.0, 0.05, 0.05, 0.7)
    else:
        raise ValueError(f"no small-object template for general class {label}")
    return _template(label, sb)


# --------------------------------------------------------------------------------------------
# Actors and their motion


@dataclass(frozen=True)
class Actor:
    template: Template
    path: np.ndarray  # (P, 2) polyline in the grid frame; one point: it stands still
    speed: float = 0.0  # m/s along the path, after start_time
    start_time: float = 0.0
    offset: float = 0.0  # arc length at start_time
    yaw: float = 0.0  # heading of a one-point path
    stride: float = 0.0  # metres per gait cycle, for the legs' swing
    stopped: bool = False  # a vehicle halted in traffic rather than parked
    priority: int = 3

    @property
    def label(self) -> int:
        return self.template.label

    def is_moving(self, t: np.ndarray) -> np.ndarray:
        s = self.arc_length(t)
        length = _path_length(self.path)
        t = np.asarray(t, dtype=np.float64)
        return (self.speed > 0) & (t >= self.start_time) & (s < length)

    def arc_length(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        s = self.offset + self.speed * np.maximum(t - self.start_time, 0.0)
        return np.clip(s, 0.0, _path_length(self.path))

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, yaw, arc length) at times t."""
        t = np.asarray(t, dtype=np.float64)
        if self.path.shape[0] == 1:
            n = t.shape
            return (np.full(n, self.path[0, 0]), np.full(n, self.path[0, 1]), np.full(n, self.yaw), np.zeros(n))
        s = self.arc_length(t)
        seg = np.diff(self.path, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        starts = np.concatenate([[0.0], np.cumsum(seg_len)])
        i = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(seg_len) - 1)
        f = (s - starts[i]) / np.maximum(seg_len[i], 1e-9)
        x = self.path[i, 0] + f * seg[i, 0]
        y = self.path[i, 1] + f * seg[i, 1]
        yaw = np.arctan2(seg[i, 1], seg[i, 0])
        return x, y, yaw, s

    def attribute(self, t: float) -> str | None:
        """The nuScenes attribute name at time t."""
        label = self.label
        if label in CYCLE_LABELS:
            return "cycle.with_rider" if self.template.rider else "cycle.without_rider"
        moving = bool(self.is_moving(np.array([t]))[0])
        if label in VEHICLE_LABELS:
            if moving:
                return "vehicle.moving"
            return "vehicle.stopped" if self.stopped else "vehicle.parked"
        if label in PEDESTRIAN_LABELS:
            return "pedestrian.moving" if moving else "pedestrian.standing"
        return None


def _path_length(path: np.ndarray) -> float:
    if path.shape[0] < 2:
        return 0.0
    d = np.diff(path, axis=0)
    return float(np.hypot(d[:, 0], d[:, 1]).sum())


@dataclass
class Actors:
    """The scene's actors and their shapes packed for fast placement at any time."""

    actors: list[Actor]
    _rows: np.ndarray = field(init=False, repr=False)
    _owner: np.ndarray = field(init=False, repr=False)
    _shapes: Shapes = field(init=False, repr=False)

    def __post_init__(self) -> None:
        parts = [a.template.shapes.with_actor(i) for i, a in enumerate(self.actors)]
        self._shapes = Shapes.concat(parts)
        self._rows = self._shapes.rows
        self._owner = self._shapes.actor
        self._stride = np.array([max(a.stride, 1e-6) for a in self.actors])
        self._box_center = np.array([a.template.box_center for a in self.actors], dtype=np.float64).reshape(-1, 3)
        self._box_size = np.array([a.template.box_size for a in self.actors], dtype=np.float64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.actors)

    def track(self, times: np.ndarray, ground: Ground) -> None:
        """Compute every actor's pose at these times once; later calls at these times only look them up."""
        times = np.asarray(times, dtype=np.float64)
        n = len(self.actors)
        x, y, yaw, s = (np.empty((n, times.size)) for _ in range(4))
        for i, a in enumerate(self.actors):
            x[i], y[i], yaw[i], s[i] = a.pose(times)
        z = ground.height_at(x, y).astype(np.float64) if n else np.zeros((0, times.size))
        self._track = {float(t): k for k, t in enumerate(times)}
        self._track_poses = (x, y, yaw, s, z)

    def poses(self, t: float, ground: Ground) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, yaw, arc length, ground height) of every actor at time t."""
        k = getattr(self, "_track", {}).get(float(t))
        if k is not None:
            return tuple(a[:, k] for a in self._track_poses)  # type: ignore[return-value]
        x = np.empty(len(self.actors))
        y, yaw, s = np.empty_like(x), np.empty_like(x), np.empty_like(x)
        tt = np.array([t])
        for i, a in enumerate(self.actors):
            px, py, pyaw, ps = a.pose(tt)
            x[i], y[i], yaw[i], s[i] = px[0], py[0], pyaw[0], ps[0]
        return x, y, yaw, s, ground.height_at(x, y).astype(np.float64)

    def shapes_at(self, t: float, ground: Ground) -> Shapes:
        if not self.actors:
            return Shapes.empty()
        x, y, yaw, s, z = self.poses(t, ground)
        phase = 2.0 * np.pi * s / self._stride
        o = self._owner
        rows = place_rows(self._rows, x[o], y[o], z[o], yaw[o], phase[o])
        return Shapes(rows, self._shapes.label, self._shapes.actor, self._shapes.reflectivity)

    def boxes_at(self, t: float, ground: Ground) -> np.ndarray:
        """Annotation boxes (A, 7): centre x, y, z, width, length, height, yaw; grid frame."""
        x, y, yaw, _, z = self.poses(t, ground)
        c, s = np.cos(yaw), np.sin(yaw)
        cx, cy, cz = self._box_center.T
        return np.stack([x + c * cx - s * cy, y + s * cx + c * cy, z + cz, *self._box_size.T, yaw], axis=1)


# --------------------------------------------------------------------------------------------
# Placing the actors


def _static(template: Template, x: float, y: float, yaw: float, priority: int, stopped: bool = False) -> Actor:
    return Actor(template, np.array([[x, y]]), yaw=yaw, priority=priority, stopped=stopped)


def _line(
    template: Template,
    street: Street,
    lateral: float,
    along: float,
    direction: int,
    speed: float,
    priority: int,
    stride: float = 0.0,
    reach: float = 2000.0,
) -> Actor:
    p0 = street.point(along, lateral)
    p1 = street.point(along + direction * reach, lateral)
    return Actor(template, np.array([p0, p1]), speed=speed, stride=stride, priority=priority)


def place_showcase(rng: np.random.Generator, world: World) -> list[Actor]:
    """One object of every challenge thing class along the first 60 m of the start street."""
    sc = world.showcase
    st, side, s0 = sc.street, sc.ego_side, sc.start
    heading = st.heading(1)  # the ego's side parks in the ego's direction
    out: list[Actor] = []
    park = st.parking_offset(side)
    a = s0 + PARKING_SHOWCASE[0] + 17.0  # leave the island and the first metres free
    for make in (
        lambda: motorcycle_template(rng, False),
        lambda: car_template(rng),
        lambda: truck_template(rng),
        lambda: trailer_template(rng),
        lambda: bus_template(rng),
    ):
        t = make()
        a += float(rng.uniform(1.2, 2.5)) + t.length / 2
        stopped = t.label == C.BUS_RIGID
        out.append(_static(t, *st.point(a, park + side * float(rng.uniform(-0.1, 0.1))), heading, 0, stopped))
        a += t.length / 2
    # bicycle rack and bicycles on the ego-side walkway
    near, far = st.walkway
    rack = small_object_template(rng, C.BICYCLE_RACK)
    ra = s0 + (RACK_WINDOW[0] + RACK_WINDOW[1]) / 2
    # the rack at the verge's edge, the bicycles beside it: footprints 0.72 m apart do not collide
    out.append(_static(rack, *st.point(ra, side * (near - 0.1)), heading, 0))
    for k in range(int(rng.integers(1, 3)) + 1):
        bike = bicycle_template(rng, False)
        out.append(_static(bike, *st.point(s0 + RACK_WINDOW[0] + 1.2 + 2.2 * k, side * (near + 0.62)), heading, 0))
    # pedestrians on the ego-side sidewalk (beyond the bicycles), walking both ways, one standing
    walk = side * (far - 0.55)
    for along, direction, speed in ((s0 + 26.0, -1, 1.3), (s0 + 1.0, 1, 1.1)):
        t = pedestrian_template(rng, C.ADULT, True)
        out.append(_line(t, st, walk, along, direction, speed * float(rng.uniform(0.9, 1.1)), 0, stride=1.4))
    # the standing one behind the start, where the walkers come by late if at all
    standing = pedestrian_template(rng, C.ADULT, False)
    out.append(_static(standing, *st.point(s0 - 6.0, side * (far - 0.5)), heading + np.pi / 2, 0))
    # work zone on the other side: barriers along the parking lane edge, cones in front, an excavator and workers
    other = -side
    inner = st.median / 2 + st.lanes * st.lane_width
    z0, z1 = s0 + WORKZONE_WINDOW[0] + 1.0, s0 + WORKZONE_WINDOW[1] - 2.0
    a = z0
    while True:
        t = barrier_template(rng)
        if a + t.length > z1:
            break
        out.append(_static(t, *st.point(a + t.length / 2, other * (inner + 0.4)), heading, 0))
        a += t.length + float(rng.uniform(0.4, 0.8))
    a = z0 + 0.5
    while a < z1:
        out.append(_static(cone_template(rng), *st.point(a, other * (inner - 0.55)), 0.0, 0))
        a += float(rng.uniform(2.5, 3.5))
    digger = construction_template(rng)
    out.append(
        _static(digger, *st.point(s0 + 21.0, other * (st.half_road + 0.7)), heading + float(rng.uniform(-0.1, 0.1)), 0)
    )
    for along in (s0 + 13.0, s0 + 30.0):
        worker = pedestrian_template(rng, C.CONSTRUCTION_WORKER, False)
        yaw = heading + float(rng.choice([0.0, np.pi])) + float(rng.uniform(-0.2, 0.2))
        out.append(_static(worker, *st.point(along, other * (inner + 1.6)), yaw, 0))
    return out


def _vehicle_template(rng: np.random.Generator, moving: bool) -> Template:
    u = rng.random()
    if moving:
        if u < 0.74:
            return car_template(rng)
        if u < 0.83:
            return truck_template(rng)
        if u < 0.89:
            return bus_template(rng, bendy=rng.random() < 0.25)
        if u < 0.95:
            return motorcycle_template(rng, True)
        if u < 0.97:
            return van_template(rng, C.AMBULANCE)
        if u < 0.985:
            return car_template(rng, C.POLICE_CAR)
        return construction_template(rng)
    if u < 0.84:
        return car_template(rng)
    if u < 0.9:
        return truck_template(rng)
    if u < 0.95:
        return motorcycle_template(rng, False)
    if u < 0.98:
        return trailer_template(rng)
    return car_template(rng, C.POLICE_CAR)


def _streets_in_view(world: World) -> list[Street]:
    x0, y0, x1, y1 = world.bounds
    out = []
    for st in world.grid.along_x + world.grid.along_y:
        lo, hi = (y0, y1) if st.axis == 0 else (x0, x1)
        if lo - st.half_width < st.coord < hi + st.half_width:
            out.append(st)
    return out


def place_traffic(
    rng: np.random.Generator,
    world: World,
    ego_xy: np.ndarray,
    times: np.ndarray,
    traffic: str,
) -> list[Actor]:
    """Parked and moving vehicles, cyclists, pedestrians and small objects near the ego's route.

    ego_xy: the ego's positions (T, 2) at `times`.
    """
    density = TRAFFIC_DENSITY[traffic]
    grid = world.grid
    sc = world.showcase
    x0, y0, x1, y1 = world.bounds
    out: list[Actor] = []
    obstacles = world.obstacles

    def clear_of_obstacles(x: float, y: float, r: float) -> bool:
        if obstacles.shape[0] == 0:
            return True
        d2 = (obstacles[:, 0] - x) ** 2 + (obstacles[:, 1] - y) ** 2
        return bool(np.all(d2 > (obstacles[:, 2] + r + 0.3) ** 2))

    for st in _streets_in_view(world):
        lo, hi = (x0, x1) if st.axis == 0 else (y0, y1)
        is_start = st is sc.street
        clear = (sc.start + START_CLEAR[0], sc.start + START_CLEAR[1])
        # parked at the kerbs
        if st.parking > 0:
            for side in (-1, 1):
                direction = 1 if grid.lane_side(st.axis, 1) == side else -1
                reserved = []
                if is_start:
                    if side == sc.ego_side:
                        reserved.append((sc.start + PARKING_SHOWCASE[0], sc.start + PARKING_SHOWCASE[1]))
                    else:
                        reserved.append((sc.start + WORKZONE_WINDOW[0] - 2, sc.start + WORKZONE_WINDOW[1] + 2))
                a = lo
                while a < hi:
                    if rng.random() > 0.5 * density:
                        a += float(rng.uniform(4, 16))
                        continue
                    t = _vehicle_template(rng, False)
                    center = a + float(rng.uniform(1.0, 3.5)) + t.length / 2
                    a = center + t.length / 2
                    if grid.in_crossing_width(st, np.array([center]), 3.0 + t.length / 2)[0]:
                        continue
                    if any(r0 - t.length / 2 < center < r1 + t.length / 2 for r0, r1 in reserved):
                        continue
                    lat = st.parking_offset(side) + side * float(rng.uniform(-0.12, 0.12))
                    x, y = st.point(center, lat)
                    yaw = st.heading(direction) + float(rng.uniform(-0.03, 0.03))
                    out.append(_static(t, x, y, yaw, 1))
        # moving traffic, one speed per lane so that nobody runs into the car ahead
        for direction in (-1, 1):
            side = grid.lane_side(st.axis, direction)
            for lane in range(st.lanes):
                speed = float(rng.uniform(5.0, 13.0))
                lat = st.lane_offset(side, lane)
                a = lo - 150.0 if direction > 0 else lo - 50.0
                end = hi + 50.0 if direction > 0 else hi + 150.0
                while a < end:
                    a += float(rng.exponential(45.0 / density)) + 10.0
                    t = _vehicle_template(rng, True)
                    a += t.length
                    if is_start and clear[0] < a < clear[1]:
                        continue  # keep the view of the showcase free at the start
                    out.append(_line(t, st, lat + float(rng.uniform(-0.15, 0.15)), a, direction, speed, 3))
            if rng.random() < 0.45 * density:  # a cyclist at the edge of the outer lane
                lat = st.lane_offset(side, st.lanes - 1) + side * (st.lane_width / 2 - 0.45)
                out.append(
                    _line(
                        bicycle_template(rng, True),
                        st,
                        lat,
                        float(rng.uniform(lo, hi)),
                        direction,
                        float(rng.uniform(3.5, 6.5)),
                        3,
                    )
                )
        # pedestrians: each sidewalk has two walking lines, one per direction, one speed per line
        near, far = st.walkway
        for side in (-1, 1):
            lines = [near + 0.6, far - 0.6] if far - near >= 2.4 else [(near + far) / 2]
            for k, off in enumerate(lines):
                direction = (1 if k == 0 else -1) * (1 if rng.random() < 0.5 else -1)
                speed = float(rng.uniform(1.0, 1.5))
                a = lo
                while a < hi:
                    a += float(rng.exponential(22.0 / density)) + 3.0
                    u = rng.random()
                    label = (
                        C.ADULT
                        if u < 0.84
                        else C.CHILD
                        if u < 0.95
                        else C.POLICE_OFFICER
                        if u < 0.97
                        else C.CONSTRUCTION_WORKER
                    )
                    ped = _line(
                        pedestrian_template(rng, label, True), st, side * off, a, direction, speed, 2, stride=1.4
                    )
                    out.append(ped)
                    v = rng.random()
                    companion = None
                    if v < 0.05:
                        companion = (dog_template(rng), 0.0, 0.7)
                    elif v < 0.09:
                        companion = (small_object_template(rng, C.STROLLER), 0.95, 0.0)
                    elif v < 0.1:
                        companion = (small_object_template(rng, C.WHEELCHAIR), -1.4, 0.0)
                    if companion is not None:
                        tmpl, ahead, beside = companion
                        lat = side * (off - beside) if beside else side * off
                        out.append(_line(tmpl, st, lat, a + direction * ahead, direction, speed, 2, stride=0.7))
            if rng.random() < 0.15 * density:  # a scooter on the far line
                out.append(
                    _line(
                        small_object_template(rng, C.PERSONAL_MOBILITY),
                        st,
                        side * lines[-1],
                        float(rng.uniform(lo, hi)),
                        1 if rng.random() < 0.5 else -1,
                        3.0,
                        3,
                    )
                )
            # bins on the furniture line, a rack now and then, and some standing people
            a = lo
            while a < hi:
                a += float(rng.uniform(25, 60)) / density
                if grid.in_crossing_width(st, np.array([a]), 2.0)[0]:
                    continue
                x, y = st.point(a, side * st.furniture)
                u = rng.random()
                if u < 0.55 and clear_of_obstacles(x, y, 0.5):
                    out.append(_static(small_object_template(rng, C.PUSHABLE_PULLABLE), x, y, st.heading(1), 1))
                elif u < 0.7 and clear_of_obstacles(x, y, 1.6):
                    rack = small_object_template(rng, C.BICYCLE_RACK)
                    out.append(_static(rack, x, y, st.heading(1), 1))
                    if rng.random() < 0.7:
                        bx, by = st.point(a, side * (st.furniture + 0.45))
                        out.append(_static(bicycle_template(rng, False), bx, by, st.heading(1), 1))
                elif clear_of_obstacles(x, y, 0.4):
                    label = C.ADULT if rng.random() < 0.9 else C.CHILD
                    out.append(
                        _static(pedestrian_template(rng, label, False), x, y, float(rng.uniform(-np.pi, np.pi)), 2)
                    )
        # debris on the road edge
        if rng.random() < 0.25 * density:
            side = 1 if rng.random() < 0.5 else -1
            lat = side * (st.half_road - 0.4)
            out.append(
                _static(small_object_template(rng, C.DEBRIS), *st.point(float(rng.uniform(lo, hi)), lat), 0.0, 4)
            )
    # parking lots
    for x, y, yaw in world.parking_spots:
        if rng.random() < 0.55 * density:
            out.append(_static(car_template(rng), float(x), float(y), float(yaw) + float(rng.uniform(-0.05, 0.05)), 1))
    # a police officer at some crossings
    for sx in grid.along_y:
        for sy in grid.along_x:
            if x0 < sx.coord < x1 and y0 < sy.coord < y1 and rng.random() < 0.2 * density:
                cx = sx.coord + (1 if rng.random() < 0.5 else -1) * (sx.half_road + 1.0)
                cy = sy.coord + (1 if rng.random() < 0.5 else -1) * (sy.half_road + 1.0)
                out.append(
                    _static(
                        pedestrian_template(rng, C.POLICE_OFFICER, False), cx, cy, float(rng.uniform(-np.pi, np.pi)), 2
                    )
                )
    return [a for a in out if _comes_near(a, ego_xy, times)]


def _comes_near(actor: Actor, ego_xy: np.ndarray, times: np.ndarray) -> bool:
    """Whether the actor comes near enough to matter at some time (farther, a 32-beam LiDAR gives it only
    a handful of points): moving vehicles within 70 m, parked ones 40 m, smaller things 30 m."""
    if actor.label in VEHICLE_LABELS or actor.label == C.MOTORCYCLE:
        reach = MOVING_VEHICLE_REACH if actor.speed > 0 else PARKED_VEHICLE_REACH
    else:
        reach = SMALL_REACH
    x, y, _, _ = actor.pose(times)
    d2 = (x - ego_xy[:, 0]) ** 2 + (y - ego_xy[:, 1]) ** 2
    return bool(d2.min() <= reach * reach)


# --------------------------------------------------------------------------------------------
# Overlaps


def _footprints(actors: list[Actor], times: np.ndarray):
    n, t = len(actors), len(times)
    x, y, yaw = np.empty((n, t)), np.empty((n, t)), np.empty((n, t))
    hl, hw = np.empty(n), np.empty(n)
    for i, a in enumerate(actors):
        px, py, pyaw, _ = a.pose(times)
        cx, cy, _ = a.template.box_center
        c, s = np.cos(pyaw), np.sin(pyaw)
        x[i], y[i], yaw[i] = px + c * cx - s * cy, py + s * cx + c * cy, pyaw
        hw[i], hl[i] = a.template.box_size[0] / 2, a.template.box_size[1] / 2
    return x, y, yaw, hl, hw


def _overlap(xi, yi, ci, si, hli, hwi, xj, yj, cj, sj, hlj, hwj) -> np.ndarray:
    """Separating-axis test of oriented rectangles, vectorised over pairs."""
    dx, dy = xj - xi, yj - yi
    apart = np.zeros(np.shape(dx), dtype=bool)
    for ax, ay in ((ci, si), (-si, ci), (cj, sj), (-sj, cj)):
        ri = hli * np.abs(ci * ax + si * ay) + hwi * np.abs(-si * ax + ci * ay)
        rj = hlj * np.abs(cj * ax + sj * ay) + hwj * np.abs(-sj * ax + cj * ay)
        apart |= np.abs(dx * ax + dy * ay) > ri + rj
    return ~apart


def resolve_overlaps(
    actors: list[Actor], ego_pose: tuple[np.ndarray, np.ndarray, np.ndarray], times: np.ndarray
) -> list[Actor]:
    """Drop actors whose footprint meets the ego's or a higher-priority actor's at any sampled time.

    Footprints are the annotation boxes grown by 0.1 m, so kept boxes never touch."""
    if not actors:
        return []
    order = sorted(range(len(actors)), key=lambda i: (actors[i].priority, i))
    ordered = [actors[i] for i in order]
    x, y, yaw, hl, hw = _footprints(ordered, times)
    hl, hw = hl + 0.1, hw + 0.1
    ex, ey, eyaw = ego_pose
    ecx, ecy = ex + np.cos(eyaw) * 1.3, ey + np.sin(eyaw) * 1.3  # the ego's centre is ahead of the rear axle
    # the ego as row 0, top priority
    x = np.vstack([ecx, x])
    y = np.vstack([ecy, y])
    yaw = np.vstack([eyaw, yaw])
    hl = np.concatenate([[EGO_LENGTH / 2 + 0.3], hl])
    hw = np.concatenate([[EGO_WIDTH / 2 + 0.3], hw])
    n = x.shape[0]
    rad = np.hypot(hl, hw)
    c, s = np.cos(yaw), np.sin(yaw)
    collide = np.zeros((n, n), dtype=bool)
    for k in range(x.shape[1]):
        d2 = (x[:, k, None] - x[None, :, k]) ** 2 + (y[:, k, None] - y[None, :, k]) ** 2
        cand = np.argwhere(np.triu(d2 < (rad[:, None] + rad[None, :]) ** 2, 1))
        if cand.size == 0:
            continue
        i, j = cand[:, 0], cand[:, 1]
        hit = _overlap(
            x[i, k], y[i, k], c[i, k], s[i, k], hl[i], hw[i], x[j, k], y[j, k], c[j, k], s[j, k], hl[j], hw[j]
        )
        collide[i[hit], j[hit]] = True
    collide |= collide.T
    kept = [0]
    for i in range(1, n):
        if not collide[i, kept].any():
            kept.append(i)
    return [ordered[i - 1] for i in kept[1:]][:MAX_ACTORS]
