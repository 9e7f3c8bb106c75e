"""The ego vehicle's drive: a route along the street grid (straight on or turning at crossings) and a
smoothly varying speed between about 5 and 12 m/s.

A route is a chain of straight segments and quarter-circle arcs, parametrised by arc length s. Turns
follow the lane lines: the arc is tangent to the lane the ego leaves and to the lane it enters, with
the largest radius that keeps it inside the crossing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lptpipe.data.synth.streets import Street, StreetGrid


@dataclass(frozen=True)
class Segment:
    x: float  # start point
    y: float
    heading: float  # yaw at the start
    length: float
    turn: int  # 0: straight, +1: left (counter-clockwise) arc, -1: right arc
    radius: float = 0.0


@dataclass(frozen=True)
class Route:
    segments: tuple[Segment, ...]

    @property
    def length(self) -> float:
        return float(sum(s.length for s in self.segments))

    def pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, yaw) at arc lengths s (clamped to the route)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        starts = np.cumsum([0.0] + [seg.length for seg in self.segments])
        idx = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(self.segments) - 1)
        x, y, yaw = np.empty_like(s), np.empty_like(s), np.empty_like(s)
        for i, seg in enumerate(self.segments):
            m = idx == i
            if not m.any():
                continue
            ds = s[m] - starts[i]
            if seg.turn == 0:
                x[m] = seg.x + ds * np.cos(seg.heading)
                y[m] = seg.y + ds * np.sin(seg.heading)
                yaw[m] = seg.heading
            else:
                sg, r, h = seg.turn, seg.radius, seg.heading
                cx = seg.x - sg * r * np.sin(h)
                cy = seg.y + sg * r * np.cos(h)
                phi = h + sg * ds / r
                x[m] = cx + sg * r * np.sin(phi)
                y[m] = cy - sg * r * np.cos(phi)
                yaw[m] = phi
        return x, y, np.arctan2(np.sin(yaw), np.cos(yaw))

    def polyline(self, step: float = 1.0) -> np.ndarray:
        """Points (n, 2) every `step` metres along the route."""
        s = np.append(np.arange(0.0, self.length, step), self.length)
        x, y, _ = self.pose(s)
        return np.stack([x, y], axis=1)


@dataclass(frozen=True)
class SpeedProfile:
    """v(t) = mean + amplitude * sin(2 pi t / period + phase)."""

    mean: float
    amplitude: float
    period: float
    phase: float

    def distance(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        w = 2.0 * np.pi / self.period
        return self.mean * t - self.amplitude / w * (np.cos(w * t + self.phase) - np.cos(self.phase))

    def speed(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        return self.mean + self.amplitude * np.sin(2.0 * np.pi * t / self.period + self.phase)


def random_speed(rng: np.random.Generator) -> SpeedProfile:
    mean = float(rng.uniform(6.5, 10.0))
    amplitude = float(rng.uniform(0.0, min(mean - 5.0, 12.0 - mean, 2.0)))
    return SpeedProfile(mean, amplitude, float(rng.uniform(8.0, 20.0)), float(rng.uniform(0, 2 * np.pi)))


def _next_crossing(grid: StreetGrid, street: Street, along: float, direction: int) -> Street | None:
    ahead = [c for c in grid.crossings(street) if (c.coord - along) * direction > c.half_road + 0.5]
    if not ahead:
        return None
    return min(ahead, key=lambda c: (c.coord - along) * direction)


def plan_route(rng: np.random.Generator, grid: StreetGrid, length: float, start_along: float) -> tuple[Route, int]:
    """A route of at least `length` metres starting on the start street (along x at y = 0) at x =
    start_along, heading +x. Returns the route and the ego's lane index on the start street."""
    street = next(s for s in grid.along_x if s.coord == 0.0)
    direction = 1
    lane = int(rng.integers(0, street.lanes))
    lateral = street.lane_offset(grid.lane_side(0, direction), lane)
    x, y = street.point(start_along, lateral)
    heading = street.heading(direction)
    along = start_along
    segments: list[Segment] = []
    total = 0.0
    while total < length:
        crossing = _next_crossing(grid, street, along, direction)
        if crossing is None:  # the grid ends: drive straight on
            segments.append(Segment(x, y, heading, length - total + 1.0, 0))
            break
        choice = rng.choice(3, p=[0.4, 0.3, 0.3])  # straight, left, right
        if choice == 0:
            # straight through the crossing, to just past its far kerb
            end_along = crossing.coord + direction * (crossing.half_road + 1.0)
            seg_len = abs(end_along - along)
            segments.append(Segment(x, y, heading, seg_len, 0))
            total += seg_len
            x, y = x + seg_len * np.cos(heading), y + seg_len * np.sin(heading)
            along = end_along
            continue
        turn = 1 if choice == 1 else -1
        new_dir = (direction if turn == 1 else -direction) * (1 if street.axis == 0 else -1)
        new_lane = min(lane, crossing.lanes - 1)
        e_from = street.lane_offset(grid.lane_side(street.axis, direction), lane)
        e_to = crossing.lane_offset(grid.lane_side(crossing.axis, new_dir), new_lane)
        # Q: where the two lane lines cross; the arc starts r before Q and ends r after it.
        qx, qy = (
            (crossing.coord + e_to, street.coord + e_from)
            if street.axis == 0
            else (street.coord + e_from, crossing.coord + e_to)
        )
        d_before = e_to * direction + crossing.half_road
        d_after = street.half_road - e_from * new_dir
        r = max(3.5, min(d_before, d_after))
        hx, hy = np.cos(heading), np.sin(heading)
        sx, sy = qx - r * hx, qy - r * hy
        straight = (sx - x) * hx + (sy - y) * hy
        if straight > 0.0:
            segments.append(Segment(x, y, heading, straight, 0))
            total += straight
        arc = r * np.pi / 2
        segments.append(Segment(sx, sy, heading, arc, turn, r))
        total += arc
        heading = crossing.heading(new_dir)
        x, y = qx + r * np.cos(heading), qy + r * np.sin(heading)
        street, direction, lane = crossing, new_dir, new_lane
        along = x if street.axis == 0 else y
    return Route(tuple(segments)), lane
