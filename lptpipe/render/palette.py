"""Colours: a fixed palette of each dataset's classes, and one colour per track for a whole scene.

On nuScenes stuff is drawn in muted, dark colours and tracks in bright, saturated ones, so that the objects stand
out of the ground they stand on; SemanticKITTI's classes keep the colours its own tools draw them in. A track
keeps its colour for the whole scene; tracks that come near each other in bird's-eye view get colours far apart
(assign_track_colours).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from functools import lru_cache

import numpy as np

from lptpipe.label_space import LabelSpace
from lptpipe.taxonomy import LABEL_DIVISOR, NUM_CHALLENGE_CLASSES

BACKGROUND = (14, 14, 18)
VOID = (128, 128, 128)
# A predicted track that covers no ground-truth instance: white, which no track of TRACK_PALETTE takes.
UNMATCHED = (255, 255, 255)

# By challenge id (lptpipe/taxonomy.py); things get their class colour only where they have no track id.
CLASS_COLOURS = np.array(
    [
        VOID,  # 0 ignore (void)
        (150, 160, 175),  # 1 barrier
        (220, 20, 60),  # 2 bicycle
        (255, 127, 80),  # 3 bus
        (255, 158, 0),  # 4 car
        (233, 150, 70),  # 5 construction_vehicle
        (255, 61, 99),  # 6 motorcycle
        (60, 90, 255),  # 7 pedestrian
        (120, 170, 170),  # 8 traffic_cone
        (255, 140, 0),  # 9 trailer
        (255, 99, 71),  # 10 truck
        (62, 70, 96),  # 11 driveable_surface
        (110, 62, 84),  # 12 other_flat
        (104, 82, 120),  # 13 sidewalk
        (92, 114, 60),  # 14 terrain
        (130, 116, 96),  # 15 manmade
        (44, 112, 56),  # 16 vegetation
    ],
    dtype=np.uint8,
)
assert CLASS_COLOURS.shape == (NUM_CHALLENGE_CLASSES, 3)

# SemanticKITTI's learning classes by name, in the colours of the benchmark's semantic-kitti.yaml (its color_map,
# there BGR, here RGB, of each class's raw id: learning_map_inv); its black for unlabelled would vanish on the
# background, so void is VOID as on nuScenes.
KITTI_CLASS_COLOURS: dict[str, tuple[int, int, int]] = {
    "car": (100, 150, 245),
    "bicycle": (100, 230, 245),
    "motorcycle": (30, 60, 150),
    "truck": (80, 30, 180),
    "other-vehicle": (0, 0, 255),
    "person": (255, 30, 30),
    "bicyclist": (255, 40, 200),
    "motorcyclist": (150, 30, 90),
    "road": (255, 0, 255),
    "parking": (255, 150, 255),
    "sidewalk": (75, 0, 75),
    "other-ground": (175, 0, 75),
    "building": (255, 200, 0),
    "fence": (255, 120, 50),
    "vegetation": (0, 175, 0),
    "trunk": (135, 60, 0),
    "terrain": (150, 240, 80),
    "pole": (255, 240, 150),
    "traffic-sign": (255, 0, 0),
}
# A class of a label map that names one SemanticKITTI does not (a label map of one's own): a neutral slate.
OTHER_CLASS = (110, 110, 130)


@lru_cache(maxsize=8)
def class_colours(label_space: LabelSpace | None = None) -> np.ndarray:
    """(num_classes, 3) uint8 colour by class id of a label space (None: nuScenes'): CLASS_COLOURS for nuScenes,
    KITTI_CLASS_COLOURS by class name for SemanticKITTI's; class 0 is VOID. Read-only."""
    if label_space is None or label_space.name == "nuscenes":
        return CLASS_COLOURS
    named = [KITTI_CLASS_COLOURS.get(name, OTHER_CLASS) for name in label_space.class_names[1:]]
    colours = np.array([VOID, *named], dtype=np.uint8)
    colours.flags.writeable = False
    return colours

# Bright colours of high mutual contrast (after Trubetskoy's 20 distinct colours, the dark ones left out: they
# vanish on the background), in the order tracks without neighbours take them.
TRACK_PALETTE = np.array(
    [
        (255, 225, 25),  # yellow
        (66, 212, 244),  # cyan
        (240, 50, 230),  # magenta
        (60, 200, 75),  # green
        (245, 130, 49),  # orange
        (230, 25, 75),  # red
        (110, 130, 255),  # blue
        (191, 239, 69),  # lime
        (170, 60, 220),  # purple
        (250, 190, 212),  # pink
        (70, 170, 160),  # teal
        (220, 190, 255),  # lavender
        (190, 130, 60),  # brown
        (170, 255, 195),  # mint
        (255, 216, 177),  # apricot
    ],
    dtype=np.uint8,
)

# Tracks whose centroids come this close in one frame count as neighbours.
NEIGHBOUR_RADIUS_M = 10.0


def srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) sRGB 0..255 -> CIELAB (D65), where Euclidean distance follows what the eye sees."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = linear @ np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]).T
    xyz = xyz / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], axis=-1)


def colour_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """CIE76 delta E between sRGB colours (broadcast): about 2 is barely visible, over 40 clearly different."""
    return np.linalg.norm(srgb_to_lab(a) - srgb_to_lab(b), axis=-1)


def neighbour_pairs(frames: Iterable[tuple[np.ndarray, np.ndarray]], radius: float = NEIGHBOUR_RADIUS_M
                    ) -> set[tuple[int, int]]:
    """Pairs (a, b), a < b, of track ids whose centroids lie within `radius` metres of each other in some frame.

    frames: per frame, (K,) track ids and (K, 2) their bird's-eye centroids in metres."""
    pairs: set[tuple[int, int]] = set()
    for ids, centroids in frames:
        ids = np.asarray(ids, dtype=np.int64)
        if ids.shape[0] < 2:
            continue
        d = np.linalg.norm(centroids[:, None, :] - centroids[None, :, :], axis=-1)
        a, b = np.nonzero(np.triu(d <= radius, k=1))
        lo, hi = np.minimum(ids[a], ids[b]), np.maximum(ids[a], ids[b])
        pairs.update(zip(lo.tolist(), hi.tolist(), strict=True))
    return pairs


def assign_track_colours(tracks: Sequence[int], neighbours: set[tuple[int, int]],
                         palette: np.ndarray = TRACK_PALETTE) -> dict[int, tuple[int, int, int]]:
    """A colour for each track, given in order of first appearance: the palette colour farthest from those of its
    neighbours coloured before it (greedy graph colouring), the least used one among equals.

    The order decides, so the same scene always gets the same colours."""
    lab = srgb_to_lab(palette)
    distance = np.linalg.norm(lab[:, None] - lab[None, :], axis=-1)
    adjacent: dict[int, list[int]] = {}
    for a, b in neighbours:
        adjacent.setdefault(a, []).append(b)
        adjacent.setdefault(b, []).append(a)
    chosen: dict[int, int] = {}
    used = np.zeros(len(palette), dtype=np.int64)
    for track in tracks:
        taken = [chosen[n] for n in adjacent.get(track, ()) if n in chosen]
        # Nearest neighbour colour per candidate; a colour already taken nearby scores 0.
        score = distance[:, taken].min(axis=1) if taken else np.full(len(palette), np.inf)
        best = np.flatnonzero(score == score.max())
        pick = int(best[np.argmin(used[best])])
        chosen[track] = pick
        used[pick] += 1
    return {t: tuple(int(v) for v in palette[i]) for t, i in chosen.items()}


def colour_table(labels: np.ndarray, track_colours: Mapping[int, tuple[int, int, int]],
                 class_colours: np.ndarray = CLASS_COLOURS) -> np.ndarray:
    """(N, 3) uint8 colour of each label (class * 1000 + instance): its track's colour where it has one, its
    class colour otherwise (stuff, void, or a thing label with no colour given)."""
    labels = np.asarray(labels)
    values, inverse = np.unique(labels, return_inverse=True)
    table = class_colours[np.minimum(values // LABEL_DIVISOR, len(class_colours) - 1)].copy()
    for i, value in enumerate(values.tolist()):
        colour = track_colours.get(value)
        if colour is not None:
            table[i] = colour
    return table[inverse.reshape(-1)]
