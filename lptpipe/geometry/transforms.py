"""Rigid transforms as 4x4 homogeneous matrices; quaternions in nuScenes' scalar-first order [w, x, y, z]."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def quaternion_to_matrix(q_wxyz: Sequence[float]) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion [w, x, y, z] (normalised here, as pyquaternion does)."""
    w, x, y, z = (float(v) for v in q_wxyz)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {list(q_wxyz)} has no rotation (norm {n})")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ],
        dtype=np.float64,
    )


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] with w >= 0 of a rotation matrix (3, 3)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q, dtype=np.float64)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def yaw_to_quaternion(yaw: float) -> np.ndarray:
    """Quaternion [w, x, y, z] of a rotation by `yaw` radians about +z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)], dtype=np.float64)


def make_transform(translation: Sequence[float], rotation_wxyz: Sequence[float]) -> np.ndarray:
    """4x4 matrix that maps a point p to R(q) p + t (nuScenes' sensor->ego and ego->global records)."""
    t = np.asarray(translation, dtype=np.float64)
    if t.shape != (3,):
        raise ValueError(f"translation must have 3 values, got {list(translation)}")
    if not np.isfinite(t).all():
        raise ValueError(f"translation must be finite, got {list(translation)}")
    out = np.eye(4, dtype=np.float64)
    out[:3, :3] = quaternion_to_matrix(rotation_wxyz)
    out[:3, 3] = t
    return out


def invert_transform(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform, exact for rotations (R^T, -R^T t)."""
    r = transform[:3, :3]
    out = np.eye(4, dtype=np.float64)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ transform[:3, 3]
    return out


def yaw_mirror_transform(yaw: float, mirror: bool) -> np.ndarray:
    """4x4 matrix that mirrors x -> -x (when `mirror`) and then rotates by `yaw` radians about +z.

    In the lidar frame (x right, y forward: lptpipe.geometry.projection's azimuth atan2(x, y)) the mirror
    swaps left for right. Both keep every point's range and elevation, so the spherical projection of the
    result is the same scan seen from another heading (a column shift) or mirrored (a column flip).
    """
    out = np.eye(4, dtype=np.float64)
    out[:3, :3] = quaternion_to_matrix(yaw_to_quaternion(yaw)) @ np.diag([-1.0 if mirror else 1.0, 1.0, 1.0])
    return out


def transform_points(transform: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points; float64 arithmetic, result in the input dtype."""
    xyz = np.asarray(xyz)
    p = xyz.astype(np.float64, copy=False)
    out = p @ transform[:3, :3].T + transform[:3, 3]
    return out.astype(xyz.dtype, copy=False)


def relative_transform(
    source_sensor_to_ego: np.ndarray,
    source_ego_to_global: np.ndarray,
    target_sensor_to_ego: np.ndarray,
    target_ego_to_global: np.ndarray,
) -> np.ndarray:
    """Transform from one scan's sensor frame into another's: inv(CS_t) inv(EP_t) EP_s CS_s."""
    return (
        invert_transform(target_sensor_to_ego)
        @ invert_transform(target_ego_to_global)
        @ source_ego_to_global
        @ source_sensor_to_ego
    )
