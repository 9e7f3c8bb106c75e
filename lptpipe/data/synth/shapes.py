"""The analytic shapes the simulated LiDAR sees, packed as rows of one float64 table.

Three kinds cover the synthetic world: boxes rotated about z (buildings, vehicle bodies, barriers),
vertical frustums (poles, trunks, cones, legs; a cylinder when both radii agree) and ellipsoids
rotated about z (tree crowns, hedges, heads). Every row also carries its bounding sphere, which the
ray caster uses to cull, a porosity (the chance that a ray passes through, for foliage) and a swing
amplitude (a leg's stride, applied when an actor is placed at a time).

Actors keep their rows in their own frame (x forward, y left, z up from the ground under them);
`place_rows` moves them into the world for one instant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOX, FRUSTUM, ELLIPSOID = 0, 1, 2

# Columns of a primitive row.
KIND, CX, CY, CZ, COS, SIN, P0, P1, P2, P3, RADIUS, POROSITY, SWING = range(13)
NUM_COLUMNS = 13
# Box: centre (CX, CY, CZ), half extents (P0, P1, P2) along its own x, y, z.
# Frustum: axis at (CX, CY), from z = P2 (radius P0) to z = P3 (radius P1); CZ is the mid height.
# Ellipsoid: centre (CX, CY, CZ), semi-axes (P0, P1, P2) along its own x, y, z.


@dataclass(frozen=True)
class Shapes:
    """Primitive rows with, per row, the general class index and the actor (-1: not a thing)."""

    rows: np.ndarray  # (n, NUM_COLUMNS) float64
    label: np.ndarray  # (n,) uint8, general class index (category.json `index`)
    actor: np.ndarray  # (n,) int32, index into the scene's actors, -1 for stuff
    reflectivity: np.ndarray  # (n,) float32, 0..255 scale

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    @staticmethod
    def empty() -> Shapes:
        return Shapes(
            rows=np.zeros((0, NUM_COLUMNS)),
            label=np.zeros(0, np.uint8),
            actor=np.zeros(0, np.int32),
            reflectivity=np.zeros(0, np.float32),
        )

    @staticmethod
    def concat(parts: list[Shapes]) -> Shapes:
        parts = [p for p in parts if len(p)]
        if not parts:
            return Shapes.empty()
        return Shapes(
            rows=np.concatenate([p.rows for p in parts]),
            label=np.concatenate([p.label for p in parts]),
            actor=np.concatenate([p.actor for p in parts]),
            reflectivity=np.concatenate([p.reflectivity for p in parts]),
        )

    def with_actor(self, actor: int) -> Shapes:
        return Shapes(self.rows, self.label, np.full(len(self), actor, np.int32), self.reflectivity)


class ShapeBuilder:
    """Collects primitives one by one (world and actor templates are small), then packs them."""

    def __init__(self) -> None:
        self._rows: list[list[float]] = []
        self._label: list[int] = []
        self._refl: list[float] = []

    def __len__(self) -> int:
        return len(self._rows)

    def box(
        self,
        label: int,
        refl: float,
        cx: float,
        cy: float,
        z0: float,
        length: float,
        width: float,
        height: float,
        yaw: float = 0.0,
        porosity: float = 0.0,
    ) -> None:
        """A box standing on z0, `length` along its heading `yaw`, `width` across."""
        hx, hy, hz = length / 2, width / 2, height / 2
        radius = float(np.sqrt(hx * hx + hy * hy + hz * hz))
        self._add(label, refl, [BOX, cx, cy, z0 + hz, np.cos(yaw), np.sin(yaw), hx, hy, hz, 0.0, radius, porosity, 0.0])

    def frustum(
        self,
        label: int,
        refl: float,
        cx: float,
        cy: float,
        z0: float,
        z1: float,
        r0: float,
        r1: float,
        swing: float = 0.0,
    ) -> None:
        """A vertical cone section from z0 (radius r0) to z1 (radius r1); swing: stride amplitude along x."""
        half = (z1 - z0) / 2
        r = max(r0, r1)
        radius = float(np.sqrt(r * r + half * half)) + abs(swing)
        self._add(label, refl, [FRUSTUM, cx, cy, z0 + half, 1.0, 0.0, r0, r1, z0, z1, radius, 0.0, swing])

    def ellipsoid(
        self,
        label: int,
        refl: float,
        cx: float,
        cy: float,
        cz: float,
        ax: float,
        ay: float,
        az: float,
        yaw: float = 0.0,
        porosity: float = 0.0,
        swing: float = 0.0,
    ) -> None:
        radius = max(ax, ay, az) + abs(swing)
        self._add(
            label, refl, [ELLIPSOID, cx, cy, cz, np.cos(yaw), np.sin(yaw), ax, ay, az, 0.0, radius, porosity, swing]
        )

    def _add(self, label: int, refl: float, row: list[float]) -> None:
        self._rows.append([float(v) for v in row])
        self._label.append(int(label))
        self._refl.append(float(refl))

    def build(self, actor: int = -1) -> Shapes:
        if not self._rows:
            return Shapes.empty()
        n = len(self._rows)
        return Shapes(
            rows=np.array(self._rows, dtype=np.float64).reshape(n, NUM_COLUMNS),
            label=np.array(self._label, dtype=np.uint8),
            actor=np.full(n, actor, dtype=np.int32),
            reflectivity=np.array(self._refl, dtype=np.float32),
        )


def place_rows(
    local: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    yaw: np.ndarray,
    phase: np.ndarray,
) -> np.ndarray:
    """Rows given in their actor's frame, moved to the world; one pose (x, y, z, yaw, gait phase) per row.

    A row's swing moves it along the actor's heading by swing * sin(phase): legs stride as the actor walks.
    """
    out = local.copy()
    c, s = np.cos(yaw), np.sin(yaw)
    lx = local[:, CX] + local[:, SWING] * np.sin(phase)
    ly = local[:, CY]
    out[:, CX] = x + c * lx - s * ly
    out[:, CY] = y + s * lx + c * ly
    out[:, CZ] = local[:, CZ] + z
    lc, ls = local[:, COS], local[:, SIN]
    out[:, COS] = c * lc - s * ls
    out[:, SIN] = s * lc + c * ls
    frustum = local[:, KIND] == FRUSTUM
    out[frustum, P2] = local[frustum, P2] + z[frustum]
    out[frustum, P3] = local[frustum, P3] + z[frustum]
    return out


def local_extent(rows: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """Axis-aligned extent (x0, x1, y0, y1, z0, z1) of rows in their own (actor) frame, swing included."""
    x0 = y0 = z0 = np.inf
    x1 = y1 = z1 = -np.inf
    for r in rows:
        kind = int(r[KIND])
        if kind == FRUSTUM:
            rr = max(r[P0], r[P1])
            hx, hy = rr + abs(r[SWING]), rr
            lo, hi = r[P2], r[P3]
        else:
            c, s = abs(r[COS]), abs(r[SIN])
            hx = c * r[P0] + s * r[P1] + abs(r[SWING])
            hy = s * r[P0] + c * r[P1]
            lo, hi = r[CZ] - r[P2], r[CZ] + r[P2]
        x0, x1 = min(x0, r[CX] - hx), max(x1, r[CX] + hx)
        y0, y1 = min(y0, r[CY] - hy), max(y1, r[CY] + hy)
        z0, z1 = min(z0, lo), max(z1, hi)
    return float(x0), float(x1), float(y0), float(y1), float(z0), float(z1)
