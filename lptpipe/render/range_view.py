"""The range view of one triplet, for debugging the projection and the network: its 5 input channels (range,
intensity, x, y, z) and its panoptic output, stacked as strips of one image, each under its name.

Each channel is scaled to its own spread in that image (the 1st to 99th percentile of the filled pixels) and
drawn with a viridis-like ramp; empty pixels, where no point fell, are black.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from lptpipe.geometry.projection import CHANNELS
from lptpipe.label_space import LabelSpace
from lptpipe.panoptic_image import PanopticImage
from lptpipe.render.compose import TEXT, font
from lptpipe.render.palette import BACKGROUND, TRACK_PALETTE, class_colours

# Anchors of matplotlib's viridis, enough for a smooth ramp.
_RAMP = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], dtype=np.float64)
LABEL_HEIGHT = 18
MIN_STRIP_HEIGHT = 96  # rows of a strip at least, so that a 32-beam image is not a thin line


def ramp(values: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colours of values in [0, 1]."""
    t = np.clip(np.nan_to_num(values), 0.0, 1.0) * (len(_RAMP) - 1)
    lo = np.minimum(t.astype(np.int64), len(_RAMP) - 2)
    w = (t - lo)[..., None]
    return np.rint(_RAMP[lo] * (1 - w) + _RAMP[lo + 1] * w).astype(np.uint8)


def channel_colours(channel: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 of one channel scaled to the spread of its filled pixels, black where empty."""
    out = np.zeros((*channel.shape, 3), dtype=np.uint8)
    if filled.any():
        lo, hi = np.percentile(channel[filled], [1, 99])
        out[filled] = ramp((channel[filled] - lo) / max(hi - lo, 1e-6))
    return out


def panoptic_colours(panoptic: PanopticImage, filled: np.ndarray, label_space: LabelSpace | None = None
                     ) -> np.ndarray:
    """(H, W, 3) uint8: stuff and void in their class colours (of the label space, None: nuScenes'), each instance
    of the triplet in a palette colour."""
    colours = class_colours(label_space)
    out = colours[np.minimum(panoptic.semantic, len(colours) - 1)].copy()
    instance = panoptic.instance.astype(np.int64)
    things = instance > 0
    out[things] = TRACK_PALETTE[(instance[things] - 1) % len(TRACK_PALETTE)]
    out[~filled] = 0
    return out


def range_view_image(image: np.ndarray, panoptic: PanopticImage, title: str = "",
                     label_space: LabelSpace | None = None) -> np.ndarray:
    """(H', W', 3) uint8: the (5, H, W) range image's channels and the panoptic output (classes of the label space,
    None: nuScenes') as labelled strips."""
    channels, height, width = image.shape
    if channels != len(CHANNELS) or panoptic.semantic.shape != (height, width):
        raise ValueError(f"range image {image.shape} and panoptic output {panoptic.semantic.shape} do not fit")
    filled = image[0] >= 0
    strips = [(name, channel_colours(image[i], filled)) for i, name in enumerate(CHANNELS)]
    strips.append((f"panoptic output ({panoptic.num_instances} instances)",
                   panoptic_colours(panoptic, filled, label_space)))
    scale = max(1, -(-MIN_STRIP_HEIGHT // height))
    strip_height = height * scale + LABEL_HEIGHT
    total = LABEL_HEIGHT + len(strips) * strip_height
    canvas = Image.new("RGB", (-(-width // 16) * 16, -(-total // 16) * 16), BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    draw.text((6, 2), title, fill=TEXT, font=font())
    for k, (name, colours) in enumerate(strips):
        y = LABEL_HEIGHT + k * strip_height
        draw.text((6, y + 2), name, fill=TEXT, font=font())
        canvas.paste(Image.fromarray(np.repeat(colours, scale, axis=0), "RGB"), (0, y + LABEL_HEIGHT))
    return np.asarray(canvas)
