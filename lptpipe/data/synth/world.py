"""The static layout of a synthetic scene: the ground raster and the stuff that stands on it.

Ground (a 0.2 m height raster with a class and a reflectivity per cell): roads with lane markings,
stop lines and zebra crossings (flat.driveable_surface), raised sidewalks with kerbs (flat.sidewalk),
grass verges, yards and parks with gentle relief (flat.terrain), raised medians, a kerb-extension
island near the start and rail corridors (flat.other), parking lots (driveable).
Static stuff (analytic shapes): buildings with annexes and setback towers, walls, fences, containers
and warehouses, street lights, signs and traffic lights (static.manmade); trees with trunks and
irregular multi-ellipsoid crowns, hedges, bushes (static.vegetation, porous to rays); clutter
(static.other).

Everything is laid out in the grid frame of the street grid; `World.grid_to_global` is the rigid
transform (a random rotation about z and an offset that keeps global coordinates positive) used for
the ego poses, boxes and the map mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from lptpipe.data.synth import classes as C
from lptpipe.data.synth.lidar import Ground
from lptpipe.data.synth.shapes import ShapeBuilder, Shapes
from lptpipe.data.synth.streets import Street, StreetGrid

CELL = 0.2  # ground raster resolution, metres
KERB = 0.15  # height of sidewalks, verges, medians and islands over the road
MAP_RESOLUTION = 0.1  # the devkit's MapMask assumes 0.1 m per pixel

# Showcase windows on the start street, in metres from the ego's start (see actors.place_showcase).
ISLAND_WINDOW = (-9.0, -2.5)  # kerb-extension island (flat.other) in the ego-side parking lane
RACK_WINDOW = (8.0, 17.0)  # ego-side sidewalk: bicycle rack and parked bicycles
PARKING_SHOWCASE = (-12.0, 64.0)  # ego-side parking lane: motorcycle, car, truck, trailer, bus
WORKZONE_WINDOW = (8.0, 36.0)  # opposite side: barriers, cones, construction vehicle, workers


@dataclass(frozen=True)
class Showcase:
    """Where the guaranteed objects go: the start street, its ego side and the ego's start."""

    street: Street
    ego_side: int  # lateral sign of the ego's lanes on the start street
    start: float  # the ego's start, along the start street (x)


@dataclass(frozen=True)
class World:
    grid: StreetGrid
    bounds: tuple[float, float, float, float]  # x0, y0, x1, y1 (grid frame)
    ground: Ground
    ground_hmax: float
    shapes: Shapes  # static stuff
    obstacles: np.ndarray  # (n, 3): x, y, radius of poles, trees and signs on sidewalks
    parking_spots: np.ndarray  # (n, 3): x, y, yaw of parking-lot bays
    showcase: Showcase
    grid_to_global: np.ndarray  # (3, 3) homogeneous 2-D transform

    @property
    def global_yaw(self) -> float:
        return float(np.arctan2(self.grid_to_global[1, 0], self.grid_to_global[0, 0]))

    def to_global(self, x, y, yaw=None) -> tuple:
        """Grid-frame positions (and yaws) in the global frame: (gx, gy) or (gx, gy, gyaw)."""
        m = self.grid_to_global
        gx = m[0, 0] * x + m[0, 1] * y + m[0, 2]
        gy = m[1, 0] * x + m[1, 1] * y + m[1, 2]
        if yaw is None:
            return gx, gy
        return gx, gy, yaw + self.global_yaw

    def global_extent(self) -> tuple[float, float]:
        """Width and height (metres) of the global area the map mask covers, from the origin."""
        x0, y0, x1, y1 = self.bounds
        gx, gy = self.to_global(np.array([x0, x1, x0, x1]), np.array([y0, y0, y1, y1]))
        return float(gx.max()) + 10.0, float(gy.max()) + 10.0


# --------------------------------------------------------------------------------------------
# Ground raster


class _Canvas:
    def __init__(self, bounds: tuple[float, float, float, float], rng: np.random.Generator) -> None:
        x0, y0, x1, y1 = bounds
        self.x0, self.y0 = x0, y0
        self.cols = int(np.ceil((x1 - x0) / CELL))
        self.rows = int(np.ceil((y1 - y0) / CELL))
        self.xc = x0 + (np.arange(self.cols) + 0.5) * CELL
        self.yc = y0 + (np.arange(self.rows) + 0.5) * CELL
        self.height = np.zeros((self.rows, self.cols), np.float32)
        self.label = np.full((self.rows, self.cols), C.TERRAIN, np.uint8)
        self.refl = np.zeros((self.rows, self.cols), np.float32)
        self.texture = rng.standard_normal((self.rows, self.cols)).astype(np.float32)

    def window(self, x0: float, x1: float, y0: float, y1: float) -> tuple[slice, slice] | None:
        c0, c1 = np.searchsorted(self.xc, x0, "left"), np.searchsorted(self.xc, x1, "right")
        r0, r1 = np.searchsorted(self.yc, y0, "left"), np.searchsorted(self.yc, y1, "right")
        if c1 <= c0 or r1 <= r0:
            return None
        return slice(r0, r1), slice(c0, c1)

    def paint(self, win, label: int, height, refl: float, texture: float, mask=None) -> None:
        if win is None:
            return
        rs, cs = win
        tex = self.texture[rs, cs]
        h = np.broadcast_to(np.asarray(height, np.float32), tex.shape)
        r = refl + texture * tex
        if mask is None:
            self.label[rs, cs] = label
            self.height[rs, cs] = h
            self.refl[rs, cs] = r
        else:
            mask = np.broadcast_to(mask, tex.shape)
            self.label[rs, cs][mask] = label
            self.height[rs, cs][mask] = h[mask]
            self.refl[rs, cs][mask] = r[mask]

    def paint_refl(self, win, refl: float, mask) -> None:
        """Road paint: reflectivity only, the class stays driveable surface."""
        if win is None:
            return
        rs, cs = win
        mask = np.broadcast_to(mask, self.refl[rs, cs].shape)
        self.refl[rs, cs][mask] = refl + 6.0 * self.texture[rs, cs][mask]

    def street_coords(self, street: Street, win) -> tuple[np.ndarray, np.ndarray]:
        """(lateral, along) of the window's cells, as arrays broadcastable to the window."""
        rs, cs = win
        if street.axis == 0:
            return (self.yc[rs] - street.coord)[:, None], self.xc[cs][None, :]
        return (self.xc[cs] - street.coord)[None, :], self.yc[rs][:, None]

    def street_window(self, street: Street, half: float, bounds) -> tuple[slice, slice] | None:
        x0, y0, x1, y1 = bounds
        if street.axis == 0:
            return self.window(x0, x1, street.coord - half, street.coord + half)
        return self.window(street.coord - half, street.coord + half, y0, y1)

    def smooth(self, rng: np.random.Generator, wavelength: float) -> np.ndarray:
        """A smooth field in [-1, 1] (sum of separable waves), for relief and patchy reflectivity."""
        out = np.zeros((self.rows, self.cols), np.float32)
        for _ in range(3):
            kx = 2 * np.pi / (wavelength * rng.uniform(0.6, 1.6))
            ky = 2 * np.pi / (wavelength * rng.uniform(0.6, 1.6))
            fx = np.sin(kx * self.xc + rng.uniform(0, 2 * np.pi)).astype(np.float32)
            fy = np.sin(ky * self.yc + rng.uniform(0, 2 * np.pi)).astype(np.float32)
            out += np.outer(fy, fx)
        return out / 3.0


def _paint_streets(cv: _Canvas, grid: StreetGrid, bounds, rng: np.random.Generator) -> None:
    all_streets = grid.along_x + grid.along_y
    asphalt = float(rng.uniform(7.0, 12.0))
    for st in all_streets:  # sidewalks first, so crossings overwrite them with road
        win = cv.street_window(st, st.half_width, bounds)
        if win is None:
            continue
        lat, along = cv.street_coords(st, win)
        band = np.abs(lat) > st.half_road
        cv.paint(win, C.SIDEWALK, KERB, float(rng.uniform(24, 34)), 2.5, band)
    for st in all_streets:  # grass verges, interrupted where a crossing street's sidewalk runs across
        if st.verge <= 0:
            continue
        win = cv.street_window(st, st.half_road + st.verge, bounds)
        if win is None:
            continue
        lat, along = cv.street_coords(st, win)
        verge = (np.abs(lat) > st.half_road) & ~grid.in_crossing_width(st, along, 0.0)
        cv.paint(win, C.TERRAIN, KERB + 0.02 * cv.texture[win], float(rng.uniform(16, 26)), 5.0, verge)
    for st in all_streets:
        win = cv.street_window(st, st.half_road, bounds)
        if win is None:
            continue
        cv.paint(win, C.DRIVEABLE, 0.0, asphalt, 1.8)
    for st in all_streets:
        win = cv.street_window(st, st.half_road, bounds)
        if win is None:
            continue
        lat, along = cv.street_coords(st, win)
        crossing = grid.in_intersection(st, along, 0.0)
        if st.median > 0:
            median = (np.abs(lat) <= st.median / 2) & ~grid.in_intersection(st, along, 1.0)
            cv.paint(win, C.OTHER_FLAT, KERB, float(rng.uniform(18, 26)), 3.0, median)
        _paint_markings(cv, grid, st, win, lat, along, crossing)


def _paint_markings(cv: _Canvas, grid: StreetGrid, st: Street, win, lat, along, crossing) -> None:
    paint = 62.0
    line = 0.16
    inner = st.median / 2
    marks = np.zeros(np.broadcast_shapes(lat.shape, along.shape), dtype=bool)
    if st.median <= 0:
        marks |= np.abs(np.abs(lat) - 0.12) < line / 2  # double centre line
    dashes = np.mod(along, 9.0) < 3.0
    for k in range(1, st.lanes):
        marks |= (np.abs(np.abs(lat) - (inner + k * st.lane_width)) < line / 2) & dashes
    if st.parking > 0:
        marks |= np.abs(np.abs(lat) - (inner + st.lanes * st.lane_width)) < line / 2
    marks &= ~crossing
    # Zebra crossings and stop lines just outside every crossing street's road.
    zebra = np.zeros_like(marks)
    stop = np.zeros_like(marks)
    for c in grid.crossings(st):
        d = np.abs(along - c.coord) - c.half_road
        zebra |= (d > 0.6) & (d < 3.6) & (np.mod(lat + st.half_road, 1.1) < 0.55) & (np.abs(lat) > inner)
        stop |= (d > 4.2) & (d < 4.6) & (np.abs(lat) > inner) & (np.abs(lat) < inner + st.lanes * st.lane_width)
    cv.paint_refl(win, paint, marks | zebra | stop)


# --------------------------------------------------------------------------------------------
# Static stuff


def _tree(sb: ShapeBuilder, rng: np.random.Generator, x: float, y: float, z: float, scale: float = 1.0) -> float:
    """A trunk and an irregular crown of 1-4 ellipsoids; returns the trunk radius."""
    r0 = float(rng.uniform(0.14, 0.32)) * scale
    crown_base = z + float(rng.uniform(1.8, 3.4)) * scale
    cr = float(rng.uniform(1.6, 3.6)) * scale
    top = crown_base + cr * 0.8
    sb.frustum(C.VEGETATION, float(rng.uniform(14, 24)), x, y, z, top, r0, r0 * 0.6)
    refl = float(rng.uniform(22, 40))
    por = float(rng.uniform(0.2, 0.45))
    sb.ellipsoid(
        C.VEGETATION,
        refl,
        x,
        y,
        crown_base + cr,
        cr,
        cr * rng.uniform(0.8, 1.2),
        cr * rng.uniform(0.8, 1.25),
        float(rng.uniform(0, np.pi)),
        por,
    )
    for _ in range(int(rng.integers(0, 4))):
        ox, oy = rng.uniform(-0.6, 0.6, 2) * cr
        oz = float(rng.uniform(0.3, 1.4)) * cr
        rr = cr * float(rng.uniform(0.45, 0.8))
        sb.ellipsoid(
            C.VEGETATION,
            refl,
            x + ox,
            y + oy,
            crown_base + oz,
            rr,
            rr * rng.uniform(0.7, 1.3),
            rr * rng.uniform(0.6, 1.1),
            float(rng.uniform(0, np.pi)),
            por,
        )
    return r0


def _hedge(sb: ShapeBuilder, rng: np.random.Generator, x0: float, y0: float, x1: float, y1: float, z: float) -> None:
    length = float(np.hypot(x1 - x0, y1 - y0))
    if length < 1.0:
        return
    yaw = float(np.arctan2(y1 - y0, x1 - x0))
    height = float(rng.uniform(0.6, 1.6))
    refl = float(rng.uniform(24, 38))
    n = max(1, int(length / 0.9))
    for i in range(n):
        f = (i + 0.5) / n
        h = height * float(rng.uniform(0.8, 1.15))
        sb.ellipsoid(
            C.VEGETATION,
            refl,
            x0 + f * (x1 - x0),
            y0 + f * (y1 - y0),
            z + h * 0.5,
            float(rng.uniform(0.55, 0.85)),
            float(rng.uniform(0.35, 0.6)),
            h * 0.55,
            yaw,
            0.15,
        )


def _street_light(sb: ShapeBuilder, rng: np.random.Generator, x: float, y: float, z: float, toward: float) -> None:
    h = float(rng.uniform(6.5, 9.0))
    sb.frustum(C.MANMADE, 40.0, x, y, z, z + h, 0.12, 0.08)
    arm = float(rng.uniform(1.2, 2.2))
    ax, ay = x + np.cos(toward) * arm / 2, y + np.sin(toward) * arm / 2
    sb.box(C.MANMADE, 40.0, ax, ay, z + h - 0.12, arm, 0.1, 0.1, toward)
    sb.box(C.MANMADE, 55.0, x + np.cos(toward) * arm, y + np.sin(toward) * arm, z + h - 0.3, 0.6, 0.3, 0.18, toward)


def _sign(sb: ShapeBuilder, x: float, y: float, z: float, facing: float, rng: np.random.Generator) -> None:
    sb.frustum(C.MANMADE, 35.0, x, y, z, z + 2.7, 0.04, 0.04)
    size = float(rng.uniform(0.6, 0.9))
    sb.box(C.MANMADE, float(rng.uniform(150, 230)), x, y, z + 2.0, 0.05, size, size, facing)


def _traffic_light(sb: ShapeBuilder, x: float, y: float, z: float, facing: float) -> None:
    sb.frustum(C.MANMADE, 35.0, x, y, z, z + 4.2, 0.11, 0.09)
    sb.box(C.MANMADE, 30.0, x, y, z + 3.0, 0.35, 0.35, 1.0, facing)


def _building(sb: ShapeBuilder, rng: np.random.Generator, x0: float, x1: float, y0: float, y1: float, z: float) -> None:
    w, d = x1 - x0, y1 - y0
    if w < 3.0 or d < 3.0:
        return
    tall = rng.random() < 0.15
    height = float(rng.uniform(14, 45) if tall else rng.uniform(5.0, 24.0))
    refl = float(rng.uniform(30, 75))
    sb.box(C.MANMADE, refl, (x0 + x1) / 2, (y0 + y1) / 2, z, w, d, height)
    if rng.random() < 0.25 and w > 8 and d > 8:  # a setback upper storey
        inset = float(rng.uniform(1.5, 3.0))
        sb.box(
            C.MANMADE,
            refl * 0.9,
            (x0 + x1) / 2,
            (y0 + y1) / 2,
            z + height,
            w - 2 * inset,
            d - 2 * inset,
            float(rng.uniform(3, 10)),
        )
    if rng.random() < 0.15:  # rooftop plant room
        sb.box(
            C.MANMADE,
            45.0,
            x0 + w * rng.uniform(0.3, 0.7),
            y0 + d * rng.uniform(0.3, 0.7),
            z + height,
            float(rng.uniform(2, 5)),
            float(rng.uniform(2, 5)),
            float(rng.uniform(1.5, 3)),
        )


@dataclass(frozen=True)
class _Side:
    """One side of a block: a frame with `along` running along the street and `inward` into the block."""

    ox: float
    oy: float
    ax: float
    ay: float
    nx: float
    ny: float
    length: float

    def rect(self, a0: float, a1: float, n0: float, n1: float) -> tuple[float, float, float, float]:
        xs = [self.ox + self.ax * a + self.nx * n for a in (a0, a1) for n in (n0, n1)]
        ys = [self.oy + self.ay * a + self.ny * n for a in (a0, a1) for n in (n0, n1)]
        return min(xs), max(xs), min(ys), max(ys)

    def point(self, a: float, n: float) -> tuple[float, float]:
        return self.ox + self.ax * a + self.nx * n, self.oy + self.ay * a + self.ny * n


def _block_sides(bx0, bx1, by0, by1, depth_ns: float) -> list[_Side]:
    w, h = bx1 - bx0, by1 - by0
    return [
        _Side(bx0, by0, 1, 0, 0, 1, w),  # south, facing the street below
        _Side(bx0, by1, 1, 0, 0, -1, w),  # north
        _Side(bx0, by0 + depth_ns, 0, 1, 1, 0, h - 2 * depth_ns),  # west, between the south and north rows
        _Side(bx1, by0 + depth_ns, 0, 1, -1, 0, h - 2 * depth_ns),  # east
    ]


def _urban_block(cv: _Canvas, sb: ShapeBuilder, rng: np.random.Generator, rect, obstacles: list) -> None:
    bx0, bx1, by0, by1 = rect
    depth_ns = min(float(rng.uniform(10, 22)), (by1 - by0) / 2 - 0.5)
    depth_we = min(float(rng.uniform(10, 22)), (bx1 - bx0) / 2 - 0.5)
    paved = rng.random() < 0.5
    for i, side in enumerate(_block_sides(bx0, bx1, by0, by1, depth_ns)):
        depth = depth_ns if i < 2 else depth_we
        if side.length < 4 or depth < 3:
            continue
        a = 0.0
        while a < side.length - 3:
            width = min(float(rng.uniform(9, 32)), side.length - a)
            if rng.random() < 0.9:
                setback = 0.0 if rng.random() < 0.4 else float(rng.uniform(0.8, 4.0))
                g0, g1 = float(rng.uniform(0.2, 2.5)), float(rng.uniform(0.2, 2.5))
                if setback > 0:
                    yard = C.SIDEWALK if paved else C.TERRAIN
                    x0, x1, y0, y1 = side.rect(a, a + width, 0, setback)
                    cv.paint(
                        cv.window(x0, x1, y0, y1), yard, KERB + (0.0 if paved else 0.03), 28.0 if paved else 22.0, 4.0
                    )
                    if not paved and setback > 1.5 and rng.random() < 0.45:
                        hx0, hy0 = side.point(a + g0, 0.6)
                        hx1, hy1 = side.point(a + width - g1, 0.6)
                        _hedge(sb, rng, hx0, hy0, hx1, hy1, KERB)
                _building(sb, rng, *side.rect(a + g0, a + width - g1, setback, depth), KERB)
                if rng.random() < 0.2:  # clutter by the facade: static.other
                    cx, cy = side.point(a + float(rng.uniform(1, max(1.5, width - 1))), setback - 0.6)
                    if setback > 1.2:
                        sb.box(
                            C.STATIC_OTHER,
                            float(rng.uniform(15, 60)),
                            cx,
                            cy,
                            KERB,
                            float(rng.uniform(0.5, 1.4)),
                            float(rng.uniform(0.4, 0.9)),
                            float(rng.uniform(0.5, 1.3)),
                            float(rng.uniform(0, np.pi)),
                        )
            else:  # an empty lot behind a wall, with a tree
                if rng.random() < 0.6:
                    wx0, wy0 = side.point(a + width / 2, 0.4)
                    yaw = float(np.arctan2(side.ay, side.ax))
                    sb.box(
                        C.MANMADE,
                        float(rng.uniform(30, 55)),
                        wx0,
                        wy0,
                        KERB,
                        width - 0.4,
                        0.25,
                        float(rng.uniform(1.0, 2.4)),
                        yaw,
                    )
                tx, ty = side.point(a + width / 2, min(depth - 2.0, 4.0))
                obstacles.append((tx, ty, _tree(sb, rng, tx, ty, KERB)))
            a += width


def _park_block(cv: _Canvas, sb: ShapeBuilder, rng: np.random.Generator, rect, relief: np.ndarray) -> None:
    bx0, bx1, by0, by1 = rect
    win = cv.window(bx0, bx1, by0, by1)
    if win is None:
        return
    rs, cs = win
    hills = KERB + 0.02 + 0.2 * np.maximum(relief[rs, cs], 0.0)
    cv.paint(win, C.TERRAIN, hills, float(rng.uniform(16, 26)), 5.0)
    # a footpath through the middle, along the longer side
    if bx1 - bx0 >= by1 - by0:
        ym = (by0 + by1) / 2 + float(rng.uniform(-0.2, 0.2)) * (by1 - by0)
        path = (bx0, bx1, ym - 1.2, ym + 1.2)
    else:
        xm = (bx0 + bx1) / 2 + float(rng.uniform(-0.2, 0.2)) * (bx1 - bx0)
        path = (xm - 1.2, xm + 1.2, by0, by1)
    cv.paint(cv.window(*path), C.SIDEWALK, KERB + 0.05, 30.0, 2.5)
    px0, px1, py0, py1 = path
    area = (bx1 - bx0) * (by1 - by0)
    placed: list[tuple[float, float]] = []
    for _ in range(int(area / 110)):
        x, y = float(rng.uniform(bx0 + 2, bx1 - 2)), float(rng.uniform(by0 + 2, by1 - 2))
        if px0 - 2.5 < x < px1 + 2.5 and py0 - 2.5 < y < py1 + 2.5:
            continue
        if any((x - qx) ** 2 + (y - qy) ** 2 < 36.0 for qx, qy in placed):
            continue
        placed.append((x, y))
        z = float(cv.height[int((y - cv.y0) / CELL), int((x - cv.x0) / CELL)])
        if rng.random() < 0.7:
            _tree(sb, rng, x, y, z, float(rng.uniform(0.8, 1.3)))
        else:
            r = float(rng.uniform(0.5, 1.3))
            sb.ellipsoid(
                C.VEGETATION,
                float(rng.uniform(22, 38)),
                x,
                y,
                z + r * 0.6,
                r * rng.uniform(1.0, 1.6),
                r,
                r * rng.uniform(0.6, 1.0),
                float(rng.uniform(0, np.pi)),
                0.2,
            )
    for i in range(4):  # benches and lamps along the path
        f = (i + 0.5) / 4
        if bx1 - bx0 >= by1 - by0:
            x, y, yaw = bx0 + f * (bx1 - bx0), py1 + 0.6, 0.0
        else:
            x, y, yaw = px1 + 0.6, by0 + f * (by1 - by0), np.pi / 2
        sb.box(C.MANMADE, 35.0, x, y, KERB + 0.05, 1.7, 0.5, 0.48, yaw)
        _street_light(sb, rng, x + 2.5 * np.cos(yaw), y + 2.5 * np.sin(yaw), KERB + 0.05, yaw + np.pi / 2)
    for side in _block_sides(bx0, bx1, by0, by1, 0.0):
        if side.length > 4 and rng.random() < 0.45:
            hx0, hy0 = side.point(0.8, 0.6)
            hx1, hy1 = side.point(side.length - 0.8, 0.6)
            if rng.random() < 0.6:
                _hedge(sb, rng, hx0, hy0, hx1, hy1, KERB)
            else:
                yaw = float(np.arctan2(side.ay, side.ax))
                sb.box(C.MANMADE, 40.0, (hx0 + hx1) / 2, (hy0 + hy1) / 2, KERB, side.length - 1.6, 0.3, 0.7, yaw)


def _parking_block(cv: _Canvas, sb: ShapeBuilder, rng: np.random.Generator, rect, spots: list) -> None:
    bx0, bx1, by0, by1 = rect
    cv.paint(cv.window(bx0, bx1, by0, by1), C.DRIVEABLE, 0.0, float(rng.uniform(8, 13)), 2.0)
    bay_w, bay_d, aisle = 2.6, 5.0, 6.5
    y = by0 + 1.0
    while y + 2 * bay_d + aisle <= by1 - 1.0:
        for row_y0, facing in ((y, np.pi / 2), (y + bay_d + aisle, -np.pi / 2)):
            x = bx0 + 1.5
            while x + bay_w <= bx1 - 1.5:
                win = cv.window(x - 0.08, x + 0.08, row_y0, row_y0 + bay_d)
                if win is not None:
                    cv.paint_refl(win, 60.0, np.ones((1, 1), bool))
                spots.append((x + bay_w / 2, row_y0 + bay_d / 2, facing))
                x += bay_w
        _street_light(sb, rng, bx0 + 0.8, y + bay_d + aisle / 2, 0.0, 0.0)
        y += 2 * bay_d + aisle
    for side in _block_sides(bx0, bx1, by0, by1, 0.0):
        if side.length > 6 and rng.random() < 0.35:
            hx0, hy0 = side.point(3.0, 0.5)
            hx1, hy1 = side.point(side.length - 3.0, 0.5)
            _hedge(sb, rng, hx0, hy0, hx1, hy1, 0.0)


def _industrial_block(cv: _Canvas, sb: ShapeBuilder, rng: np.random.Generator, rect) -> None:
    bx0, bx1, by0, by1 = rect
    cv.paint(cv.window(bx0, bx1, by0, by1), C.TERRAIN, KERB - 0.03, float(rng.uniform(12, 18)), 3.0)
    # a rail corridor (flat.other) with two raised rails
    along_x = bx1 - bx0 >= by1 - by0
    if along_x:
        ym = float(rng.uniform(by0 + 4, by1 - 4))
        cv.paint(cv.window(bx0, bx1, ym - 2.2, ym + 2.2), C.OTHER_FLAT, KERB - 0.01, 16.0, 3.0)
        for off in (-0.72, 0.72):
            cv.paint(cv.window(bx0, bx1, ym + off - 0.05, ym + off + 0.05), C.OTHER_FLAT, KERB + 0.14, 55.0, 5.0)
        free = (by0, ym - 3.0), (ym + 3.0, by1)
    else:
        xm = float(rng.uniform(bx0 + 4, bx1 - 4))
        cv.paint(cv.window(xm - 2.2, xm + 2.2, by0, by1), C.OTHER_FLAT, KERB - 0.01, 16.0, 3.0)
        for off in (-0.72, 0.72):
            cv.paint(cv.window(xm + off - 0.05, xm + off + 0.05, by0, by1), C.OTHER_FLAT, KERB + 0.14, 55.0, 5.0)
        free = (bx0, xm - 3.0), (xm + 3.0, bx1)
    for lo, hi in free:
        if hi - lo < 8:
            continue
        if along_x:
            r = (bx0 + 2, bx1 - 2, lo + 1.5, hi - 1.5)
        else:
            r = (lo + 1.5, hi - 1.5, by0 + 2, by1 - 2)
        if rng.random() < 0.6:
            _building(sb, rng, *r, KERB)
        else:  # container stacks
            x0, x1, y0, y1 = r
            for _ in range(int(rng.integers(2, 7))):
                cx, cy = (
                    float(rng.uniform(x0 + 4, max(x0 + 4.1, x1 - 4))),
                    float(rng.uniform(y0 + 2, max(y0 + 2.1, y1 - 2))),
                )
                yaw = 0.0 if along_x else np.pi / 2
                levels = int(rng.integers(1, 3))
                sb.box(C.MANMADE, float(rng.uniform(20, 90)), cx, cy, KERB, 6.06, 2.44, 2.59 * levels, yaw)
            sb.box(C.STATIC_OTHER, float(rng.uniform(20, 50)), (x0 + x1) / 2, (y0 + y1) / 2, KERB, 1.2, 1.0, 1.0, 0.3)
    # chain-link fence around the yard: rays mostly pass through
    for side in _block_sides(bx0, bx1, by0, by1, 0.0):
        if side.length > 4:
            fx, fy = side.point(side.length / 2, 0.3)
            sb.box(
                C.MANMADE, 45.0, fx, fy, KERB, side.length - 0.6, 0.06, 2.0, float(np.arctan2(side.ay, side.ax)), 0.7
            )


def _street_furniture(
    sb: ShapeBuilder, rng: np.random.Generator, grid: StreetGrid, bounds, showcase: Showcase, obstacles: list
) -> None:
    x0, y0, x1, y1 = bounds
    for st in grid.along_x + grid.along_y:
        lo, hi = (x0, x1) if st.axis == 0 else (y0, y1)
        if st.axis == 0 and not (y0 - st.half_width < st.coord < y1 + st.half_width):
            continue
        if st.axis == 1 and not (x0 - st.half_width < st.coord < x1 + st.half_width):
            continue
        is_start = st is showcase.street
        tree_lined = is_start or rng.random() < 0.6
        for side in (-1, 1):
            off = side * st.furniture
            reserved = []
            if is_start:
                s0 = showcase.start
                if side == showcase.ego_side:
                    reserved.append((s0 + RACK_WINDOW[0], s0 + RACK_WINDOW[1]))
                else:
                    reserved.append((s0 + WORKZONE_WINDOW[0], s0 + WORKZONE_WINDOW[1]))

            def free(a: float, _reserved=reserved, _st=st) -> bool:
                if grid.in_crossing_width(_st, np.array([a]), 3.0)[0]:
                    return False
                return not any(r0 - 1.0 <= a <= r1 + 1.0 for r0, r1 in _reserved)

            toward_road = st.heading(1) + (np.pi / 2 if side < 0 else -np.pi / 2)
            lights = []
            a = lo + float(rng.uniform(0, 30))
            while a < hi:
                if free(a):
                    x, y = st.point(a, off)
                    _street_light(sb, rng, x, y, KERB, toward_road)
                    obstacles.append((x, y, 0.15))
                    lights.append(a)
                a += float(rng.uniform(26, 38))
            if tree_lined:
                a = lo + float(rng.uniform(0, 10))
                while a < hi:
                    if free(a) and all(abs(a - b) > 2.5 for b in lights):
                        x, y = st.point(a, off)
                        obstacles.append((x, y, _tree(sb, rng, x, y, KERB, float(rng.uniform(0.75, 1.15)))))
                    a += float(rng.uniform(7, 13))
            # signs a little before each crossing, facing the traffic that arrives on this side
            direction = 1 if grid.lane_side(st.axis, 1) == side else -1
            for c in grid.crossings(st):
                a = c.coord - direction * (c.half_width + float(rng.uniform(3, 10)))
                if lo < a < hi and free(a) and rng.random() < 0.5 and all(abs(a - b) > 1.5 for b in lights):
                    x, y = st.point(a, off)
                    _sign(sb, x, y, KERB, st.heading(direction), rng)
                    obstacles.append((x, y, 0.1))


def _traffic_lights(sb: ShapeBuilder, rng: np.random.Generator, grid: StreetGrid, bounds) -> None:
    x0, y0, x1, y1 = bounds
    for sx in grid.along_y:
        for sy in grid.along_x:
            if not (x0 < sx.coord < x1 and y0 < sy.coord < y1) or rng.random() > 0.55:
                continue
            for cx in (-1, 1):
                for cy in (-1, 1):
                    if rng.random() < 0.7:
                        px = sx.coord + cx * (sx.half_road + 0.6)
                        py = sy.coord + cy * (sy.half_road + 0.6)
                        _traffic_light(sb, px, py, KERB, float(np.arctan2(-cy, -cx)))


def _showcase_ground(cv: _Canvas, sc: Showcase) -> None:
    """The kerb-extension island: raised flat.other in the ego-side parking lane behind the start."""
    st = sc.street
    a0, a1 = sc.start + ISLAND_WINDOW[0], sc.start + ISLAND_WINDOW[1]
    inner = st.median / 2 + st.lanes * st.lane_width
    lat0, lat1 = sorted((sc.ego_side * (inner + 0.3), sc.ego_side * st.half_road))
    cv.paint(cv.window(a0, a1, st.coord + lat0, st.coord + lat1), C.OTHER_FLAT, KERB, 24.0, 3.0)


def build_world(
    rng: np.random.Generator,
    grid: StreetGrid,
    bounds: tuple[float, float, float, float],
    showcase: Showcase,
    global_yaw: float,
) -> World:
    cv = _Canvas(bounds, rng)
    relief = cv.smooth(rng, 40.0)
    cv.height[:] = KERB - 0.02 + 0.05 * relief
    cv.refl[:] = 20.0 + 5.0 * cv.smooth(rng, 15.0) + 4.0 * cv.texture
    _paint_streets(cv, grid, bounds, rng)

    sb = ShapeBuilder()
    obstacles: list[tuple[float, float, float]] = []
    spots: list[tuple[float, float, float]] = []
    xs = [s for s in grid.along_y]
    ys = [s for s in grid.along_x]
    x0, y0, x1, y1 = bounds
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            rect = (
                xs[i].coord + xs[i].half_width,
                xs[i + 1].coord - xs[i + 1].half_width,
                ys[j].coord + ys[j].half_width,
                ys[j + 1].coord - ys[j + 1].half_width,
            )
            if rect[1] - rect[0] < 8 or rect[3] - rect[2] < 8:
                continue
            # only the part inside the raster matters: nothing beyond it is in the sensor's range
            rect = (max(rect[0], x0), min(rect[1], x1), max(rect[2], y0), min(rect[3], y1))
            if rect[1] - rect[0] < 8 or rect[3] - rect[2] < 8:
                continue
            kind = rng.choice(4, p=[0.58, 0.2, 0.1, 0.12])
            if kind == 0:
                _urban_block(cv, sb, rng, rect, obstacles)
            elif kind == 1:
                _park_block(cv, sb, rng, rect, relief)
            elif kind == 2:
                _parking_block(cv, sb, rng, rect, spots)
            else:
                _industrial_block(cv, sb, rng, rect)
    _street_furniture(sb, rng, grid, bounds, showcase, obstacles)
    _traffic_lights(sb, rng, grid, bounds)
    _showcase_ground(cv, showcase)

    ground = Ground(
        height=cv.height,
        label=cv.label,
        reflectivity=np.clip(np.rint(cv.refl), 0, 255).astype(np.uint8),
        x0=cv.x0,
        y0=cv.y0,
        cell=CELL,
    )
    # grid -> global: rotate, then shift so the rotated bounds start 10 m from the global origin
    c, s = np.cos(global_yaw), np.sin(global_yaw)
    corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])
    rot = corners @ np.array([[c, s], [-s, c]])
    shift = 10.0 - rot.min(axis=0)
    grid_to_global = np.array([[c, -s, shift[0]], [s, c, shift[1]], [0.0, 0.0, 1.0]])
    return World(
        grid=grid,
        bounds=bounds,
        ground=ground,
        ground_hmax=float(cv.height.max()) + 1e-3,
        shapes=sb.build(),
        obstacles=np.array(obstacles, dtype=np.float64).reshape(-1, 3),
        parking_spots=np.array(spots, dtype=np.float64).reshape(-1, 3),
        showcase=showcase,
        grid_to_global=grid_to_global,
    )


# --------------------------------------------------------------------------------------------
# Map mask


@njit(cache=True)
def _rasterise_prior(label, gx0, gy0, cell, global_to_grid, width, height, resolution, wanted):
    out = np.zeros((height, width), np.uint8)
    rows, cols = label.shape
    a, b, tx = global_to_grid[0, 0], global_to_grid[0, 1], global_to_grid[0, 2]
    c, d, ty = global_to_grid[1, 0], global_to_grid[1, 1], global_to_grid[1, 2]
    for py in range(height):
        gy = (height - py - 0.5) * resolution
        for px in range(width):
            gx = (px + 0.5) * resolution
            x = a * gx + b * gy + tx
            y = c * gx + d * gy + ty
            ix = int(np.floor((x - gx0) / cell))
            iy = int(np.floor((y - gy0) / cell))
            if 0 <= ix < cols and 0 <= iy < rows and label[iy, ix] == wanted:
                out[py, px] = 255
    return out


def semantic_prior_mask(world: World) -> np.ndarray:
    """The devkit's map mask: 255 where the ground is driveable, at 0.1 m per pixel in the global frame
    (pixel row 0 at the top, so global y grows upwards as MapMask.to_pixel_coords expects)."""
    w_m, h_m = world.global_extent()
    width, height = int(np.ceil(w_m / MAP_RESOLUTION)), int(np.ceil(h_m / MAP_RESOLUTION))
    inv = np.linalg.inv(world.grid_to_global)
    g = world.ground
    return _rasterise_prior(g.label, g.x0, g.y0, g.cell, inv, width, height, MAP_RESOLUTION, C.DRIVEABLE)
