"""The one code path from a native range image (and its labels) to the network input size and back.

Both the infer backend and training use these functions, so the network sees at inference exactly what it was
trained on. The image is normalised first (empty pixels become 0, as RangeNet++ / EfficientLPS do) and then
resized bilinearly (align_corners=False, as EfficientLPS's Resize); labels are resized with nearest sampling at
pixel centres: output pixel i reads input pixel floor((i + 0.5) * in / out), the same geometry as the bilinear
resize (PIL's NEAREST, torch's "nearest-exact"), computed in integers so it is exact. Shrinking training labels
(resize_panoptic) prefers, within each output pixel's footprint, a pixel that has a label: the native range image
is sparse, and the nearest pixel alone would drop most labels.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit

from lptpipe.model.normalisation import NUM_CHANNELS, Normalisation
from lptpipe.panoptic_image import PanopticImage, compact_instances


def _size(size: Sequence[int], what: str) -> tuple[int, int]:
    if len(size) != 2 or any(isinstance(v, bool) or int(v) != v or int(v) < 1 for v in size):
        raise ValueError(f"{what} must be (height, width) of positive integers, got {tuple(size)}")
    return int(size[0]), int(size[1])


def prepare_image(image: np.ndarray, normalisation: Normalisation, input_size: Sequence[int]) -> torch.Tensor:
    """(5, H, W) native [range, intensity, x, y, z] (range -1 on empty pixels) -> (5, h, w) float32 network input.

    (value - mean) / std on non-empty pixels and 0 on empty ones, then a bilinear resize to input_size.
    """
    height, width = _size(input_size, "input_size")
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[0] != NUM_CHANNELS:
        raise ValueError(f"expected a ({NUM_CHANNELS}, H, W) range image, got shape {image.shape}")
    values = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))
    if not bool(torch.isfinite(values).all()):
        raise ValueError("the range image holds values that are not finite")
    mean = torch.tensor(normalisation.mean, dtype=torch.float32).view(NUM_CHANNELS, 1, 1)
    std = torch.tensor(normalisation.std, dtype=torch.float32).view(NUM_CHANNELS, 1, 1)
    valid = values[0:1] >= 0
    normalised = torch.where(valid, (values - mean) / std, torch.zeros((), dtype=torch.float32))
    if tuple(normalised.shape[1:]) == (height, width):
        return normalised.contiguous()
    resized = F.interpolate(normalised[None], size=(height, width), mode="bilinear", align_corners=False)
    return resized[0].contiguous()


def nearest_indices(source: int, target: int) -> np.ndarray:
    """(target,) int64 source index of each target pixel: floor((i + 0.5) * source / target)."""
    return ((2 * np.arange(target, dtype=np.int64) + 1) * source) // (2 * target)


def footprint_offsets(source: int, target: int) -> np.ndarray:
    """Offsets from the nearest source index (nearest_indices) that may lie in a target pixel's footprint.

    A target pixel i covers source pixels [i * source / target, (i + 1) * source / target). The offsets come
    nearest first: 0, +1, -1, +2, -2, ... (those outside a footprint are masked by the caller). Growing
    (source <= target) gives [0]: a footprint is then at most one pixel.
    """
    if source <= target:
        return np.zeros(1, dtype=np.int64)
    extent = -(-source // target)  # ceil: the widest footprint, in source pixels
    offsets = np.arange(-extent, extent + 1, dtype=np.int64)
    return offsets[np.argsort(np.abs(offsets) + (offsets < 0) * 0.5, kind="stable")]


def _source_indices(source: int, target: int) -> tuple[np.ndarray, np.ndarray]:
    """(candidates (n, target) source indices, inside (n, target) bool): the footprint of every target pixel,
    candidates ordered nearest the centre first (row 0 is the nearest pixel itself)."""
    nearest = nearest_indices(source, target)
    candidates = nearest[None, :] + footprint_offsets(source, target)[:, None]
    start = (np.arange(target, dtype=np.int64) * source) // target
    stop = -(-(np.arange(1, target + 1, dtype=np.int64) * source) // target)
    inside = (candidates >= start[None]) & (candidates < stop[None]) & (candidates >= 0) & (candidates < source)
    inside[0] = True
    return np.clip(candidates, 0, source - 1), inside


def footprint_sources(
    source_size: Sequence[int], size: Sequence[int], valid: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols), both (h, w) int64: the source pixel each pixel of an image of `size` reads.

    Nearest sampling at pixel centres; with valid (H, W) bool, a shrunk pixel reads the valid pixel of its
    footprint nearest its centre instead, the nearest pixel only where none is valid (resize_labels).
    """
    height, width = _size(size, "size")
    source_h, source_w = _size(source_size, "source size")
    if valid is None:
        rows = nearest_indices(source_h, height)
        cols = nearest_indices(source_w, width)
        return (np.broadcast_to(rows[:, None], (height, width)).copy(),
                np.broadcast_to(cols[None, :], (height, width)).copy())
    valid = np.asarray(valid, dtype=bool)
    if valid.shape != (source_h, source_w):
        raise ValueError(f"valid must be ({source_h}, {source_w}) like the labels' last two axes, got {valid.shape}")
    row_candidates, row_inside = _source_indices(source_h, height)  # (nr, h)
    col_candidates, col_inside = _source_indices(source_w, width)  # (nc, w)
    # Every (row offset, column offset) pair, ordered by the larger of the two ranks, then row rank, then column
    # rank: the 3 x 3 ring around the nearest pixel before the 5 x 5 ring, and so on.
    nr, nc = row_candidates.shape[0], col_candidates.shape[0]
    pairs = sorted(((a, b) for a in range(nr) for b in range(nc)), key=lambda p: (max(p), p[0], p[1]))
    return _first_valid_source(row_candidates, row_inside, col_candidates, col_inside, valid,
                               np.asarray(pairs, dtype=np.int64).reshape(-1, 2))


@njit(cache=True)
def _first_valid_source(row_candidates, row_inside, col_candidates, col_inside, valid, pairs):
    """Per target pixel, the first pair (in `pairs` order) whose source pixel lies in its footprint and is valid;
    the nearest pixel (pair 0, 0) where none is."""
    height, width = row_candidates.shape[1], col_candidates.shape[1]
    rows = np.empty((height, width), dtype=np.int64)
    cols = np.empty((height, width), dtype=np.int64)
    for i in range(height):
        for j in range(width):
            rows[i, j] = row_candidates[0, i]
            cols[i, j] = col_candidates[0, j]
            for p in range(pairs.shape[0]):
                a, b = pairs[p, 0], pairs[p, 1]
                if row_inside[a, i] and col_inside[b, j]:
                    r, c = row_candidates[a, i], col_candidates[b, j]
                    if valid[r, c]:
                        rows[i, j] = r
                        cols[i, j] = c
                        break
    return rows, cols


def _resize_nearest(
    labels: np.ndarray, size: Sequence[int], what: str, valid: np.ndarray | None = None
) -> np.ndarray:
    height, width = _size(size, what)
    labels = np.asarray(labels)
    if labels.ndim < 2:
        raise ValueError(f"labels must be (..., H, W), got shape {labels.shape}")
    if not (np.issubdtype(labels.dtype, np.integer) or labels.dtype == np.bool_):
        raise ValueError(f"labels must have an integer dtype, got {labels.dtype}")
    if labels.shape[-2:] == (height, width):
        return labels.copy()
    rows, cols = footprint_sources(labels.shape[-2:], (height, width), valid)
    return np.ascontiguousarray(labels[..., rows, cols])


def resize_labels(labels: np.ndarray, input_size: Sequence[int], valid: np.ndarray | None = None) -> np.ndarray:
    """(..., H, W) native labels of any integer dtype -> (..., h, w) at the network input size.

    Nearest sampling at pixel centres. valid (H, W) bool, optional: when shrinking, each output pixel takes the
    label of the valid pixel of its footprint nearest its centre, the nearest pixel only where none is valid. A
    sparse range image shrunk by 2 this way keeps a label wherever any of the 4 pixels has one (nearest sampling
    reads 1 of the 4 and aliases with the scan pattern). Pass the same mask for the semantic and the instance
    labels (e.g. panoptic.semantic > 0), so both read the same pixel.
    """
    return _resize_nearest(labels, input_size, "input_size", valid)


def resize_panoptic(panoptic: PanopticImage, input_size: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """(semantic, instance) of a native panoptic image at the network input size, for build_target.

    Both read the same source pixel: the labelled pixel (semantic > 0) of each footprint nearest its centre
    (resize_labels with valid), so a thing pixel keeps its class and its instance together.
    """
    labelled = np.asarray(panoptic.semantic) > 0
    return (
        resize_labels(panoptic.semantic, input_size, valid=labelled),
        resize_labels(panoptic.instance, input_size, valid=labelled),
    )


def labels_to_native(labels: np.ndarray, native_size: Sequence[int]) -> np.ndarray:
    """(..., h, w) labels at the network input size -> (..., H, W) at the native size (nearest)."""
    return _resize_nearest(labels, native_size, "native_size")


def panoptic_to_native(
    semantic: np.ndarray,
    instance: np.ndarray,
    instance_class: np.ndarray,
    instance_score: np.ndarray,
    occupied: np.ndarray,
) -> PanopticImage:
    """Panoptic labels at the network input size -> a PanopticImage at the native size of `occupied`.

    semantic / instance (h, w), instance_class / instance_score (N,) for ids 1..N; occupied (H, W) bool, the native
    pixels that hold a point. Nearest growing (labels_to_native); pixels without a point become void, because the
    network labels every pixel but only those with a point mean anything (KNN back-projection never reads the
    others); instances left without a pixel are dropped and the rest renumbered 1..K in id order.
    """
    occupied = np.asarray(occupied, dtype=bool)
    if occupied.ndim != 2:
        raise ValueError(f"occupied must be (H, W), got shape {occupied.shape}")
    native_semantic = labels_to_native(semantic, occupied.shape)
    native_instance = labels_to_native(instance, occupied.shape)
    native_semantic[~occupied] = 0
    native_instance[~occupied] = 0
    return compact_instances(native_semantic, native_instance, np.asarray(instance_class), np.asarray(instance_score))
