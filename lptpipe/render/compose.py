"""A rendered frame: the panels side by side under a title, each with its caption, track ids, the ego and a
metre scale bar, and legends of the colours below. Text with Pillow's default font.

Frames are padded to a multiple of 16 pixels each way, so that a video encoder takes them as they are.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from lptpipe.render.bev import BevGrid
from lptpipe.render.palette import BACKGROUND

TEXT = (235, 235, 235)
FONT_SIZE = 13
TITLE_HEIGHT = 28
CAPTION_HEIGHT = 20
LEGEND_ROW_HEIGHT = 20
GAP = 4  # between panels
SCALE_STEPS_M = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)


@dataclass(frozen=True)
class Tag:
    """A text beside a point of a panel: a track id at its centroid."""

    text: str
    row: float
    col: float
    colour: tuple[int, int, int]


@dataclass(frozen=True)
class Panel:
    image: np.ndarray  # (S, S, 3) uint8
    caption: str
    tags: Sequence[Tag] = field(default_factory=tuple)


@lru_cache(maxsize=4)
def font(size: int = FONT_SIZE) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size)
    except (ImportError, OSError, TypeError):  # a Pillow without FreeType has only the small bitmap font
        return ImageFont.load_default()


def scale_bar_metres(range_m: float) -> int:
    """The longest round length that takes at most a fifth of a panel's width."""
    fitting = [s for s in SCALE_STEPS_M if s <= 0.4 * range_m]
    return fitting[-1] if fitting else SCALE_STEPS_M[0]


Legend = Sequence[tuple[str, tuple[int, int, int] | None]]  # (name, swatch colour or None for a plain text)


def _legend_rows(entries: Legend, width: int) -> list[list[tuple[int, str, tuple[int, int, int] | None]]]:
    """Entries laid out left to right, wrapped at `width`: per row, (x, name, colour)."""
    rows: list[list[tuple[int, str, tuple[int, int, int] | None]]] = [[]]
    x = 8
    f = font()
    for name, colour in entries:
        w = (16 if colour is not None else 0) + int(f.getlength(name)) + 16
        if x + w > width and rows[-1]:
            rows.append([])
            x = 8
        rows[-1].append((x, name, colour))
        x += w
    return rows if rows[0] else []


def _draw_panel_marks(draw: ImageDraw.ImageDraw, x0: int, y0: int, grid: BevGrid) -> None:
    s = grid.size
    # The ego at the centre, a triangle pointing the way it drives (up).
    cx, cy = x0 + s / 2, y0 + s / 2
    draw.polygon([(cx, cy - 7), (cx - 5, cy + 5), (cx + 5, cy + 5)], outline=TEXT)
    metres = scale_bar_metres(grid.range_m)
    length = metres / grid.metres_per_pixel
    bx, by = x0 + 12, y0 + s - 14
    draw.line([(bx, by), (bx + length, by)], fill=TEXT, width=2)
    for x in (bx, bx + length):
        draw.line([(x, by - 4), (x, by + 4)], fill=TEXT, width=1)
    draw.text((bx + length + 6, by - 8), f"{metres} m", fill=TEXT, font=font())


def compose_frame(panels: Sequence[Panel], title: str, grid: BevGrid,
                  legends: Sequence[Legend] = ()) -> np.ndarray:
    """(H, W, 3) uint8 frame of the panels (each grid.size square) side by side, above the legends (each from a
    new row)."""
    s = grid.size
    width = len(panels) * s + (len(panels) - 1) * GAP
    legend = _legend_strip(tuple(tuple(entries) for entries in legends), width) if legends else None
    height = TITLE_HEIGHT + CAPTION_HEIGHT + s + 6 + (legend.height if legend is not None else 0)
    canvas = Image.new("RGB", (-(-width // 16) * 16, -(-height // 16) * 16), BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    f = font()
    draw.text((8, 7), title, fill=TEXT, font=font(FONT_SIZE + 2))
    y0 = TITLE_HEIGHT + CAPTION_HEIGHT
    for i, panel in enumerate(panels):
        x0 = i * (s + GAP)
        image = Image.fromarray(panel.image, "RGB")
        for tag in panel.tags:  # onto the panel first, which clips an id at its edge
            sprite = _tag_sprite(tag.text, tuple(tag.colour))
            image.paste(sprite, (int(tag.col + 3), int(tag.row - 16)), sprite)
        canvas.paste(image, (x0, y0))
        draw.text((x0 + 6, TITLE_HEIGHT + 3), panel.caption, fill=TEXT, font=f)
        _draw_panel_marks(draw, x0, y0, grid)
    if legend is not None:
        canvas.paste(legend, (0, y0 + s + 6))
    return np.asarray(canvas)


@lru_cache(maxsize=4096)
def _tag_sprite(text: str, colour: tuple[int, int, int]) -> Image.Image:
    """A track id outlined in black, drawn once: the same ids come back in every frame, and text with an outline
    is the slowest part of a frame."""
    f = font()
    left, top, right, bottom = f.getbbox(text, stroke_width=2)
    sprite = Image.new("RGBA", (right - left + 4, bottom - top + 4), (0, 0, 0, 0))
    ImageDraw.Draw(sprite).text((2 - left, 2 - top + 2), text, fill=(*colour, 255), font=f, stroke_width=2,
                                stroke_fill=(0, 0, 0, 255))
    return sprite


@lru_cache(maxsize=16)
def _legend_strip(legends: tuple[tuple[tuple[str, tuple[int, int, int] | None], ...], ...], width: int
                  ) -> Image.Image:
    rows = [row for legend in legends for row in _legend_rows(legend, width)]
    strip = Image.new("RGB", (width, max(1, len(rows) * LEGEND_ROW_HEIGHT)), BACKGROUND)
    draw = ImageDraw.Draw(strip)
    f = font()
    for k, row in enumerate(rows):
        y = k * LEGEND_ROW_HEIGHT
        for x, name, colour in row:
            if colour is None:
                draw.text((x, y + 3), name, fill=TEXT, font=f)
                continue
            draw.rectangle([x, y + 4, x + 11, y + 15], fill=tuple(colour))
            draw.text((x + 16, y + 3), name, fill=TEXT, font=f)
    return strip
