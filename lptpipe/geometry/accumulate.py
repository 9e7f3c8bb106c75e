"""Merging the scans of a triplet (t-2, t-1, t) into the LiDAR frame of its current scan t."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lptpipe.errors import ConfigError
from lptpipe.geometry.transforms import relative_transform, transform_points


@dataclass(frozen=True)
class MemberScan:
    """One scan as the accumulator needs it: its points as stored and its two poses."""

    points: np.ndarray  # (n, 5) float32: x, y, z, intensity, ring (sensor frame of this scan)
    valid: np.ndarray  # (n,) bool
    sensor_to_ego: np.ndarray  # (4, 4)
    ego_to_global: np.ndarray  # (4, 4)


@dataclass(frozen=True)
class Triplet:
    """The points of up to three consecutive keyframe scans in the current scan's sensor frame.

    Points are stored member by member, oldest member first, each member in its own file order and
    full length, so that labels can be split back into the member scans without a permutation.
    """

    xyz: np.ndarray  # (P, 3) float32, in the current scan's sensor frame
    intensity: np.ndarray  # (P,) float32
    ring: np.ndarray  # (P,) uint8
    valid: np.ndarray  # (P,) bool: False for points with non-finite values in their scan
    member: np.ndarray  # (P,) uint8: 0 = oldest member ... len(members)-1 = current scan
    point_index: np.ndarray  # (P,) int32: index of the point in its own scan

    @property
    def num_points(self) -> int:
        return int(self.xyz.shape[0])


def merge_scans(members: Sequence[MemberScan]) -> Triplet:
    """Merge the member scans (oldest first, current last) into the current scan's sensor frame.

    Invalid points keep their place (so member order and length survive) with coordinates set to 0;
    `valid` tells downstream stages to ignore them.
    """
    if not members:
        raise ValueError("a triplet needs at least one member scan")
    target = members[-1]
    xyz, intensity, ring, valid, member, index = [], [], [], [], [], []
    for m, scan in enumerate(members):
        pts = scan.points
        ok = scan.valid.copy()
        coords = np.where(ok[:, None], pts[:, :3], 0.0).astype(np.float32)
        if scan is not target:
            to_current = relative_transform(
                scan.sensor_to_ego, scan.ego_to_global, target.sensor_to_ego, target.ego_to_global
            )
            coords = transform_points(to_current, coords)
            coords[~ok] = 0.0
        ring_values = pts[:, 4]
        ring_ok = np.isfinite(ring_values) & (ring_values >= 0) & (ring_values < 256)
        xyz.append(coords)
        intensity.append(np.where(ok, pts[:, 3], 0.0).astype(np.float32))
        ring.append(np.where(ring_ok, ring_values, 0).astype(np.uint8))
        valid.append(ok)
        member.append(np.full(len(pts), m, dtype=np.uint8))
        index.append(np.arange(len(pts), dtype=np.int32))
    return Triplet(
        xyz=np.concatenate(xyz),
        intensity=np.concatenate(intensity),
        ring=np.concatenate(ring),
        valid=np.concatenate(valid),
        member=np.concatenate(member),
        point_index=np.concatenate(index),
    )


def check_num_scans(num_scans: Any) -> int:
    """accumulate.num_scans as an int; ConfigError unless it is a positive integer."""
    if isinstance(num_scans, bool) or not isinstance(num_scans, int | np.integer) or num_scans < 1:
        raise ConfigError(f"accumulate.num_scans must be a positive integer, got {num_scans!r}")
    return int(num_scans)


def triplet_members(keyframe: int, num_scans: int) -> list[int]:
    """Keyframe indices merged for keyframe t: t-num_scans+1 .. t (past only), clipped at the scene start."""
    if num_scans < 1:
        raise ValueError(f"num_scans must be at least 1, got {num_scans}")
    return list(range(max(0, keyframe - num_scans + 1), keyframe + 1))
