"""RoIAlign (Mask R-CNN) in plain torch, and its multi-level form with the FPN level mapping of HTC / mmdet.

Semantics (torchvision / detectron2 `ROIAlign`):
- A RoI [x1, y1, x2, y2] in input pixels is scaled by spatial_scale. With aligned=True the scaled corners are
  shifted by -0.5 (pixel centres sit at integer feature coordinates, the half-pixel fix); with aligned=False they
  are not, and the RoI is made at least 1 x 1.
- The RoI is split into output_size bins; each bin averages sampling_ratio x sampling_ratio regularly spaced
  bilinear samples, or ceil(roi_h / out_h) x ceil(roi_w / out_w) of them when sampling_ratio is 0 (adaptive).
- A sample further than one pixel outside the feature map contributes 0 (it still counts in the average); one
  within that margin is clamped onto the border. An empty RoI gives zeros.

`roi_align` uses torchvision's compiled kernel where torchvision imports; otherwise, for CPU features that need
no gradient (inference), a numba kernel over channels-last copies of the maps (`roi_align_cpu`), which pools the
RoIs of every FPN level in one call (MultiLevelRoIAlign); `roi_align_torch` (differentiable, any device)
otherwise. They give the same values up to float rounding, so outputs are reproducible on one machine but not
bit-identical across the backends.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from numba import njit
from torch import nn

from lptpipe.model.box_ops import box_dtype

try:  # pragma: no cover - depends on the environment
    from torchvision.ops import roi_align as _torchvision_roi_align
except (ImportError, RuntimeError, OSError):  # optional; a torchvision built for another torch fails with RuntimeError
    _torchvision_roi_align = None

# Bounds the sampled temporary (channels x RoIs x samples) of the plain-torch path to about 16 MB.
_MAX_CHUNK_ELEMENTS = 1 << 22
# mmdet's level mapping adds this inside the log so that sqrt(wh) exactly at a level boundary maps upwards.
_LEVEL_EPS = 1e-6


def has_torchvision_roi_align() -> bool:
    """True when the compiled torchvision kernel is used by `roi_align`."""
    return _torchvision_roi_align is not None


def _pair(size: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(size, int):
        return size, size
    height, width = size
    return int(height), int(width)


def _check(features: torch.Tensor, rois: torch.Tensor) -> None:
    if features.ndim != 4:
        raise ValueError(f"roi_align: features must be (B, C, H, W), got {tuple(features.shape)}")
    if rois.ndim != 2 or rois.shape[1] != 5:
        raise ValueError(f"roi_align: rois must be (R, 5) [image, x1, y1, x2, y2], got {tuple(rois.shape)}")


def _normalised(coords: torch.Tensor, size: int) -> torch.Tensor:
    """Feature coordinates (pixel centres at integers) as grid_sample's [-1, 1] with align_corners=True."""
    if size == 1:
        return torch.zeros_like(coords)
    return coords * (2.0 / (size - 1)) - 1.0


def _align_one_grid(
    image: torch.Tensor,
    y1: torch.Tensor,
    x1: torch.Tensor,
    bin_h: torch.Tensor,
    bin_w: torch.Tensor,
    grid: tuple[int, int],
    output_size: tuple[int, int],
) -> torch.Tensor:
    """RoIAlign of r RoIs with a fixed sampling grid on one (1, C, H, W) image: (r, C, out_h, out_w).

    Every sample point of every RoI goes into one grid_sample call (bilinear, border padding, which is
    RoIAlign's clamping onto the border for samples within one pixel outside the map); samples further
    out are zeroed by a mask, as RoIAlign gives them 0. grid_sample's fused kernels, forward and
    backward, are several times faster than gathering the four taps by hand.
    """
    _, channels, height, width = image.shape
    out_h, out_w = output_size
    grid_h, grid_w = grid
    r = y1.shape[0]
    dtype = y1.dtype
    ph = torch.arange(out_h, device=y1.device, dtype=dtype)[None, :, None]
    pw = torch.arange(out_w, device=y1.device, dtype=dtype)[None, :, None]
    iy = torch.arange(grid_h, device=y1.device, dtype=dtype)[None, None, :]
    ix = torch.arange(grid_w, device=y1.device, dtype=dtype)[None, None, :]
    bh = bin_h[:, None, None]
    bw = bin_w[:, None, None]
    ys = (y1[:, None, None] + ph * bh + (iy + 0.5) * bh / grid_h).reshape(r, out_h * grid_h)
    xs = (x1[:, None, None] + pw * bw + (ix + 0.5) * bw / grid_w).reshape(r, out_w * grid_w)
    inside = ((ys >= -1.0) & (ys <= height))[:, :, None] & ((xs >= -1.0) & (xs <= width))[:, None, :]
    sample_grid = torch.stack(
        torch.broadcast_tensors(_normalised(xs, width)[:, None, :], _normalised(ys, height)[:, :, None]), dim=-1
    )  # (r, out_h * grid_h, out_w * grid_w, 2) as (x, y)
    sample_grid = sample_grid.reshape(1, r * out_h * grid_h, out_w * grid_w, 2).to(image.dtype)
    values = nn.functional.grid_sample(image, sample_grid, mode="bilinear", padding_mode="border", align_corners=True)
    values = values.view(channels, r, out_h * grid_h, out_w * grid_w) * inside.to(image.dtype)
    pooled = values.view(channels, r, out_h, grid_h, out_w, grid_w).mean(dim=(3, 5))
    return pooled.permute(1, 0, 2, 3)


def roi_align_torch(
    features: torch.Tensor,
    rois: torch.Tensor,
    output_size: int | Sequence[int],
    spatial_scale: float = 1.0,
    sampling_ratio: int = 0,
    aligned: bool = True,
) -> torch.Tensor:
    """Plain-torch RoIAlign (see the module docstring). features (B, C, H, W), rois (R, 5) -> (R, C, oh, ow).

    Differentiable with respect to features. Adaptive sampling groups the RoIs by their sampling grid, and each
    group is processed in chunks, so memory stays bounded for any RoI count.
    """
    _check(features, rois)
    out_h, out_w = _pair(output_size)
    channels = features.shape[1]
    num_rois = rois.shape[0]
    given = features.dtype
    # Sampled at the box as given, as torchvision's kernel does under autocast (box_dtype: bf16 would move it).
    coord_dtype = box_dtype(given)
    features = features.to(coord_dtype)
    output = features.new_zeros((num_rois, channels, out_h, out_w))
    if num_rois == 0:
        return output.to(given)
    coords = rois[:, 1:].to(coord_dtype) * spatial_scale - (0.5 if aligned else 0.0)
    image_index = rois[:, 0].long()
    x1, y1, x2, y2 = coords.unbind(dim=1)
    roi_w = x2 - x1
    roi_h = y2 - y1
    if not aligned:
        roi_w = roi_w.clamp(min=1.0)
        roi_h = roi_h.clamp(min=1.0)
    bin_h = roi_h / out_h
    bin_w = roi_w / out_w
    if sampling_ratio > 0:
        grid_h = torch.full_like(image_index, sampling_ratio)
        grid_w = torch.full_like(image_index, sampling_ratio)
    else:
        grid_h = torch.ceil(bin_h).long()
        grid_w = torch.ceil(bin_w).long()
    # An empty RoI has no samples: it keeps its zeros.
    has_samples = (grid_h > 0) & (grid_w > 0)
    grid_key = torch.where(has_samples, grid_h * (int(grid_w.max()) + 1) + grid_w, -1)
    for image in torch.unique(image_index[has_samples]).tolist():
        one_image = features[image : image + 1]
        in_image = has_samples & (image_index == image)
        for key in torch.unique(grid_key[in_image]).tolist():
            members = torch.nonzero(in_image & (grid_key == key)).flatten()
            grid = (int(grid_h[members[0]]), int(grid_w[members[0]]))
            per_chunk = max(1, _MAX_CHUNK_ELEMENTS // (channels * out_h * grid[0] * out_w * grid[1]))
            for start in range(0, members.shape[0], per_chunk):
                chunk = members[start : start + per_chunk]
                output[chunk] = _align_one_grid(
                    one_image, y1[chunk], x1[chunk], bin_h[chunk], bin_w[chunk], grid, (out_h, out_w)
                )
    return output.to(given)


@njit(cache=True)
def _roi_align_kernel(maps, map_offsets, map_shapes, roi_map, rois, scales, out_h, out_w, sampling_ratio, aligned):
    """RoIAlign of rois (R, 5) [image, x1, y1, x2, y2], RoI r pooled from map roi_map[r]: the maps lie flattened
    channels-last (B, H, W, C) in `maps` from map_offsets[m], map_shapes[m] = (B, H, W, C), scales[m] their
    spatial scale. torchvision's CPU loop (the module docstring's semantics) with the channel loop innermost."""
    num_rois = rois.shape[0]
    channels = map_shapes[0, 3]
    out = np.zeros((num_rois, out_h, out_w, channels), dtype=maps.dtype)
    offset = 0.5 if aligned else 0.0
    for r in range(num_rois):
        m = roi_map[r]
        height, width = map_shapes[m, 1], map_shapes[m, 2]
        base = map_offsets[m] + int(rois[r, 0]) * height * width * channels
        scale = scales[m]
        x1 = rois[r, 1] * scale - offset
        y1 = rois[r, 2] * scale - offset
        roi_w = rois[r, 3] * scale - offset - x1
        roi_h = rois[r, 4] * scale - offset - y1
        if not aligned:
            roi_w = max(roi_w, 1.0)
            roi_h = max(roi_h, 1.0)
        bin_h = roi_h / out_h
        bin_w = roi_w / out_w
        grid_h = sampling_ratio if sampling_ratio > 0 else math.ceil(bin_h)
        grid_w = sampling_ratio if sampling_ratio > 0 else math.ceil(bin_w)
        if grid_h <= 0 or grid_w <= 0:
            continue  # an empty RoI keeps its zeros
        count = grid_h * grid_w
        for ph in range(out_h):
            for pw in range(out_w):
                cell = out[r, ph, pw]
                for iy in range(grid_h):
                    y = y1 + ph * bin_h + (iy + 0.5) * bin_h / grid_h
                    for ix in range(grid_w):
                        x = x1 + pw * bin_w + (ix + 0.5) * bin_w / grid_w
                        if y < -1.0 or y > height or x < -1.0 or x > width:
                            continue
                        yy = min(max(y, 0.0), height - 1.0)
                        xx = min(max(x, 0.0), width - 1.0)
                        y_low = int(yy)
                        x_low = int(xx)
                        y_high = min(y_low + 1, height - 1)
                        x_high = min(x_low + 1, width - 1)
                        ly = yy - y_low
                        lx = xx - x_low
                        w1 = (1.0 - ly) * (1.0 - lx)
                        w2 = (1.0 - ly) * lx
                        w3 = ly * (1.0 - lx)
                        w4 = ly * lx
                        p1 = base + (y_low * width + x_low) * channels
                        p2 = base + (y_low * width + x_high) * channels
                        p3 = base + (y_high * width + x_low) * channels
                        p4 = base + (y_high * width + x_high) * channels
                        for c in range(channels):
                            cell[c] += w1 * maps[p1 + c] + w2 * maps[p2 + c] + w3 * maps[p3 + c] + w4 * maps[p4 + c]
                for c in range(channels):
                    cell[c] /= count
    return out


def roi_align_cpu(
    maps: Sequence[torch.Tensor],
    rois: torch.Tensor,
    roi_map: torch.Tensor,
    output_size: int | Sequence[int],
    spatial_scales: Sequence[float],
    sampling_ratio: int = 0,
    aligned: bool = True,
) -> torch.Tensor:
    """RoIAlign on the CPU without autograd: RoI r of rois (R, 5) is pooled from maps[roi_map[r]] (each
    (B, C, H_m, W_m), one channel count) at spatial_scales[roi_map[r]]; (R, C, oh, ow) in the maps' dtype."""
    out_h, out_w = _pair(output_size)
    dtype = box_dtype(maps[0].dtype)
    channels = maps[0].shape[1]
    if rois.shape[0] == 0:
        return maps[0].new_zeros((0, channels, out_h, out_w))
    flat = [m.detach().to(dtype).permute(0, 2, 3, 1).reshape(-1) for m in maps]
    sizes = np.array([f.numel() for f in flat], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    shapes = np.array([[m.shape[0], m.shape[2], m.shape[3], m.shape[1]] for m in maps], dtype=np.int64)
    pooled = _roi_align_kernel(
        torch.cat(flat).numpy(), offsets, shapes, roi_map.to(torch.int64).numpy(),
        rois.detach().to(dtype).numpy(), np.asarray(spatial_scales, dtype=np.float64).astype(dtype_numpy(dtype)),
        out_h, out_w, int(sampling_ratio), bool(aligned),
    )
    return torch.from_numpy(pooled).permute(0, 3, 1, 2).to(maps[0].dtype)


def dtype_numpy(dtype: torch.dtype) -> type:
    return np.float64 if dtype == torch.float64 else np.float32


def _use_cpu_kernel(features: torch.Tensor) -> bool:
    """The numba kernel serves CPU inference: no gradient to carry, a float type it computes in."""
    return (
        _torchvision_roi_align is None
        and features.device.type == "cpu"
        and not (torch.is_grad_enabled() and features.requires_grad)
        and features.dtype in (torch.float32, torch.float64, torch.bfloat16, torch.float16)
    )


def roi_align(
    features: torch.Tensor,
    rois: torch.Tensor,
    output_size: int | Sequence[int],
    spatial_scale: float = 1.0,
    sampling_ratio: int = 0,
    aligned: bool = True,
) -> torch.Tensor:
    """RoIAlign: torchvision's kernel where torchvision imports, else `roi_align_cpu` for CPU inference and
    `roi_align_torch` for the rest (same arguments)."""
    if _torchvision_roi_align is None:
        if _use_cpu_kernel(features):
            _check(features, rois)
            roi_map = torch.zeros(rois.shape[0], dtype=torch.int64)
            return roi_align_cpu([features], rois, roi_map, output_size, [spatial_scale], sampling_ratio, aligned)
        return roi_align_torch(features, rois, output_size, spatial_scale, sampling_ratio, aligned)
    _check(features, rois)
    compute = box_dtype(features.dtype)
    return _torchvision_roi_align(
        features.to(compute), rois.to(compute), _pair(output_size), float(spatial_scale), int(sampling_ratio), aligned
    ).to(features.dtype)


def map_rois_to_levels(rois: torch.Tensor, num_levels: int, finest_scale: float = 56.0) -> torch.Tensor:
    """FPN level of each RoI: floor(log2(sqrt(w * h) / finest_scale + 1e-6)), clamped to 0..num_levels-1.

    Level 0 is the finest map given. rois are (R, 5) [image, x1, y1, x2, y2] in input pixels.
    """
    widths = rois[:, 3] - rois[:, 1]
    heights = rois[:, 4] - rois[:, 2]
    scale = torch.sqrt((widths * heights).clamp(min=0))
    levels = torch.floor(torch.log2(scale / finest_scale + _LEVEL_EPS))
    return levels.clamp(min=0, max=num_levels - 1).long()


class MultiLevelRoIAlign(nn.Module):
    """RoIAlign over feature levels: each RoI is pooled from the one level `map_rois_to_levels` picks.

    Args:
        output_size: pooled size (7 for box heads, 14 for mask heads).
        strides: input-pixel stride of each level given to forward, finest first (4, 8, 16, 32).
        sampling_ratio: samples per bin and axis; 0 = adaptive (HTC), 2 in EfficientLPS's Mask R-CNN.
        finest_scale: the RoI size sqrt(wh) that starts level 1 (56 in mmdet; smaller suits small objects).
        aligned: half-pixel offset (True in mmdet v2 and here).
    """

    def __init__(
        self,
        output_size: int | Sequence[int],
        strides: Sequence[int] = (4, 8, 16, 32),
        sampling_ratio: int = 0,
        finest_scale: float = 56.0,
        aligned: bool = True,
    ) -> None:
        super().__init__()
        if len(strides) == 0:
            raise ValueError("MultiLevelRoIAlign needs at least one stride")
        if finest_scale <= 0 or sampling_ratio < 0:
            raise ValueError(f"MultiLevelRoIAlign: bad finest_scale {finest_scale} or sampling_ratio {sampling_ratio}")
        self.output_size = _pair(output_size)
        self.strides = tuple(int(s) for s in strides)
        self.sampling_ratio = int(sampling_ratio)
        self.finest_scale = float(finest_scale)
        self.aligned = bool(aligned)

    def forward(self, features: Sequence[torch.Tensor], rois: torch.Tensor) -> torch.Tensor:
        """features: one (B, C, H_l, W_l) map per stride; rois (R, 5) in input pixels -> (R, C, oh, ow)."""
        if len(features) != len(self.strides):
            raise ValueError(f"MultiLevelRoIAlign: {len(features)} feature levels for {len(self.strides)} strides")
        _check(features[0], rois)
        levels = map_rois_to_levels(rois, len(self.strides), self.finest_scale)
        if _use_cpu_kernel(features[0]):  # every level in one call
            scales = [1.0 / stride for stride in self.strides]
            return roi_align_cpu(features, rois, levels, self.output_size, scales, self.sampling_ratio, self.aligned)
        output = features[0].new_zeros((rois.shape[0], features[0].shape[1], *self.output_size))
        for level, (feature, stride) in enumerate(zip(features, self.strides, strict=True)):
            members = torch.nonzero(levels == level).flatten()
            if members.numel() == 0:
                continue
            output[members] = roi_align(
                feature, rois[members], self.output_size, 1.0 / stride, self.sampling_ratio, self.aligned
            )
        return output

    def extra_repr(self) -> str:
        return (
            f"output_size={self.output_size}, strides={self.strides}, sampling_ratio={self.sampling_ratio}, "
            f"finest_scale={self.finest_scale}, aligned={self.aligned}"
        )


def as_feature_list(
    features: Sequence[torch.Tensor] | Mapping[str, torch.Tensor], num_levels: int
) -> list[torch.Tensor]:
    """FPN levels as a list, finest first. A mapping is taken in its insertion order (e.g. P4, P8, P16, P32).

    Raises ValueError unless there are num_levels 4-D maps of one batch size and channel count whose sizes
    do not grow from one level to the next.
    """
    levels = list(features.values()) if isinstance(features, Mapping) else list(features)
    if len(levels) != num_levels:
        raise ValueError(f"expected {num_levels} feature levels (finest first), got {len(levels)}")
    for level, feature in enumerate(levels):
        if feature.ndim != 4 or feature.shape[:2] != levels[0].shape[:2]:
            raise ValueError(
                f"feature level {level} has shape {tuple(feature.shape)}; every level must be (B, C, H, W) "
                f"with the (B, C) = {tuple(levels[0].shape[:2])} of level 0"
            )
        if level > 0 and any(a > b for a, b in zip(feature.shape[2:], levels[level - 1].shape[2:], strict=True)):
            raise ValueError(f"feature levels must go finest to coarsest; level {level} is larger than {level - 1}")
    return levels
