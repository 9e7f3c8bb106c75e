"""A Velodyne HDL-32E model and the numba ray caster that makes its scans of the synthetic world.

The sensor: 32 beams from -30.67 to +10.67 degrees elevation in 1.33 degree steps, 1,084 firings per
turn (34,688 rays), range noise of 2 cm (clipped at 3 sigma), random dropout that grows with range and
with dark surfaces, returns between 1 m and 80 m, intensity 0..255 by material and incidence angle
(integer-valued, with noise), and a few spurious returns (dust, reflections) labelled noise.
Ring index: beam number by elevation, 0 = the lowest beam (-30.67 deg), 31 = the top beam (+10.67 deg),
stored as a float in column 5 as nuScenes does. Points are written in firing order (azimuth sweep,
clockwise seen from above as the HDL-32E spins), the 32 beams of a firing bottom to top.

Every ray of a scan is cast from the sensor pose at the scan's timestamp against the world at that
instant, which is what nuScenes' ego-motion compensation produces for the static world.

Culling: primitives are sorted into azimuth bins around the sensor by their bounding spheres and,
within a bin, by their nearest possible distance, so a ray stops testing once no closer hit can come.
The ground is a height raster (roads, raised sidewalks with kerbs, terrain) walked cell by cell
(2-D DDA), starting where the ray has come down to the height of the raster's highest cell and
stopping at the nearest shape hit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from lptpipe.data.synth.shapes import (
    BOX,
    COS,
    CX,
    CY,
    CZ,
    FRUSTUM,
    KIND,
    P0,
    P1,
    P2,
    P3,
    POROSITY,
    RADIUS,
    SIN,
    Shapes,
)

NO_HIT = -2
GROUND_HIT = -1


@dataclass(frozen=True)
class LidarModel:
    """What the simulated sensor does; the defaults are the HDL-32E as nuScenes mounts it."""

    elevation_deg: tuple[float, ...] = tuple(float(v) for v in np.linspace(-30.67, 10.67, 32))
    firings_per_turn: int = 1084
    max_range: float = 80.0
    min_range: float = 1.0  # nearer returns are lost, as on the real sensor (most of the ego's roof)
    range_noise_sigma: float = 0.02
    base_dropout: float = 0.012
    # Far and dark surfaces return less often: extra dropout reaches `far_dropout` at max_range for a
    # black surface, starting from `far_dropout_start` metres.
    far_dropout: float = 0.6
    far_dropout_start: float = 40.0
    intensity_noise: float = 1.5
    # Spurious returns (dust, reflections): labelled noise (general class 0).
    noise_return_rate: float = 0.0008
    sky_noise_rate: float = 0.0004

    @property
    def num_beams(self) -> int:
        return len(self.elevation_deg)

    @property
    def rays_per_scan(self) -> int:
        return self.num_beams * self.firings_per_turn


HDL32E = LidarModel()


@dataclass(frozen=True)
class Ground:
    """The ground as a height raster in the world (grid) frame, with a class and reflectivity per cell."""

    height: np.ndarray  # (H, W) float32, metres; row = y, column = x
    label: np.ndarray  # (H, W) uint8, general class index
    reflectivity: np.ndarray  # (H, W) uint8
    x0: float
    y0: float
    cell: float

    @property
    def shape(self) -> tuple[int, int]:
        return self.height.shape  # type: ignore[return-value]

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        ix = np.clip(((np.asarray(x) - self.x0) / self.cell).astype(np.int64), 0, self.shape[1] - 1)
        iy = np.clip(((np.asarray(y) - self.y0) / self.cell).astype(np.int64), 0, self.shape[0] - 1)
        return self.height[iy, ix]


@dataclass(frozen=True)
class ScanReturns:
    """One simulated scan: points in the sensor frame and, per point, what it hit."""

    points: np.ndarray  # (N, 5) float32: x, y, z, intensity, ring
    label: np.ndarray  # (N,) uint8, general class index (0 = noise)
    actor: np.ndarray  # (N,) int32, actor hit, -1 when none


def beam_directions(model: LidarModel, azimuth_start: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions (n, 3) in the sensor frame in firing order, and the ring of each ray."""
    n_f = model.firings_per_turn
    az = azimuth_start - 2.0 * np.pi * np.arange(n_f) / n_f  # clockwise
    el = np.deg2rad(np.asarray(model.elevation_deg))
    ce, se = np.cos(el), np.sin(el)
    dirs = np.empty((n_f, model.num_beams, 3))
    dirs[:, :, 0] = np.cos(az)[:, None] * ce[None, :]
    dirs[:, :, 1] = np.sin(az)[:, None] * ce[None, :]
    dirs[:, :, 2] = se[None, :]
    ring = np.broadcast_to(np.arange(model.num_beams, dtype=np.float32), (n_f, model.num_beams))
    return dirs.reshape(-1, 3), ring.reshape(-1).copy()


# --------------------------------------------------------------------------------------------
# numba kernels


@njit(cache=True)
def _ray_box(p, ox, oy, oz, dx, dy, dz):
    c, s = p[COS], p[SIN]
    rx, ry, rz = ox - p[CX], oy - p[CY], oz - p[CZ]
    lo = (c * rx + s * ry, -s * rx + c * ry, rz)
    ld = (c * dx + s * dy, -s * dx + c * dy, dz)
    half = (p[P0], p[P1], p[P2])
    t_in, t_out = -1e30, 1e30
    axis, sign = -1, 0.0
    for a in range(3):
        if abs(ld[a]) < 1e-12:
            if lo[a] < -half[a] or lo[a] > half[a]:
                return -1.0, 0.0, 0.0, 0.0
            continue
        inv = 1.0 / ld[a]
        t1 = (-half[a] - lo[a]) * inv
        t2 = (half[a] - lo[a]) * inv
        if t1 > t2:
            t1, t2 = t2, t1
        if t1 > t_in:
            t_in = t1
            axis = a
            sign = -1.0 if ld[a] > 0 else 1.0
        if t2 < t_out:
            t_out = t2
        if t_in > t_out:
            return -1.0, 0.0, 0.0, 0.0
    if t_in <= 0.0 or axis < 0:
        return -1.0, 0.0, 0.0, 0.0
    if axis == 0:
        return t_in, sign * c, sign * s, 0.0
    if axis == 1:
        return t_in, -sign * s, sign * c, 0.0
    return t_in, 0.0, 0.0, sign


@njit(cache=True)
def _ray_ellipsoid(p, ox, oy, oz, dx, dy, dz):
    c, s = p[COS], p[SIN]
    ax, ay, az = p[P0], p[P1], p[P2]
    rx, ry, rz = ox - p[CX], oy - p[CY], oz - p[CZ]
    lox, loy, loz = (c * rx + s * ry) / ax, (-s * rx + c * ry) / ay, rz / az
    ldx, ldy, ldz = (c * dx + s * dy) / ax, (-s * dx + c * dy) / ay, dz / az
    a = ldx * ldx + ldy * ldy + ldz * ldz
    b = 2.0 * (lox * ldx + loy * ldy + loz * ldz)
    cc = lox * lox + loy * loy + loz * loz - 1.0
    disc = b * b - 4.0 * a * cc
    if disc < 0.0:
        return -1.0, 0.0, 0.0, 0.0
    t = (-b - np.sqrt(disc)) / (2.0 * a)
    if t <= 0.0:
        return -1.0, 0.0, 0.0, 0.0
    hx, hy, hz = lox + t * ldx, loy + t * ldy, loz + t * ldz
    gx, gy, gz = hx / ax, hy / ay, hz / az  # gradient of the implicit surface, local frame
    wx, wy = c * gx - s * gy, s * gx + c * gy
    n = np.sqrt(wx * wx + wy * wy + gz * gz)
    return t, wx / n, wy / n, gz / n


@njit(cache=True)
def _ray_frustum(p, ox, oy, oz, dx, dy, dz):
    r0, r1, z0, z1 = p[P0], p[P1], p[P2], p[P3]
    k = (r1 - r0) / (z1 - z0)
    rx, ry = ox - p[CX], oy - p[CY]
    q = r0 + k * (oz - z0)
    a = dx * dx + dy * dy - k * k * dz * dz
    b = 2.0 * (rx * dx + ry * dy - k * dz * q)
    cc = rx * rx + ry * ry - q * q
    best = 1e30
    nx, ny, nz = 0.0, 0.0, 0.0
    if abs(a) > 1e-12:
        disc = b * b - 4.0 * a * cc
        if disc >= 0.0:
            sq = np.sqrt(disc)
            for t in ((-b - sq) / (2.0 * a), (-b + sq) / (2.0 * a)):
                if t > 0.0 and t < best:
                    z = oz + t * dz
                    if z0 <= z <= z1 and r0 + k * (z - z0) >= 0.0:
                        hx, hy = rx + t * dx, ry + t * dy
                        rr = r0 + k * (z - z0)
                        gx, gy, gz = hx, hy, -rr * k
                        n = np.sqrt(gx * gx + gy * gy + gz * gz)
                        if n > 0.0:
                            best = t
                            nx, ny, nz = gx / n, gy / n, gz / n
    if abs(dz) > 1e-12 and r1 > 0.0:  # top cap
        t = (z1 - oz) / dz
        if t > 0.0 and t < best:
            hx, hy = rx + t * dx, ry + t * dy
            if hx * hx + hy * hy <= r1 * r1:
                best = t
                nx, ny, nz = 0.0, 0.0, 1.0
    if best >= 1e30:
        return -1.0, 0.0, 0.0, 0.0
    return best, nx, ny, nz


@njit(cache=True)
def _azimuth_bins(rows, ox, oy, oz, n_bins, max_range):
    """Primitives per azimuth bin around the sensor, each bin sorted by nearest possible distance."""
    m = rows.shape[0]
    width = 2.0 * np.pi / n_bins
    near = np.empty(m)
    first = np.full(m, -1, np.int64)
    count = np.zeros(m, np.int64)
    per_bin = np.zeros(n_bins + 1, np.int64)
    for i in range(m):
        wx, wy, wz = rows[i, CX] - ox, rows[i, CY] - oy, rows[i, CZ] - oz
        r = rows[i, RADIUS]
        d2 = np.sqrt(wx * wx + wy * wy)
        d3 = np.sqrt(d2 * d2 + wz * wz)
        if d3 - r > max_range:
            continue
        near[i] = max(0.0, d3 - r)
        if d2 <= r:
            first[i] = 0
            count[i] = n_bins
        else:
            az = np.arctan2(wy, wx)
            half = np.arcsin(r / d2)
            b0 = int(np.floor((az - half + np.pi) / width))
            b1 = int(np.floor((az + half + np.pi) / width))
            first[i] = b0
            count[i] = min(b1 - b0 + 1, n_bins)
        for j in range(count[i]):
            per_bin[(first[i] + j) % n_bins + 1] += 1
    for b in range(n_bins):
        per_bin[b + 1] += per_bin[b]
    items = np.empty(per_bin[n_bins], np.int64)
    fill = per_bin[:n_bins].copy()
    for i in range(m):
        for j in range(count[i]):
            b = (first[i] + j) % n_bins
            items[fill[b]] = i
            fill[b] += 1
    for b in range(n_bins):
        lo, hi = per_bin[b], per_bin[b + 1]
        if hi - lo > 1:
            seg = items[lo:hi].copy()
            order = np.argsort(near[seg], kind="mergesort")
            items[lo:hi] = seg[order]
    return per_bin, items, near


@njit(cache=True)
def _march_ground(height, gx0, gy0, cell, hmax, ox, oy, oz, dx, dy, dz, t_end):
    """First hit of the ray with the height raster before t_end: (t, flat cell index, nx, ny, nz)."""
    if dz >= 0.0 and oz >= hmax:
        return -1.0, -1, 0.0, 0.0, 0.0
    t = 0.0
    if oz > hmax:
        t = (oz - hmax) / (-dz)
    if t >= t_end:
        return -1.0, -1, 0.0, 0.0, 0.0
    rows, cols = height.shape
    x, y = ox + t * dx, oy + t * dy
    ix = int(np.floor((x - gx0) / cell))
    iy = int(np.floor((y - gy0) / cell))
    if ix < 0 or iy < 0 or ix >= cols or iy >= rows:
        return -1.0, -1, 0.0, 0.0, 0.0
    step_x = 1 if dx > 0 else -1
    step_y = 1 if dy > 0 else -1
    if abs(dx) > 1e-12:
        bx = gx0 + (ix + (1 if dx > 0 else 0)) * cell
        tmx = (bx - ox) / dx
        tdx = cell / abs(dx)
    else:
        tmx, tdx = 1e30, 1e30
    if abs(dy) > 1e-12:
        by = gy0 + (iy + (1 if dy > 0 else 0)) * cell
        tmy = (by - oy) / dy
        tdy = cell / abs(dy)
    else:
        tmy, tdy = 1e30, 1e30
    prev_h = height[iy, ix]
    last_axis = -1
    while True:
        hc = height[iy, ix]
        z_in = oz + t * dz
        if z_in <= hc:
            if last_axis < 0 or hc - prev_h < 0.05:
                return t, iy * cols + ix, 0.0, 0.0, 1.0
            if last_axis == 0:
                return t, iy * cols + ix, -float(step_x), 0.0, 0.0
            return t, iy * cols + ix, 0.0, -float(step_y), 0.0
        t_next = min(tmx, tmy)
        t_seg = min(t_next, t_end)
        if oz + t_seg * dz <= hc:
            return (oz - hc) / (-dz), iy * cols + ix, 0.0, 0.0, 1.0
        if t_next >= t_end:
            return -1.0, -1, 0.0, 0.0, 0.0
        prev_h = hc
        if tmx < tmy:
            ix += step_x
            t = tmx
            tmx += tdx
            last_axis = 0
        else:
            iy += step_y
            t = tmy
            tmy += tdy
            last_axis = 1
        if ix < 0 or iy < 0 or ix >= cols or iy >= rows:
            return -1.0, -1, 0.0, 0.0, 0.0


@njit(cache=True)
def cast_rays(origin, dirs, rows, ray_random, height, gx0, gy0, cell, hmax, max_range, n_bins):
    """Nearest hit of every ray: distance (inf: none), what it hit (primitive index, GROUND_HIT or
    NO_HIT), the flat ground cell index, and |cos| of the incidence angle.

    ray_random (n,) in [0, 1) decides, with the primitive index, whether a ray passes through a porous
    primitive (foliage), so the decision is reproducible and differs between primitives.
    """
    n = dirs.shape[0]
    ox, oy, oz = origin[0], origin[1], origin[2]
    per_bin, items, near = _azimuth_bins(rows, ox, oy, oz, n_bins, max_range)
    width = 2.0 * np.pi / n_bins
    dist = np.full(n, np.inf)
    hit = np.full(n, NO_HIT, np.int32)
    cell_hit = np.full(n, -1, np.int64)
    cos_inc = np.zeros(n, np.float32)
    for i in range(n):
        dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        b = int(np.floor((np.arctan2(dy, dx) + np.pi) / width))
        if b >= n_bins:
            b = n_bins - 1
        best = max_range
        best_p = NO_HIT
        bnx, bny, bnz = 0.0, 0.0, 0.0
        for j in range(per_bin[b], per_bin[b + 1]):
            p = items[j]
            if near[p] >= best:
                break
            row = rows[p]
            wx, wy, wz = row[CX] - ox, row[CY] - oy, row[CZ] - oz
            proj = wx * dx + wy * dy + wz * dz
            r = row[RADIUS]
            if proj < -r:
                continue
            if wx * wx + wy * wy + wz * wz - proj * proj > r * r:
                continue
            kind = int(row[KIND])
            if kind == BOX:
                t, nx, ny, nz = _ray_box(row, ox, oy, oz, dx, dy, dz)
            elif kind == FRUSTUM:
                t, nx, ny, nz = _ray_frustum(row, ox, oy, oz, dx, dy, dz)
            else:
                t, nx, ny, nz = _ray_ellipsoid(row, ox, oy, oz, dx, dy, dz)
            if t > 0.0 and t < best:
                por = row[POROSITY]
                if por > 0.0:
                    u = ray_random[i] + p * 0.6180339887498949
                    if u - np.floor(u) < por:
                        continue
                best = t
                best_p = p
                bnx, bny, bnz = nx, ny, nz
        tg, gcell, gnx, gny, gnz = _march_ground(height, gx0, gy0, cell, hmax, ox, oy, oz, dx, dy, dz, best)
        if tg > 0.0:
            best = tg
            best_p = GROUND_HIT
            bnx, bny, bnz = gnx, gny, gnz
            cell_hit[i] = gcell
        if best_p != NO_HIT:
            dist[i] = best
            hit[i] = best_p
            cos_inc[i] = abs(bnx * dx + bny * dy + bnz * dz)
    return dist, hit, cell_hit, cos_inc


# --------------------------------------------------------------------------------------------
# A whole scan


def simulate_scan(
    model: LidarModel,
    sensor_to_world: np.ndarray,
    shapes: Shapes,
    ground: Ground,
    ground_hmax: float,
    rng: np.random.Generator,
    n_bins: int = 360,
) -> ScanReturns:
    """Cast one turn of the sensor at `sensor_to_world` (4x4, world = grid frame) and make its points."""
    n_rays = model.rays_per_scan
    azimuth_start = float(rng.uniform(-np.pi, np.pi))
    u = rng.random((5, n_rays))
    noise = np.clip(rng.standard_normal((2, n_rays)), -3.0, 3.0)
    dirs_s, ring = beam_directions(model, azimuth_start)
    rot = sensor_to_world[:3, :3]
    origin = np.ascontiguousarray(sensor_to_world[:3, 3], dtype=np.float64)
    dirs_w = np.ascontiguousarray(dirs_s @ rot.T)
    dist, hit, cell, cos_inc = cast_rays(
        origin,
        dirs_w,
        np.ascontiguousarray(shapes.rows),
        u[0],
        ground.height,
        ground.x0,
        ground.y0,
        ground.cell,
        ground_hmax,
        model.max_range,
        n_bins,
    )
    got = hit != NO_HIT
    on_ground = hit == GROUND_HIT
    on_shape = got & ~on_ground

    label = np.zeros(n_rays, np.uint8)
    actor = np.full(n_rays, -1, np.int32)
    refl = np.zeros(n_rays, np.float32)
    flat_label = ground.label.reshape(-1)
    flat_refl = ground.reflectivity.reshape(-1)
    label[on_ground] = flat_label[cell[on_ground]]
    refl[on_ground] = flat_refl[cell[on_ground]]
    hp = hit[on_shape]
    label[on_shape] = shapes.label[hp]
    actor[on_shape] = shapes.actor[hp]
    refl[on_shape] = shapes.reflectivity[hp]

    # Dropout: a base rate, plus far and dark surfaces that return too little light.
    span = max(model.max_range - model.far_dropout_start, 1e-6)
    far = np.clip((np.where(got, dist, 0.0) - model.far_dropout_start) / span, 0.0, 1.0)
    p_drop = model.base_dropout + model.far_dropout * far**2 * (1.0 - refl / 255.0)
    keep = got & (u[1] >= p_drop)

    rng_m = np.where(keep, dist, 0.0) + model.range_noise_sigma * noise[0]
    intensity = refl * (0.35 + 0.65 * cos_inc) + (model.intensity_noise + 0.06 * refl) * noise[1]

    # Spurious returns: some rays report a point in front of their true hit, a few rays to the sky too.
    spurious = keep & (u[2] < model.noise_return_rate)
    rng_m = np.where(spurious, model.min_range + u[3] * (dist - model.min_range), rng_m)
    sky = ~got & (u[2] < model.sky_noise_rate)
    rng_m = np.where(sky, 1.0 + 29.0 * u[3], rng_m)
    intensity = np.where(spurious | sky, 2.0 + 10.0 * u[4], intensity)
    keep = (keep | sky) & (rng_m >= model.min_range)
    label = np.where(spurious | sky, 0, label).astype(np.uint8)
    actor = np.where(spurious | sky, -1, actor).astype(np.int32)

    idx = np.flatnonzero(keep)
    pts = np.empty((idx.size, 5), np.float32)
    pts[:, :3] = (dirs_s[idx] * rng_m[idx, None]).astype(np.float32)
    pts[:, 3] = np.clip(np.rint(intensity[idx]), 0, 255).astype(np.float32)
    pts[:, 4] = ring[idx]
    return ScanReturns(points=pts, label=label[idx], actor=actor[idx])
