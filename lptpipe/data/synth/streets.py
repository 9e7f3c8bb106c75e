"""The street grid of a synthetic scene: axis-aligned streets in the world ("grid") frame.

Streets along x have their centre line at y = coord, streets along y at x = coord. Every street has
driving lanes in both directions, optional parking lanes at the kerbs, an optional raised median
(a traffic island strip, flat.other) and raised sidewalks, some with a grass verge at the kerb.
The whole grid is rotated into the global frame when the dataset is written, so headings in the
global frame are arbitrary.

Cross-section of half a street, from the centre line out: median/2, `lanes` driving lanes, the
parking lane, the kerb, the sidewalk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Street:
    axis: int  # 0: runs along x (centre line y = coord); 1: runs along y (centre line x = coord)
    coord: float
    lanes: int  # driving lanes per direction
    lane_width: float
    parking: float  # parking lane width at each kerb (0: none)
    median: float  # raised median width (0: none)
    sidewalk: float  # kerb to the back of the sidewalk
    verge: float  # grass strip (flat.terrain) along the kerb, part of the sidewalk width (0: none)

    @property
    def half_road(self) -> float:
        """Centre line to kerb."""
        return self.median / 2 + self.lanes * self.lane_width + self.parking

    @property
    def half_width(self) -> float:
        """Centre line to the back of the sidewalk."""
        return self.half_road + self.sidewalk

    def lane_offset(self, side: int, lane: int) -> float:
        """Lateral offset of driving lane `lane` (0: next to the centre) on side `side` (+1/-1)."""
        return side * (self.median / 2 + (lane + 0.5) * self.lane_width)

    @property
    def furniture(self) -> float:
        """Centre line to where poles and trees stand: the middle of the verge, or 0.5 m from the kerb."""
        return self.half_road + (self.verge / 2 if self.verge > 0 else 0.5)

    @property
    def walkway(self) -> tuple[float, float]:
        """Centre line to the near and far edge of the paved walkway."""
        return self.half_road + max(self.verge, 0.9), self.half_width

    def parking_offset(self, side: int) -> float:
        return side * (self.median / 2 + self.lanes * self.lane_width + self.parking / 2)

    def point(self, along: float, lateral: float) -> tuple[float, float]:
        """World (x, y) of a point given along the street and across it (from the centre line)."""
        if self.axis == 0:
            return along, self.coord + lateral
        return self.coord + lateral, along

    def heading(self, direction: int) -> float:
        """Yaw of travel along the street in `direction` (+1: increasing coordinate)."""
        if self.axis == 0:
            return 0.0 if direction > 0 else np.pi
        return np.pi / 2 if direction > 0 else -np.pi / 2


@dataclass(frozen=True)
class StreetGrid:
    along_x: tuple[Street, ...]  # sorted by coord (their y)
    along_y: tuple[Street, ...]  # sorted by coord (their x)
    right_hand: bool  # traffic drives on the right (Boston) or the left (Singapore)

    def streets(self, axis: int) -> tuple[Street, ...]:
        return self.along_x if axis == 0 else self.along_y

    def lane_side(self, axis: int, direction: int) -> int:
        """Which side of the centre line (+1/-1 in lateral coordinates) traffic in `direction` uses."""
        right = -direction if axis == 0 else direction
        return right if self.right_hand else -right

    def crossings(self, street: Street) -> tuple[Street, ...]:
        return self.along_y if street.axis == 0 else self.along_x

    def in_intersection(self, street: Street, along: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether positions along `street` lie within a crossing street's road (plus margin)."""
        along = np.asarray(along, dtype=np.float64)
        inside = np.zeros(along.shape, dtype=bool)
        for c in self.crossings(street):
            inside |= np.abs(along - c.coord) <= c.half_road + margin
        return inside

    def in_crossing_width(self, street: Street, along: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether positions along `street` lie within a crossing street's full width (sidewalks too)."""
        along = np.asarray(along, dtype=np.float64)
        inside = np.zeros(along.shape, dtype=bool)
        for c in self.crossings(street):
            inside |= np.abs(along - c.coord) <= c.half_width + margin
        return inside


def random_street(rng: np.random.Generator, axis: int, coord: float, *, start: bool = False) -> Street:
    """A street with random lanes, widths, parking and median. The start street always has parking
    lanes and a wide sidewalk with a verge, so the showcase objects fit along it."""
    lanes = int(rng.choice([1, 2], p=[0.5, 0.5]))
    lane_width = float(rng.uniform(3.0, 3.6))
    parking = float(rng.uniform(2.2, 2.5)) if (start or rng.random() < 0.7) else 0.0
    median = float(rng.uniform(1.0, 2.4)) if lanes == 2 and rng.random() < 0.4 else 0.0
    sidewalk = float(rng.uniform(3.8, 5.5)) if start else float(rng.uniform(2.6, 5.5))
    verge = float(rng.uniform(0.8, 1.5)) if (start or (sidewalk >= 3.2 and rng.random() < 0.6)) else 0.0
    return Street(axis, coord, lanes, lane_width, parking, median, sidewalk, verge)


def make_street_grid(rng: np.random.Generator, span: float, right_hand: bool) -> StreetGrid:
    """Streets out to +-span around the origin. The start street runs along x at y = 0; the crossing
    street behind the ego's start is at x = 0 and the next one at least 110 m ahead, so the first
    stretch of the route is long enough for the showcase objects."""
    start = random_street(rng, 0, 0.0, start=True)
    along_x = [start]
    along_y = [random_street(rng, 1, 0.0)]
    coord = 0.0
    first = True
    while coord < span:
        coord += float(rng.uniform(110.0, 140.0)) if first else float(rng.uniform(60.0, 120.0))
        first = False
        along_y.append(random_street(rng, 1, coord))
    coord = 0.0
    while coord > -span:
        coord -= float(rng.uniform(60.0, 120.0))
        along_y.append(random_street(rng, 1, coord))
    for sign in (1.0, -1.0):
        coord = 0.0
        while abs(coord) < span:
            coord += sign * float(rng.uniform(60.0, 120.0))
            along_x.append(random_street(rng, 0, coord))
    return StreetGrid(
        along_x=tuple(sorted(along_x, key=lambda s: s.coord)),
        along_y=tuple(sorted(along_y, key=lambda s: s.coord)),
        right_hand=right_hand,
    )
