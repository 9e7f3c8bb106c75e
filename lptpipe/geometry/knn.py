"""RangeNet++ KNN back-projection of a label image to every 3D point, voting over panoptic ids.

For each point, the window x window pixels around its pixel are its candidate neighbours:
- a neighbour's range is the range image's value; an empty pixel (range < 0) and a pixel outside the image
  count as +inf (no wrap-around at the left and right edges);
- the centre entry is replaced by the point's own range, so a point hidden behind a closer one in the same
  pixel is compared at its true depth (its centre distance is always 0); the centre votes with its
  pixel's label (that of the closest point, for a hidden point);
- distance d = |r_neighbour - r_point| * (1 - G), G the window's Gaussian (sigma) normalised to sum 1,
  computed in float32 as RangeNet++ does;
- the k smallest d are taken; on equal d the neighbour earlier in row-major window order (top-left first)
  comes first, which is the order of a stable sort of the unfolded window;
- a neighbour with d > cutoff (compared in float32) votes for nothing (RangeNet's "invalid" bin);
- each remaining neighbour casts one unweighted vote for its label; the most voted label wins, a tie goes
  to the lowest label. Label 0 (void) can win: only the invalid votes are excluded (EfficientLPS
  behaviour, unlike RangeNet++'s argmax over classes 1..N-1). The centre (d = 0) makes at least one vote
  valid.
A point without a pixel (row or col -1: an invalid point of the projection) gets label 0 (void).

O(P * window^2) time, O(P) memory beyond a few image-sized buffers; numba, serial. Exact shortcuts
keep it fast, and the result is that of the sort-based procedure (tests/geometry/reference_geometry.py):
- a point whose window holds, among its non-empty pixels and its own pixel, a single label gets that
  label at once (only those pixels can vote): most points inside a segment; and so does a point whose
  valid neighbours all carry its pixel's label (a segment's edge against a depth jump);
- invalid entries are never inserted into the k smallest, since every entry after an invalid one in the
  sorted order is invalid too.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from lptpipe.errors import ConfigError

VOID_LABEL = 0


def inverse_gaussian_weights(window: int, sigma: float) -> np.ndarray:
    """(window * window,) float32 weights 1 - G in row-major window order, G a Gaussian normalised to sum 1."""
    check_knn_params(window, 1, 0.0, sigma)
    offsets = np.arange(window, dtype=np.float64) - (window - 1) / 2.0
    squared = offsets[:, None] ** 2 + offsets[None, :] ** 2
    gaussian = np.exp(-squared / (2.0 * sigma * sigma))
    gaussian = gaussian / gaussian.sum()
    return (1.0 - gaussian).reshape(-1).astype(np.float32)


def check_knn_params(window: int, k: int, cutoff: float, sigma: float) -> None:
    """ConfigError naming the [backproject] parameter that is out of range."""
    if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 1 or window % 2 == 0:
        raise ConfigError(f"backproject.window must be a positive odd integer, got {window!r}")
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 1 <= k <= window * window:
        raise ConfigError(f"backproject.k must be an integer in 1..window^2 = {window * window}, got {k!r}")
    if isinstance(cutoff, bool) or not isinstance(cutoff, int | float) or not np.isfinite(cutoff) or cutoff < 0:
        raise ConfigError(f"backproject.cutoff must be a finite distance >= 0 in metres, got {cutoff!r}")
    if isinstance(sigma, bool) or not isinstance(sigma, int | float) or not np.isfinite(sigma) or sigma <= 0:
        raise ConfigError(f"backproject.sigma must be a positive number, got {sigma!r}")


@njit(cache=True)
def _uniform_windows(range_img, label_img, half):
    """(H, W) bool: True where the centre pixel and every non-empty pixel of its window share one label.

    Only those pixels can give valid votes, so a point there gets that label whatever its range: an
    exact shortcut for the inside of segments. Separable min/max filters, O(H * W * window).
    """
    height, width = range_img.shape
    lo_src = np.empty((height, width), np.int32)
    hi_src = np.empty((height, width), np.int32)
    for r in range(height):
        for c in range(width):
            filled = range_img[r, c] >= 0
            lo_src[r, c] = label_img[r, c] if filled else np.iinfo(np.int32).max
            hi_src[r, c] = label_img[r, c] if filled else -1
    lo_row = lo_src.copy()
    hi_row = hi_src.copy()
    for r in range(height):
        for shift in range(1, half + 1):
            for c in range(width - shift):
                lo_row[r, c] = min(lo_row[r, c], lo_src[r, c + shift])
                hi_row[r, c] = max(hi_row[r, c], hi_src[r, c + shift])
            for c in range(shift, width):
                lo_row[r, c] = min(lo_row[r, c], lo_src[r, c - shift])
                hi_row[r, c] = max(hi_row[r, c], hi_src[r, c - shift])
    lo = lo_row.copy()
    hi = hi_row.copy()
    for shift in range(1, half + 1):
        for r in range(height):
            if r + shift < height:
                for c in range(width):
                    lo[r, c] = min(lo[r, c], lo_row[r + shift, c])
                    hi[r, c] = max(hi[r, c], hi_row[r + shift, c])
            if r - shift >= 0:
                for c in range(width):
                    lo[r, c] = min(lo[r, c], lo_row[r - shift, c])
                    hi[r, c] = max(hi[r, c], hi_row[r - shift, c])
    uniform = np.empty((height, width), np.bool_)
    for r in range(height):
        for c in range(width):
            centre = label_img[r, c]
            uniform[r, c] = min(lo[r, c], centre) == max(hi[r, c], centre)
    return uniform


@njit(cache=True)
def _knn_vote_kernel(range_img, label_img, rows, cols, ranges, weights, window, k, cutoff):
    height, width = range_img.shape
    half = (window - 1) // 2
    uniform = _uniform_windows(range_img, label_img, half)
    # Padding with empty pixels (range -1) makes every window lie inside the arrays.
    padded_range = np.full((height + 2 * half, width + 2 * half), np.float32(-1.0))
    padded_label = np.zeros((height + 2 * half, width + 2 * half), np.int32)
    padded_range[half : half + height, half : half + width] = range_img
    padded_label[half : half + height, half : half + width] = label_img
    centre = (window * window - 1) // 2
    inf = np.float32(np.inf)
    num_points = rows.shape[0]
    out = np.zeros(num_points, np.int32)
    valid_d = np.empty(window * window, np.float32)  # the valid entries of one window, in window order
    valid_label = np.empty(window * window, np.int32)
    best_d = np.empty(k, np.float32)  # the k smallest valid d, ascending
    best_label = np.empty(k, np.int32)
    for p in range(num_points):
        row = rows[p]
        col = cols[p]
        if row < 0 or col < 0:
            continue  # no pixel: void
        own_label = label_img[row, col]
        if uniform[row, col]:
            out[p] = own_label
            continue
        r_point = ranges[p]
        num_valid = 0
        all_own = True
        w = 0
        for i in range(window):
            for j in range(window):
                r_neighbour = padded_range[row + i, col + j]
                d = abs(r_neighbour - r_point) * weights[w]
                if w == centre:
                    d = np.float32(0.0)  # the point's own range replaces its pixel's
                elif not (r_neighbour >= 0 and d <= cutoff):
                    # Empty or outside (range +inf) or beyond the cutoff: an invalid vote. Every entry
                    # ranked after an invalid one among the k smallest is invalid too, so the valid votes
                    # are the k smallest of the valid entries alone.
                    w += 1
                    continue
                w += 1
                label = padded_label[row + i, col + j]
                valid_d[num_valid] = d
                valid_label[num_valid] = label
                num_valid += 1
                all_own &= label == own_label
        if all_own:
            out[p] = own_label  # every valid vote (the centre's among them) is for the pixel's label
            continue
        if num_valid <= k:
            count = num_valid
            best_label[:count] = valid_label[:count]
        else:
            count = k
            best_d[:] = inf
            for a in range(num_valid):
                d = valid_d[a]
                if not d < best_d[k - 1]:
                    continue
                # Insertion by compare-and-swap down the sorted list: the new entry goes before the first
                # strictly larger one (equal d keep window order, as a stable sort would), and from there
                # on every held entry moves down one place.
                label = valid_label[a]
                moving = False
                for b in range(k):
                    held_d = best_d[b]
                    held_label = best_label[b]
                    moving = moving or d < held_d
                    best_d[b] = d if moving else held_d
                    best_label[b] = label if moving else held_label
                    d = held_d if moving else d
                    label = held_label if moving else label
        winner = VOID_LABEL
        winner_votes = 0
        for a in range(count):
            label = best_label[a]
            votes = 0
            for b in range(count):
                votes += best_label[b] == label
            if votes > winner_votes or (votes == winner_votes and label < winner):
                winner = label
                winner_votes = votes
        out[p] = winner
    return out


def knn_vote(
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
    """(P,) int32 label of every point by KNN voting over the label image (rules in the module docstring).

    range_img (H, W) float32 with -1 (any negative value) where empty; label_img (H, W) int32 ids
    0..num_labels-1 (0 = void; num_labels defaults to max + 1 and only validates here); rows, cols (P,)
    int32, -1 for a point without a pixel; ranges (P,) float32, finite for every point with a pixel.
    """
    check_knn_params(window, k, cutoff, sigma)
    range_img = np.ascontiguousarray(range_img, dtype=np.float32)
    label_img = np.asarray(label_img)
    if range_img.ndim != 2 or label_img.shape != range_img.shape:
        raise ValueError(
            f"range and label images must be (H, W) of one shape, got {range_img.shape} and {label_img.shape}"
        )
    if np.isnan(range_img).any():
        raise ValueError("range image holds NaN; empty pixels must be -1")
    if not np.issubdtype(label_img.dtype, np.integer):
        raise ValueError(f"label image must hold integer ids, got dtype {label_img.dtype}")
    if label_img.size and label_img.min() < 0:
        raise ValueError(f"label ids must be >= 0, found {label_img.min()}")
    if num_labels is not None and label_img.size and label_img.max() >= num_labels:
        raise ValueError(f"label id {label_img.max()} is not below num_labels = {num_labels}")
    if label_img.size and label_img.max() > np.iinfo(np.int32).max:
        raise ValueError(f"label id {label_img.max()} does not fit int32")
    label_img = np.ascontiguousarray(label_img, dtype=np.int32)
    rows = np.asarray(rows)
    if rows.ndim != 1:
        raise ValueError(f"rows must be one-dimensional (P,), got shape {rows.shape}")
    num_points = rows.shape[0]
    for name, values in (("cols", cols), ("ranges", ranges)):
        if np.shape(values) != (num_points,):
            raise ValueError(f"{name} must have shape (P,) like rows, got {np.shape(values)} (rows {rows.shape})")
    rows = np.ascontiguousarray(rows, dtype=np.int32)
    cols = np.ascontiguousarray(cols, dtype=np.int32)
    ranges = np.ascontiguousarray(ranges, dtype=np.float32)
    has_pixel = (rows >= 0) & (cols >= 0)
    height, width = range_img.shape
    if (rows[has_pixel] >= height).any() or (cols[has_pixel] >= width).any():
        bad = int(np.flatnonzero(has_pixel & ((rows >= height) | (cols >= width)))[0])
        raise ValueError(f"point {bad} has pixel ({rows[bad]}, {cols[bad]}) outside the {height} x {width} image")
    if not np.isfinite(ranges[has_pixel]).all():
        bad = int(np.flatnonzero(has_pixel & ~np.isfinite(ranges))[0])
        raise ValueError(f"point {bad} has a pixel but its range is {ranges[bad]}")
    weights = inverse_gaussian_weights(window, sigma)
    return _knn_vote_kernel(
        range_img, label_img, rows, cols, ranges, weights, int(window), int(k), np.float32(cutoff)
    )
