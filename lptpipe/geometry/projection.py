"""Spherical projection of a LiDAR cloud to a range image, one function per step (RangeNet++ laserscan style).

Frame and image conventions (nuScenes LIDAR_TOP, which is mounted with a yaw of -90 degrees):
- Points are in the LiDAR sensor frame: +y points forward from the car, +x to its right, +z up.
- Row: the elevation angle pitch = atan2(z, sqrt(x^2 + y^2)) over the field of view [fov_down, fov_up]:
  row = floor((fov_up - pitch) / (fov_up - fov_down) * height). Row 0 is the top of the image (fov_up),
  row height-1 the bottom (fov_down). Points above or below the field of view are clamped into the first
  or last row, as RangeNet++ does.
- Column: the azimuth phi = atan2(x, y), clockwise seen from above, 0 straight ahead, +90 degrees to the
  right: col = floor((phi / pi + 1) / 2 * width). Forward is the centre column width/2, the right side
  is at 3/4 of the width, the left at 1/4, straight behind at the two edges: the picture a viewer facing
  forward sees (RangeNet++'s layout, with nuScenes' forward axis +y in place of KITTI's +x).
- Both are floored, then clamped into the image.
- Invalid points (valid False, or a range that is not finite: a NaN or infinite coordinate, or one beyond
  1.8e19 m whose square overflows float32) get row = col = -1 (EMPTY_POINT).
  They are never written into the image, and their `kept` flag is False.
- Each pixel keeps its closest point; an exact range tie goes to the lower point index.

Ranges and angles are defined in float32, the precision the points are stored in, as numpy's ufuncs
compute them (numpy's float32 arctan2); the binning into pixels runs in float64 and the per-pixel scatter
in numba. The results are exactly those of the sort-based RangeNet++ procedure
(tests/geometry/reference_geometry.py) on the same machine (numpy's arctan2 may differ in the last bit
between CPUs). project_points and project_pixels reach the same pixels with numpy's arctan2 for only the
points near a pixel edge (see _bin_away_from_edges).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from lptpipe.errors import ConfigError

EMPTY_POINT = -1  # pixel_point value of a pixel no point fell into; rows/cols value of an invalid point
EMPTY_RANGE = -1.0  # range channel value of an empty pixel (its other channels hold 0)
CHANNELS = ("range", "intensity", "x", "y", "z")  # order of the range image channels


@dataclass(frozen=True)
class ProjectionParams:
    """The [project] parameters of manifests/stages.toml: image size and vertical field of view."""

    height: int
    width: int
    fov_up_deg: float
    fov_down_deg: float

    def __post_init__(self) -> None:
        for name in ("height", "width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ConfigError(f"project.{name} must be a positive integer, got {value!r}")
        for name in ("fov_up_deg", "fov_down_deg"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not -90.0 <= value <= 90.0:
                raise ConfigError(f"project.{name} must be an angle in degrees within [-90, 90], got {value!r}")
        if not self.fov_up_deg > self.fov_down_deg:
            raise ConfigError(
                f"project.fov_up_deg ({self.fov_up_deg}) must be above project.fov_down_deg ({self.fov_down_deg})"
            )

    def radians(self) -> tuple[float, float]:
        """(fov_up, fov): the top of the field of view and its extent, in radians, as the binning uses them."""
        fov_up = math.radians(self.fov_up_deg)
        return fov_up, fov_up - math.radians(self.fov_down_deg)

    @classmethod
    def from_mapping(cls, section: Mapping[str, Any]) -> ProjectionParams:
        """From the [project] section of stages.toml (after --set overrides); unknown or missing keys are errors."""
        expected = ("height", "width", "fov_up_deg", "fov_down_deg")
        unknown = sorted(set(section) - set(expected))
        missing = [name for name in expected if name not in section]
        if unknown:
            raise ConfigError(f"unknown [project] parameter(s) {', '.join(unknown)}; expected {', '.join(expected)}")
        if missing:
            raise ConfigError(f"missing [project] parameter(s) {', '.join(missing)}")
        return cls(**{name: section[name] for name in expected})


# ------------------------------------------------------------------------------------------------
# Per-point maths


def _xyz_array(xyz: np.ndarray) -> np.ndarray:
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise ValueError(f"expected points of shape (N, 3) or wider, got {xyz.shape}")
    return xyz


def _point_array(name: str, values: np.ndarray, n: int, dtype: type) -> np.ndarray:
    values = np.asarray(values)
    if values.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {values.shape}")
    return np.ascontiguousarray(values, dtype=dtype)


def _coordinates(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z as contiguous float32 columns (ufuncs run several times faster on them than on strided views)."""
    xyz = _xyz_array(xyz)
    x, y, z = (np.ascontiguousarray(xyz[:, i], dtype=np.float32) for i in range(3))
    return x, y, z


def _planar_squared(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", over="ignore"):
        return x * x + y * y


def _ranges_of(planar_squared: np.ndarray, z: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", over="ignore"):
        return np.sqrt(planar_squared + z * z)


def _angles_of(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, planar_squared: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    # atan2 rather than RangeNet's asin(z / r): a point at the origin gets an angle, not NaN.
    with np.errstate(invalid="ignore", over="ignore"):
        return np.arctan2(z, np.sqrt(planar_squared)), np.arctan2(x, y)


def point_ranges(xyz: np.ndarray) -> np.ndarray:
    """Euclidean range of every point, (N,) float32 (NaN or inf where a coordinate is)."""
    x, y, z = _coordinates(xyz)
    return _ranges_of(_planar_squared(x, y), z)


def point_angles(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pitch, azimuth), each (N,) float32 radians: pitch = atan2(z, sqrt(x^2 + y^2)), azimuth = atan2(x, y)."""
    x, y, z = _coordinates(xyz)
    return _angles_of(x, y, z, _planar_squared(x, y))


@njit(cache=True)
def _bin_into(valid, ranges, pitch, azimuth, height, width, fov_up, fov, rows, cols, pixels):
    """rows, cols and the column-major pixel index col * height + row (the scatter's tables' layout, see
    _scatter_pixels) of every point, -1 for an invalid one.

    Without branches, so that it vectorises: every point is binned and an invalid one's garbage (NaN angles)
    is replaced by -1 with a select. Clamping the floored float before converting it equals converting
    first, as the angles bound it far inside int32."""
    last_row = np.float64(height - 1)
    last_col = np.float64(width - 1)
    for i in range(pitch.shape[0]):
        # A finite range means finite coordinates whose squares do not overflow float32.
        ok = valid[i] & np.isfinite(ranges[i])
        v = np.floor((fov_up - np.float64(pitch[i])) / fov * height)
        u = np.floor(0.5 * (np.float64(azimuth[i]) / math.pi + 1.0) * width)
        r = np.int32(min(max(v, 0.0), last_row)) if ok else np.int32(-1)
        c = np.int32(min(max(u, 0.0), last_col)) if ok else np.int32(-1)
        rows[i] = r
        cols[i] = c
        pixels[i] = c * height + r if ok else np.int32(-1)


@njit(cache=True)
def _bin_angles(valid, ranges, pitch, azimuth, height, width, fov_up, fov):
    n = pitch.shape[0]
    rows = np.empty(n, np.int32)
    cols = np.empty(n, np.int32)
    _bin_into(valid, ranges, pitch, azimuth, height, width, fov_up, fov, rows, cols, np.empty(n, np.int32))
    return rows, cols


def _pixel_coordinates(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    planar_squared: np.ndarray,
    ranges: np.ndarray,
    valid: np.ndarray,
    params: ProjectionParams,
) -> tuple[np.ndarray, np.ndarray]:
    pitch, azimuth = _angles_of(x, y, z, planar_squared)
    fov_up, fov = params.radians()
    return _bin_angles(valid, ranges, pitch, azimuth, int(params.height), int(params.width), fov_up, fov)


def pixel_coordinates(
    xyz: np.ndarray,
    height: int,
    width: int,
    fov_up_deg: float,
    fov_down_deg: float,
    valid: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols), each (N,) int32, of every point; -1 for an invalid point (valid False, or a range that
    is not finite: a coordinate NaN or infinite, or so large that its square overflows float32).

    row = floor((fov_up - pitch) / (fov_up - fov_down) * height), col = floor((azimuth / pi + 1) / 2 * width),
    evaluated in float64 and clamped into the image (the module docstring gives the frame: forward +y at
    the centre column, row 0 at fov_up).
    """
    params = ProjectionParams(height, width, fov_up_deg, fov_down_deg)
    x, y, z = _coordinates(xyz)
    n = x.shape[0]
    valid = np.ones(n, np.bool_) if valid is None else _point_array("valid", valid, n, np.bool_)
    planar_squared = _planar_squared(x, y)
    return _pixel_coordinates(x, y, z, planar_squared, _ranges_of(planar_squared, z), valid, params)


# ------------------------------------------------------------------------------------------------
# Per-pixel scatter and the image


@njit(cache=True)
def _scatter_pixels(pixels, ranges, pixel_point, holder_range, kept):
    """Writes each point with a pixel (flat index, -1 for none) into it if it is strictly closer than the
    pixel's holder so far (flat tables: pixel_point all -1, holder_range all +inf; kept all False): points
    go in index order, so an exact tie keeps the lower index.

    Column-major (pixel = col * height + row) because a scan comes in firing order, a firing down one column,
    so consecutive points share a few cache lines; the holder's range per pixel and `kept` updated here spare a
    lookup and a later pass over the image; the body stays in the loop, where numba drops reference counting."""
    for i in range(pixels.shape[0]):
        p = pixels[i]
        if p >= 0 and ranges[i] < holder_range[p]:
            holder_range[p] = ranges[i]
            holder = pixel_point[p]
            if holder >= 0:
                kept[holder] = False
            pixel_point[p] = i
            kept[i] = True


@njit(cache=True)
def _closest_point_scatter(rows, cols, ranges, valid, height, width):
    """(pixel_point as a flat column-major (W * H,) table, kept, bad): bad is the first valid point outside
    the image or with a range that is not finite (nothing is scattered then), else -1."""
    n = rows.shape[0]
    pixels = np.empty(n, np.int32)
    for i in range(n):
        pixels[i] = -1
        if not valid[i]:
            continue
        r = rows[i]
        c = cols[i]
        if r < 0 or r >= height or c < 0 or c >= width or not np.isfinite(ranges[i]):
            return np.full(height * width, -1, np.int32), np.zeros(n, np.bool_), i
        pixels[i] = c * height + r
    pixel_point = np.full(height * width, -1, np.int32)
    holder_range = np.full(height * width, np.inf, ranges.dtype)
    kept = np.zeros(n, np.bool_)
    _scatter_pixels(pixels, ranges, pixel_point, holder_range, kept)
    return pixel_point, kept, -1


def closest_point_image(
    rows: np.ndarray, cols: np.ndarray, ranges: np.ndarray, valid: np.ndarray, height: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """(pixel_point (height, width) int32, kept (N,) bool): the index of the closest point of each pixel.

    pixel_point is -1 where no valid point falls. kept[i] is True when point i is the one its pixel holds.
    An exact range tie goes to the lower point index. Points with valid False are skipped whatever their
    rows/cols (-1 by convention); a valid point must lie inside the image and have a finite range.
    O(N), no sorting: equal to writing the points in order of decreasing range (ties: decreasing index).
    """
    rows = np.asarray(rows)
    if rows.ndim != 1:
        raise ValueError(f"rows must be one-dimensional, got shape {rows.shape}")
    n = rows.shape[0]
    rows = _point_array("rows", rows, n, np.int32)
    cols = _point_array("cols", cols, n, np.int32)
    ranges = _point_array("ranges", ranges, n, np.asarray(ranges).dtype)
    valid = _point_array("valid", valid, n, np.bool_)
    by_column, kept, bad = _closest_point_scatter(rows, cols, ranges, valid, int(height), int(width))
    if bad >= 0:
        raise ValueError(
            f"point {bad} is marked valid but its pixel ({rows[bad]}, {cols[bad]}) is outside the "
            f"{height} x {width} image or its range ({ranges[bad]}) is not finite"
        )
    return np.ascontiguousarray(by_column.reshape(int(width), int(height)).T), kept


def pixel_mask(pixel_point: np.ndarray) -> np.ndarray:
    """(H, W) bool: True where a point was written (unlike RangeNet++'s proj_idx > 0, point 0 counts)."""
    return np.asarray(pixel_point) >= 0


@njit(cache=True)
def _gather_into(points, ranges, holders, row_stride, col_stride, image, pixel_point, write_pixel_point):
    """image (5, H, W) of zeros: each pixel's point's range, intensity and xyz, empty pixels range -1; the
    pixel at (r, c) holds point holders[r * row_stride + c * col_stride] (a flat table in either layout),
    also written to pixel_point (H, W) when write_pixel_point.

    Into np.zeros, and only where there is something to write: the kernel hands over zeroed pages unread,
    where filling an np.empty image makes the CPU read the memory it is about to overwrite."""
    height, width = image.shape[1], image.shape[2]
    for r in range(height):
        for c in range(width):
            p = holders[r * row_stride + c * col_stride]
            if write_pixel_point:
                pixel_point[r, c] = p
            if p < 0:
                image[0, r, c] = -1.0
            else:
                image[0, r, c] = ranges[p]
                image[1, r, c] = points[p, 3]
                image[2, r, c] = points[p, 0]
                image[3, r, c] = points[p, 1]
                image[4, r, c] = points[p, 2]


def range_image(points: np.ndarray, pixel_point: np.ndarray, ranges: np.ndarray | None = None) -> np.ndarray:
    """(5, H, W) float32 image, channels [range, intensity, x, y, z] (CHANNELS) of each pixel's point.

    An empty pixel holds range -1 (EMPTY_RANGE) and 0 in the four other channels. Values are raw (metres,
    intensity as stored, 0..255 in nuScenes); normalisation belongs to the model. `ranges` (N,) defaults
    to point_ranges(points).
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 4:
        raise ValueError(f"expected points of shape (N, 4) or wider [x, y, z, intensity, ...], got {points.shape}")
    pixel_point = np.ascontiguousarray(pixel_point, dtype=np.int32)
    if pixel_point.ndim != 2:
        raise ValueError(f"pixel_point must be an (H, W) image, got shape {pixel_point.shape}")
    n = points.shape[0]
    if pixel_point.max(initial=-1) >= n:
        raise ValueError(f"pixel_point refers to point {pixel_point.max()} but there are {n} points")
    ranges = point_ranges(points) if ranges is None else _point_array("ranges", ranges, n, np.float32)
    height, width = pixel_point.shape
    image = np.zeros((len(CHANNELS), height, width), np.float32)
    unused = np.empty((1, 1), np.int32)  # the caller's table may be read-only: never handed in for writing
    _gather_into(np.ascontiguousarray(points, dtype=np.float32), ranges, pixel_point.reshape(-1), width, 1, image,
                 unused, False)
    return image


# ------------------------------------------------------------------------------------------------
# The fused path of project_points / project_pixels
#
# The same pixels as the step functions above, in numba passes over per-thread scratch buffers reused from call
# to call: fresh intermediates per call cost as much in page faults as the arithmetic. Most points are binned
# without numpy's arctan2 (_bin_away_from_edges), which is scalar libm on CPUs without AVX-512.


_PAGE = 4096
_STAGGER = 320  # bytes between the page offsets of the arrays that one loop reads and writes together
# The page-offset slot of every scratch buffer and output of the fused path, each its own.
_SLOTS = {name: slot for slot, name in enumerate(
    ("x", "y", "z", "rho", "holder", "pixel_point", "pixels", "ranges", "rows", "cols", "kept", "pixel_point_out",
     "near_edge")
)}


def _page_offset_array(n: int, dtype: type, slot: int) -> np.ndarray:
    """An (n,) array that starts 128 + 320 * slot bytes (mod 4 KiB) into a page.

    Large allocations all start at the same page offset (glibc maps them fresh), and arrays that share their
    low 12 address bits make the CPU stall loads behind unrelated stores (4K aliasing). Slots 0 to 12 lie at
    distinct offsets, none within 100 bytes of numpy's usual 16."""
    itemsize = np.dtype(dtype).itemsize
    raw = np.empty(max(n, 1) * itemsize + _PAGE, np.uint8)
    start = (128 + _STAGGER * slot - raw.ctypes.data) % _PAGE
    return raw[start : start + n * itemsize].view(dtype)


class _Scratch(threading.local):
    """Per-thread buffers that only grow, each at its page offset of _SLOTS; a view of the first n elements
    is handed out."""

    def __init__(self) -> None:
        self.buffers: dict[str, np.ndarray] = {}

    def take(self, name: str, n: int, dtype: type) -> np.ndarray:
        buffer = self.buffers.get(name)
        if buffer is None or buffer.shape[0] < n or buffer.dtype != dtype:
            buffer = _page_offset_array(max(n, 1), dtype, _SLOTS[name])
            self.buffers[name] = buffer
        return buffer[:n]


_scratch = _Scratch()


@njit(cache=True)
def _split_and_range(points, x, y, z, rho, ranges):
    """x, y, z, sqrt(x^2 + y^2) and the range of every point, in float32 as _ranges_of / _angles_of.
    Two loops: the one that reads `points` (row stride known only at run time) cannot vectorise, the maths
    over the contiguous columns can."""
    for i in range(points.shape[0]):
        x[i] = points[i, 0]
        y[i] = points[i, 1]
        z[i] = points[i, 2]
    for i in range(x.shape[0]):
        planar = x[i] * x[i] + y[i] * y[i]
        rho[i] = np.sqrt(planar)
        ranges[i] = np.sqrt(planar + z[i] * z[i])


def _atan_series_coefficients(degree: int) -> tuple[np.float32, ...]:
    """c_0..c_degree with atan(s) ~ s * sum_k c_k s^(2k) on |s| <= tan(pi/8), fitted at Chebyshev nodes
    (max error about 1e-11 at degree 5 in float64; in float32 the rounding of the evaluation dominates)."""
    top = math.tan(math.pi / 8) ** 2
    nodes = 0.5 * top * (1.0 - np.cos((np.arange(4 * degree) + 0.5) * math.pi / (4 * degree)))
    s = np.sqrt(nodes)
    fit = np.polynomial.Polynomial.fit(nodes, np.arctan(s) / s, degree, domain=[0.0, top], window=[0.0, top])
    return tuple(np.float32(c) for c in fit.convert().coef)


_ATAN_COEFFICIENTS = _atan_series_coefficients(5)
_TAN_PI_8 = np.float32(math.tan(math.pi / 8))
_PI_4 = np.float32(math.pi / 4)
_PI_2 = np.float32(math.pi / 2)
_PI = np.float32(math.pi)
_ZERO = np.float32(0.0)
_ONE = np.float32(1.0)
# How close (radians) to a pixel edge a point's approximate angle may come and still be binned by it. The
# approximation is off by at most 4e-7 (tests/geometry/test_geometry_projection.py measures it); numpy's
# float32 arctan2 by a few float32 ulps of pi, 2.4e-7 each (glibc's atan2f within one ulp; numpy's AVX-512 loop,
# from SVML, within four, numpy PR 19478); the float32 pixel position by a few roundings (under 1e-6 radians).
# 1e-5 is over four times the worst case of all of them together, and sends about 1 % of a triplet's points to numpy.
ANGLE_MARGIN = 1e-5


@njit(cache=True, error_model="numpy", inline="always")
def _approximate_atan2(num, den, c):
    """atan2(num, den) of two float32 values, in float32 arithmetic, within 4e-7; NaN for (0, 0). An odd
    polynomial on the octant after reducing the ratio beyond tan(pi/8) by atan(t) = pi/4 + atan((t-1)/(t+1))."""
    a = abs(num)
    b = abs(den)
    small = min(a, b)
    big = max(a, b)
    # t = small / big; beyond tan(pi/8), (t - 1) / (t + 1) = (small - big) / (small + big): one division either way
    reduce = small > _TAN_PI_8 * big
    s = (small - big if reduce else small) / (small + big if reduce else big)
    w = s * s
    p = c[5]
    p = p * w + c[4]
    p = p * w + c[3]
    p = p * w + c[2]
    p = p * w + c[1]
    p = p * w + c[0]
    r = s * p + (_PI_4 if reduce else _ZERO)
    r = _PI_2 - r if a > b else r
    r = _PI - r if den < _ZERO else r
    return math.copysign(r, num)  # atan2's sign of zero too: atan2(-0, -1) = -pi


@njit(cache=True, error_model="numpy")
def _bin_away_from_edges(valid, ranges, x, y, z, rho, height, width, fov_up, row_scale, col_scale, row_margin,
                         col_margin, c, rows, cols, pixels, near_edge):
    """_bin_into's rows, cols and pixels from approximate angles, and near_edge: True for the valid points whose
    approximate row or column position (in pixels, row_scale = height / fov and col_scale = width / 2 pi per
    radian) lies within row_margin / col_margin of an integer, or is NaN; their rows, cols and pixels are
    left to be recomputed from numpy's arctan2. All float32, so that it vectorises where numpy's arctan2 falls
    back to scalar libm calls.

    Why the others get exactly _bin_into's pixels: numpy's float32 angle and the approximate one are both
    within 1e-6 radians of the true atan2 of the same float32 z and rho (or x and y); the float32 position
    computed here is off the exact one by a few float32 roundings of values up to pi radians (under 1e-6
    radians, whatever the image size), _bin_into's float64 one by 1e-15. So the two positions floor to the
    same integer whenever this one keeps the margin (ANGLE_MARGIN radians) from every integer, the image's
    borders and the azimuth's wrap included."""
    last_row = np.float32(height - 1)
    last_col = np.float32(width - 1)
    col_offset = np.float32(0.5 * width)
    for i in range(x.shape[0]):
        ok = valid[i] & np.isfinite(ranges[i])
        v = (fov_up - _approximate_atan2(z[i], rho[i], c)) * row_scale
        u = _approximate_atan2(x[i], y[i], c) * col_scale + col_offset
        v_floor = np.floor(v)
        u_floor = np.floor(u)
        row_clear = min(v - v_floor, v_floor + _ONE - v) >= row_margin
        clear = row_clear & (min(u - u_floor, u_floor + _ONE - u) >= col_margin)
        r = np.int32(min(max(v_floor, _ZERO), last_row)) if ok else np.int32(-1)
        col = np.int32(min(max(u_floor, _ZERO), last_col)) if ok else np.int32(-1)
        rows[i] = r
        cols[i] = col
        pixels[i] = col * height + r if ok else np.int32(-1)
        near_edge[i] = ok & ~clear


def _approximate_binning_constants(params: ProjectionParams) -> tuple[np.float32, ...]:
    """fov_up, row_scale, col_scale, row_margin, col_margin of _bin_away_from_edges, in float32."""
    fov_up, fov = params.radians()
    row_scale = params.height / fov
    col_scale = 0.5 * params.width / math.pi
    return tuple(np.float32(value) for value in
                 (fov_up, row_scale, col_scale, ANGLE_MARGIN * row_scale, ANGLE_MARGIN * col_scale))


@njit(cache=True)
def _reset_and_scatter(pixels, ranges, pixel_point, holder_range, kept):
    """_scatter_pixels into the flat pixel_point and holder_range, and kept, whatever they held. The tables are
    reset here, after the binning, not before it: the binning's 2.5 MB of traffic would push them out of the
    cache again (5 % on a triplet)."""
    holder_range[:] = np.inf
    pixel_point[:] = EMPTY_POINT
    kept[:] = False
    _scatter_pixels(pixels, ranges, pixel_point, holder_range, kept)


def _fused_front(
    points: np.ndarray, valid: np.ndarray, params: ProjectionParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, ranges, kept, pixel_point_by_column) of an (N, >=3) cloud; the last is the flat
    column-major table of holders, a per-thread scratch buffer valid until the next call."""
    n = points.shape[0]
    if points.dtype != np.float32:
        points = points.astype(np.float32)
    x, y, z, rho = (_scratch.take(name, n, np.float32) for name in ("x", "y", "z", "rho"))
    ranges = _page_offset_array(n, np.float32, _SLOTS["ranges"])
    _split_and_range(points, x, y, z, rho, ranges)
    height, width = int(params.height), int(params.width)
    rows, cols = _page_offset_array(n, np.int32, _SLOTS["rows"]), _page_offset_array(n, np.int32, _SLOTS["cols"])
    pixels = _scratch.take("pixels", n, np.int32)
    near_edge = _scratch.take("near_edge", n, np.bool_)
    _bin_away_from_edges(valid, ranges, x, y, z, rho, height, width, *_approximate_binning_constants(params),
                         _ATAN_COEFFICIENTS, rows, cols, pixels, near_edge)
    near = np.flatnonzero(near_edge)
    if near.size:
        # Contiguous copies: numpy's arctan2 takes its SIMD loop (where it has one) on them as on a whole
        # cloud, and that loop gives each element the same value whatever the array's length.
        with np.errstate(invalid="ignore", over="ignore"):
            pitch = np.arctan2(z[near], rho[near])
            azimuth = np.arctan2(x[near], y[near])
        near_rows, near_cols, near_pixels = (np.empty(near.size, np.int32) for _ in range(3))
        _bin_into(np.ones(near.size, np.bool_), ranges[near], pitch, azimuth, height, width, *params.radians(),
                  near_rows, near_cols, near_pixels)
        rows[near] = near_rows
        cols[near] = near_cols
        pixels[near] = near_pixels
    holder_range = _scratch.take("holder", height * width, np.float32)
    pixel_point = _scratch.take("pixel_point", height * width, np.int32)
    kept = _page_offset_array(n, np.bool_, _SLOTS["kept"])
    _reset_and_scatter(pixels, ranges, pixel_point, holder_range, kept)
    return rows, cols, ranges, kept, pixel_point


# ------------------------------------------------------------------------------------------------
# All steps at once


@dataclass(frozen=True, eq=False)
class Projection:
    """Everything the project stage records about one cloud, in the cloud's point order."""

    rows: np.ndarray  # (N,) int32, -1 for an invalid point
    cols: np.ndarray  # (N,) int32, -1 for an invalid point
    ranges: np.ndarray  # (N,) float32, every point, invalid ones included (NaN/inf if a coordinate is)
    pixel_point: np.ndarray  # (H, W) int32, the point each pixel keeps, -1 where empty
    kept: np.ndarray  # (N,) bool, True for the point its pixel keeps
    image: np.ndarray  # (5, H, W) float32, CHANNELS; empty pixels: range -1, the other channels 0

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool, True where a point was written."""
        return pixel_mask(self.pixel_point)


def project_points(points: np.ndarray, valid: np.ndarray | None, params: ProjectionParams) -> Projection:
    """Project an (N, >=4) cloud [x, y, z, intensity, ...] in the LiDAR frame; valid None means all valid.

    A point whose range is not finite (see the module docstring) is invalid even where `valid` says True.
    """
    points = _xyz_array(points)
    if points.shape[1] < 4:
        raise ValueError(f"expected points of shape (N, 4) or wider [x, y, z, intensity, ...], got {points.shape}")
    n = points.shape[0]
    valid = np.ones(n, np.bool_) if valid is None else _point_array("valid", valid, n, np.bool_)
    cloud = np.ascontiguousarray(points, dtype=np.float32)  # once, for both passes
    rows, cols, ranges, kept, by_column = _fused_front(cloud, valid, params)
    height, width = int(params.height), int(params.width)
    pixel_point = _page_offset_array(height * width, np.int32, _SLOTS["pixel_point_out"]).reshape(height, width)
    image = np.zeros((len(CHANNELS), height, width), np.float32)
    _gather_into(cloud, ranges, by_column, 1, height, image, pixel_point, True)
    return Projection(rows=rows, cols=cols, ranges=ranges, pixel_point=pixel_point, kept=kept, image=image)


@dataclass(frozen=True, eq=False)
class PixelProjection:
    """What the project stage records: each point's pixel and range, and whether its pixel keeps it
    (the (H, W) table of holders follows from these: lptpipe_stages.project.pixel_point_image)."""

    rows: np.ndarray  # (N,) int32, -1 for an invalid point
    cols: np.ndarray  # (N,) int32, -1 for an invalid point
    ranges: np.ndarray  # (N,) float32
    kept: np.ndarray  # (N,) bool


def project_pixels(points: np.ndarray, valid: np.ndarray | None, params: ProjectionParams) -> PixelProjection:
    """project_points without the 5-channel image and the pixel table: the project stage's work (infer
    rebuilds both later from these outputs, so the stage never pays for arrays it does not store)."""
    points = _xyz_array(points)
    n = points.shape[0]
    valid = np.ones(n, np.bool_) if valid is None else _point_array("valid", valid, n, np.bool_)
    rows, cols, ranges, kept, _ = _fused_front(points, valid, params)
    return PixelProjection(rows=rows, cols=cols, ranges=ranges, kept=kept)
