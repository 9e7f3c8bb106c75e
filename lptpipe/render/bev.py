"""Bird's-eye view: a scan's points rasterised into a square image around the ego, heading up.

The points are taken into the ego frame first (x forward, y left, z up; nuScenes' LIDAR_TOP is mounted yawed by
-90 degrees, so in its own frame forward is +y), then forward is up in the image and left is left. Where several
points fall into one pixel the one drawn last in `order` wins: things over stuff over void, and the higher point
among equals, as a view from above would show them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from lptpipe.label_space import LabelSpace, nuscenes_label_space
from lptpipe.render.palette import BACKGROUND
from lptpipe.taxonomy import LABEL_DIVISOR

# Height bands that keep the layers apart in draw_order: no point of a scan is 1000 m above another.
_LAYER_STEP = 1e4


@dataclass(frozen=True)
class BevGrid:
    """A square of side 2 * range_m metres around the ego, `size` pixels wide."""

    range_m: float
    size: int

    @property
    def metres_per_pixel(self) -> float:
        return 2.0 * self.range_m / self.size

    def pixels(self, xy_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) int32 of ego-frame (x forward, y left) positions; -1 for both outside the square."""
        xy = np.asarray(xy_ego, dtype=np.float64).reshape(-1, 2)
        scale = self.size / (2.0 * self.range_m)
        rows = np.floor((self.range_m - xy[:, 0]) * scale)
        cols = np.floor((self.range_m - xy[:, 1]) * scale)
        inside = (rows >= 0) & (rows < self.size) & (cols >= 0) & (cols < self.size) & np.isfinite(rows + cols)
        return (np.where(inside, rows, -1).astype(np.int32), np.where(inside, cols, -1).astype(np.int32))


def ego_points(points: np.ndarray, sensor_to_ego: np.ndarray) -> np.ndarray:
    """(N, 3) float32 ego-frame positions of sensor-frame points (N, >=3)."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    return (xyz @ sensor_to_ego[:3, :3].T + sensor_to_ego[:3, 3]).astype(np.float32)


def draw_order(labels: np.ndarray, z: np.ndarray, label_space: LabelSpace | None = None) -> np.ndarray:
    """(N,) float64 key, highest drawn on top: things over stuff over void, higher points over lower ones; the things
    those of the label space (None: nuScenes')."""
    last_thing = (label_space or nuscenes_label_space()).last_thing
    cls = np.asarray(labels).astype(np.int64) // LABEL_DIVISOR
    layer = np.where(cls == 0, 0, np.where(cls <= last_thing, 2, 1))
    return layer * _LAYER_STEP + np.clip(np.nan_to_num(np.asarray(z, dtype=np.float64)), -1e3, 1e3)


@njit(cache=True)
def _splat(rows, cols, colours, order, dot, image, best):
    size = image.shape[0]
    for i in range(rows.shape[0]):
        r0 = rows[i]
        c0 = cols[i]
        if r0 < 0:
            continue
        key = order[i]
        for dr in range(dot):
            r = r0 + dr
            if r >= size:
                break
            for dc in range(dot):
                c = c0 + dc
                if c >= size:
                    break
                if key >= best[r, c]:
                    best[r, c] = key
                    image[r, c, 0] = colours[i, 0]
                    image[r, c, 1] = colours[i, 1]
                    image[r, c, 2] = colours[i, 2]


def rasterise(rows: np.ndarray, cols: np.ndarray, colours: np.ndarray, order: np.ndarray, size: int,
              dot: int = 2, background: tuple[int, int, int] = BACKGROUND) -> np.ndarray:
    """(size, size, 3) uint8: each point a dot x dot square of its colour at (row, col) (row -1: not drawn), the
    point of highest `order` on top; ties go to the later point."""
    image = np.empty((size, size, 3), dtype=np.uint8)
    image[:] = np.asarray(background, dtype=np.uint8)
    best = np.full((size, size), -np.inf)
    _splat(np.ascontiguousarray(rows, dtype=np.int32), np.ascontiguousarray(cols, dtype=np.int32),
           np.ascontiguousarray(colours, dtype=np.uint8), np.ascontiguousarray(order, dtype=np.float64), int(dot),
           image, best)
    return image


def bev_image(xyz_ego: np.ndarray, colours: np.ndarray, labels: np.ndarray, grid: BevGrid, dot: int = 2,
              label_space: LabelSpace | None = None) -> np.ndarray:
    """(S, S, 3) uint8 bird's-eye view of ego-frame points in their colours, drawn in draw_order of their labels."""
    rows, cols = grid.pixels(xyz_ego[:, :2])
    return rasterise(rows, cols, colours, draw_order(labels, xyz_ego[:, 2], label_space), grid.size, dot)


def label_centroids(xy: np.ndarray, labels: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                     np.ndarray]:
    """Labels where `keep` (N,) holds, their (K, 2) mean positions and (K,) point counts, labels ascending."""
    values, inverse = np.unique(np.asarray(labels)[keep], return_inverse=True)
    counts = np.bincount(inverse, minlength=len(values))
    xy = np.asarray(xy, dtype=np.float64)[keep]
    centre = np.stack([np.bincount(inverse, weights=xy[:, i], minlength=len(values)) for i in range(2)], axis=1)
    return values.astype(np.int64), centre / np.maximum(counts, 1)[:, None], counts
