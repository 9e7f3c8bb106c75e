"""Plain references for lptpipe.geometry.projection and lptpipe.geometry.knn, and a procedural test cloud.

The references follow the way RangeNet++ (lidar-bonnetal) writes these algorithms, not its code:
- projection: numpy over all points, points sorted by decreasing range and written with fancy-index
  assignment so that the closest point of a pixel is written last and wins;
- KNN: torch on CPU, unfold of the range and label images, gather at each point's pixel, sort of the
  window distances, one-hot scatter_add vote.
They make the same decisions as lptpipe so that their outputs are identical array for array:
- ranges and angles in float32, the binning in float64, with the same expressions (rounding included)
  as lptpipe's;
- range ties: RangeNet's argsort is not stable; here a stable ascending argsort is reversed, so among equal
  ranges the lowest point index is written last and wins;
- numpy does not promise an order for repeated indices in a fancy assignment; for one-dimensional index
  arrays of a single assignment it writes in order (last one wins), which RangeNet++ relies on too;
- torch.topk does not define which of equal values it returns; a stable argsort of the window distances
  is used instead, so equal distances keep row-major window order as lptpipe does;
- out-of-image neighbours: RangeNet unfolds with zero padding, which gives them range 0 (and label 0);
  here the range image is padded with -1 so they are +inf like empty pixels, as lptpipe defines;
- the vote excludes only the invalid bin, so void (0) can win (EfficientLPS), and torch.argmax returns the
  first maximum, i.e. ties go to the lowest id.
Also test clouds: a procedural HDL-32E street (no dataset needed) and a triplet of a synthetic dataset.
Not shipped in lptpipe; used by test_geometry_projection.py and test_geometry_knn.py beside it and by
benchmarks/bench_geometry.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

# ------------------------------------------------------------------------------------------------
# Projection, laserscan style


def reference_project_pixels(
    points: np.ndarray, valid: np.ndarray | None, height: int, width: int, fov_up_deg: float, fov_down_deg: float
) -> dict[str, np.ndarray]:
    """reference_project's per-point outputs (the project stage's): rows, cols, ranges, pixel_point, kept."""
    return _project_sorted(points, valid, height, width, fov_up_deg, fov_down_deg)[0]


def _project_sorted(
    points: np.ndarray, valid: np.ndarray | None, height: int, width: int, fov_up_deg: float, fov_down_deg: float
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The per-point outputs and the write order (usable points by decreasing range), which RangeNet++
    sorts once and uses for every channel."""
    n = points.shape[0]
    usable = np.ones(n, bool) if valid is None else valid.astype(bool).copy()
    scan_x = points[:, 0].astype(np.float32)
    scan_y = points[:, 1].astype(np.float32)
    scan_z = points[:, 2].astype(np.float32)
    with np.errstate(invalid="ignore", over="ignore"):
        depth = np.sqrt(scan_x * scan_x + scan_y * scan_y + scan_z * scan_z)
        pitch = np.arctan2(scan_z, np.sqrt(scan_x * scan_x + scan_y * scan_y)).astype(np.float64)
        yaw = np.arctan2(scan_x, scan_y).astype(np.float64)
    usable &= np.isfinite(depth)
    fov_up = math.radians(fov_up_deg)
    fov = fov_up - math.radians(fov_down_deg)
    with np.errstate(invalid="ignore"):
        proj_y = np.floor((fov_up - pitch) / fov * height)
        proj_x = np.floor(0.5 * (yaw / math.pi + 1.0) * width)
    proj_y = np.where(usable, np.maximum(0, np.minimum(height - 1, proj_y)), -1).astype(np.int32)
    proj_x = np.where(usable, np.maximum(0, np.minimum(width - 1, proj_x)), -1).astype(np.int32)
    indices = np.flatnonzero(usable)
    order = indices[np.argsort(depth[indices], kind="stable")[::-1]]
    proj_idx = np.full((height, width), -1, dtype=np.int32)
    proj_idx[proj_y[order], proj_x[order]] = order
    kept = np.zeros(n, dtype=bool)
    kept[proj_idx[proj_idx >= 0]] = True
    return {"rows": proj_y, "cols": proj_x, "ranges": depth, "pixel_point": proj_idx, "kept": kept}, order


def reference_project(
    points: np.ndarray, valid: np.ndarray | None, height: int, width: int, fov_up_deg: float, fov_down_deg: float
) -> dict[str, np.ndarray]:
    """rows, cols, ranges, pixel_point, kept and the (5, H, W) [range, intensity, x, y, z] image."""
    out, order = _project_sorted(points, valid, height, width, fov_up_deg, fov_down_deg)
    # RangeNet++ writes every channel in order of decreasing range, so the closest point of a pixel wins.
    rows, cols = out["rows"][order], out["cols"][order]
    image = np.zeros((5, height, width), dtype=np.float32)
    image[0] = -1.0
    image[0, rows, cols] = out["ranges"][order]
    image[1, rows, cols] = points[order, 3]
    image[2, rows, cols] = points[order, 0]
    image[3, rows, cols] = points[order, 1]
    image[4, rows, cols] = points[order, 2]
    out["image"] = image
    return out


# ------------------------------------------------------------------------------------------------
# KNN, unfold style


def reference_inverse_gaussian(window: int, sigma: float) -> torch.Tensor:
    """(window^2,) float32: 1 - G, G the normalised Gaussian, row-major."""
    coords = torch.arange(window, dtype=torch.float64) - (window - 1) / 2.0
    grid_y, grid_x = torch.meshgrid(coords, coords, indexing="ij")
    gaussian = torch.exp(-(grid_y**2 + grid_x**2) / (2.0 * sigma * sigma))
    gaussian = gaussian / gaussian.sum()
    return (1.0 - gaussian).reshape(-1).to(torch.float32)


@torch.no_grad()
def reference_knn_vote(
    range_img: np.ndarray,
    label_img: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    ranges: np.ndarray,
    *,
    window: int = 5,
    k: int = 5,
    cutoff: float = 1.0,
    sigma: float = 1.0,
    num_labels: int | None = None,
) -> np.ndarray:
    """(P,) int32 labels, lptpipe.geometry.knn.knn_vote's contract; memory O(P * (window^2 + num_labels))."""
    width = range_img.shape[1]
    num_labels = int(label_img.max()) + 1 if num_labels is None else num_labels
    pad = (window - 1) // 2
    has_pixel = (rows >= 0) & (cols >= 0)
    idx_list = torch.from_numpy(rows[has_pixel].astype(np.int64) * width + cols[has_pixel])
    unproj_range = torch.from_numpy(ranges[has_pixel].astype(np.float32))

    proj_range = torch.from_numpy(range_img.astype(np.float32))[None, None]
    proj_range = F.pad(proj_range, (pad, pad, pad, pad), value=-1.0)
    unfold_range = F.unfold(proj_range, kernel_size=window)  # (1, S^2, H*W)
    unfold_k_range = unfold_range[0][:, idx_list]  # (S^2, P)
    unfold_k_range[unfold_k_range < 0] = float("inf")
    centre = (window * window - 1) // 2
    unfold_k_range[centre] = unproj_range

    k2_distances = torch.abs(unfold_k_range - unproj_range[None]) * reference_inverse_gaussian(window, sigma)[:, None]
    knn_idx = torch.argsort(k2_distances, dim=0, stable=True)[:k]  # (k, P)
    knn_distances = torch.gather(k2_distances, 0, knn_idx)

    # Labels as float go through unfold exactly (ids < 2^24).
    proj_label = torch.from_numpy(label_img.astype(np.float32))[None, None]
    unfold_label = F.unfold(F.pad(proj_label, (pad, pad, pad, pad), value=0.0), kernel_size=window)
    unfold_k_label = unfold_label[0][:, idx_list]
    knn_label = torch.gather(unfold_k_label, 0, knn_idx).long()
    knn_label[knn_distances > cutoff] = num_labels

    onehot = torch.zeros((num_labels + 1, idx_list.shape[0]), dtype=torch.float32)
    onehot.scatter_add_(0, knn_label, torch.ones_like(knn_label, dtype=torch.float32))
    winners = onehot[:num_labels].argmax(dim=0)  # first maximum: ties to the lowest id; void may win

    out = np.zeros(rows.shape[0], dtype=np.int32)
    out[has_pixel] = winners.numpy().astype(np.int32)
    return out


# ------------------------------------------------------------------------------------------------
# A procedural HDL-32E cloud: a street seen by a spinning 32-beam LiDAR (nuScenes LIDAR_TOP frame,
# +x right, +y forward, +z up), for tests and benchmarks when no synthetic dataset is at hand.

HDL32E_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)  # bottom beam first, 1.33 deg apart
HDL32E_FIRINGS = 1084
SENSOR_HEIGHT = 1.84

GROUND_ID, WALL_ID = 1, 2  # compact panoptic ids of the stuff; boxes get 3, 4, ...


@dataclass(frozen=True)
class Box:
    centre: tuple[float, float, float]
    size: tuple[float, float, float]


def street_boxes(rng: np.random.Generator, count: int = 12) -> list[Box]:
    """Parked cars along both kerbs of a street along +y."""
    boxes = []
    for i in range(count):
        side = -1 if i % 2 == 0 else 1
        x = side * rng.uniform(4.0, 5.5)
        y = rng.uniform(-40.0, 60.0)
        length, widthx, heightz = rng.uniform(3.8, 5.0), rng.uniform(1.7, 2.0), rng.uniform(1.4, 1.9)
        boxes.append(Box((x, y, -SENSOR_HEIGHT + heightz / 2), (widthx, length, heightz)))
    return boxes


def hdl32e_scan(
    origin: np.ndarray, boxes: list[Box], rng: np.random.Generator, walls_x: tuple[float, float] = (-9.0, 11.0)
) -> tuple[np.ndarray, np.ndarray]:
    """One sweep from `origin` (world, sensor axes = world axes): (points (N, 5) [x, y, z, intensity, ring]
    relative to origin, compact panoptic ids (N,)); rays hitting nothing within 80 m give no point."""
    elevation = np.radians(HDL32E_ELEVATIONS_DEG)[:, None]
    azimuth = 2 * np.pi * (np.arange(HDL32E_FIRINGS) + rng.uniform()) / HDL32E_FIRINGS
    azimuth = azimuth[None, :]
    components = (np.cos(elevation) * np.sin(azimuth), np.cos(elevation) * np.cos(azimuth), np.sin(elevation))
    direction = np.stack(np.broadcast_arrays(*components), axis=-1).reshape(-1, 3)
    ring = np.repeat(np.arange(32), HDL32E_FIRINGS)
    num_rays = direction.shape[0]
    hit_t = np.full(num_rays, np.inf)
    hit_id = np.zeros(num_rays, np.int64)

    def take(t: np.ndarray, ids: np.ndarray | int) -> None:
        closer = (t > 0.5) & (t < hit_t)
        hit_t[closer] = t[closer]
        hit_id[closer] = ids if np.isscalar(ids) else ids[closer]

    with np.errstate(divide="ignore", invalid="ignore"):
        take((-SENSOR_HEIGHT - origin[2]) / direction[:, 2], GROUND_ID)
        for wall in walls_x:
            t = (wall - origin[0]) / direction[:, 0]
            z = origin[2] + t * direction[:, 2]
            take(np.where(z < 12.0, t, np.inf), WALL_ID)
        for i, box in enumerate(boxes):
            lo = np.asarray(box.centre) - np.asarray(box.size) / 2 - origin
            hi = lo + np.asarray(box.size)
            t1, t2 = lo / direction, hi / direction
            t_near = np.minimum(t1, t2).max(axis=1)
            t_far = np.maximum(t1, t2).min(axis=1)
            take(np.where(t_near <= t_far, t_near, np.inf), 3 + i)
    hit = hit_t < 80.0
    t = hit_t[hit] + rng.normal(0.0, 0.01, size=int(hit.sum()))
    xyz = direction[hit] * t[:, None]
    ids = hit_id[hit]
    intensity = np.where(ids == GROUND_ID, 12.0, np.where(ids == WALL_ID, 60.0, 140.0))
    intensity = np.clip(np.round(intensity + rng.normal(0, 8, size=ids.shape[0])), 0, 255)
    points = np.column_stack([xyz, intensity, ring[hit]]).astype(np.float32)
    return points, ids.astype(np.int32)


def procedural_triplet(seed: int = 0, speed_mps: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Three scans 0.5 s apart, the car driving along +y, merged in the frame of the last one:
    (points (N, 5) float32, compact panoptic ids (N,) int32); about 100k points."""
    rng = np.random.default_rng(seed)
    boxes = street_boxes(rng)
    origins = [np.array([0.0, speed_mps * 0.5 * k, 0.0]) for k in range(3)]
    clouds, labels = [], []
    for origin in origins:
        points, ids = hdl32e_scan(origin, boxes, rng)
        points[:, :3] += (origin - origins[-1]).astype(np.float32)
        clouds.append(points)
        labels.append(ids)
    return np.concatenate(clouds), np.concatenate(labels)


def synthetic_triplet(reader, scene_name: str, keyframe: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Keyframes keyframe-2 .. keyframe of a scene of a dataset (synthetic or real) merged by
    lptpipe.geometry.accumulate into the current scan's frame: (points (N, 5) [x, y, z, intensity, ring],
    valid (N,), compact panoptic ids (N,) int32 with 0 = void, member (N,) 0..2)."""
    from lptpipe.geometry.accumulate import MemberScan, merge_scans

    scans = reader.scene(scene_name).keyframes[keyframe - 2 : keyframe + 1]
    members, panoptic = [], []
    for scan in scans:
        cloud = scan.load_points()
        members.append(MemberScan(cloud.points, cloud.valid, scan.sensor_to_ego, scan.ego_to_global))
        panoptic.append(scan.load_panoptic(cloud.num_points))
    triplet = merge_scans(members)
    points = np.column_stack([triplet.xyz, triplet.intensity, triplet.ring]).astype(np.float32)
    panoptic = np.concatenate(panoptic).astype(np.int64)
    panoptic[panoptic // 1000 == 0] = 0  # general class 0 (noise) is void whatever its instance
    ids = np.unique(panoptic, return_inverse=True)[1].astype(np.int32)
    if panoptic.min() > 0:
        ids += 1  # keep 0 for void even when no point is void
    return points, triplet.valid, ids, triplet.member
