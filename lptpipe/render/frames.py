"""One scene's bird's-eye frames, from its points and labels to images.

A scene is prepared whole first (prepare_scene): the track colours hold for all its frames, and an identity
switch needs the frames before. With ground truth a frame has three panels: the ground truth in its instances'
colours; the prediction, each track in the colour of the ground-truth instance it mostly covers (white where it
covers none), so a track that keeps its colour follows one object; and the errors. Without, the prediction in its
own tracks' colours.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from lptpipe.label_space import LabelSpace, nuscenes_label_space
from lptpipe.render.bev import BevGrid, bev_image, label_centroids, rasterise
from lptpipe.render.compose import Panel, Tag, compose_frame
from lptpipe.render.frame_errors import (
    CORRECT,
    FALSE_POSITIVE,
    ID_SWITCH,
    KIND_NAMES,
    MISSED,
    NOT_SCORED,
    WRONG_CLASS,
    FrameErrors,
    MatchHistory,
    frame_errors,
)
from lptpipe.render.labels import track_mask
from lptpipe.render.matching import covered_instances, match_instances
from lptpipe.render.palette import (
    UNMATCHED,
    VOID,
    assign_track_colours,
    class_colours,
    colour_table,
    neighbour_pairs,
)
from lptpipe.taxonomy import LABEL_DIVISOR

Colour = tuple[int, int, int]

ERROR_COLOURS: dict[int, Colour] = {
    CORRECT: (78, 78, 88),
    NOT_SCORED: (36, 36, 44),
    WRONG_CLASS: (255, 50, 50),
    FALSE_POSITIVE: (230, 60, 255),
    MISSED: (255, 165, 0),
    ID_SWITCH: (255, 255, 0),
}
TAG_MIN_POINTS = 5  # a track of fewer points in view gets no id written beside it


@dataclass(frozen=True)
class FrameData:
    """One keyframe: its usable points in the ego frame and their labels (class * 1000 + instance in the label
    space of the scene's plan)."""

    xyz: np.ndarray  # (N, 3) float32, ego frame (x forward, y left, z up)
    pred: np.ndarray  # (N,) labels of the prediction
    gt: np.ndarray | None  # (N,) ground truth in the same classes (nuScenes: challenge classes), or None


@dataclass(frozen=True)
class ScenePlan:
    """What every frame of a scene shares: the colours of its tracks and, with ground truth, its errors."""

    scene: str
    grid: BevGrid
    pred_colours: dict[int, Colour]  # the prediction's own tracks (without ground truth)
    gt_colours: dict[int, Colour] | None
    errors: list[FrameErrors] | None
    label_space: LabelSpace = field(default_factory=nuscenes_label_space)


def track_colours(frames: Sequence[tuple[np.ndarray, np.ndarray]], label_space: LabelSpace | None = None
                  ) -> dict[int, Colour]:
    """A colour per track label over a scene, from its frames' (xy (N, 2), labels (N,)); tracks are taken in order
    of first appearance (ascending label within a frame), neighbours by their centroids (palette.neighbour_pairs)."""
    centroids, order, seen = [], [], set()
    for xy, labels in frames:
        ids, centre, _ = label_centroids(xy, labels, track_mask(labels, label_space))
        centroids.append((ids, centre))
        for track in ids.tolist():
            if track not in seen:
                seen.add(track)
                order.append(track)
    return assign_track_colours(order, neighbour_pairs(centroids))


def scene_errors(frames: Sequence[FrameData], label_space: LabelSpace | None = None) -> list[FrameErrors]:
    """The errors of every frame, in order (identity switches need the frames before)."""
    history = MatchHistory()
    out = []
    for frame in frames:
        matches = match_instances(frame.pred, frame.gt, label_space)
        out.append(frame_errors(frame.pred, frame.gt, matches, history.step(matches)))
    return out


def prepare_scene(scene: str, frames: Sequence[FrameData], grid: BevGrid, compare: bool,
                  label_space: LabelSpace | None = None) -> ScenePlan:
    """compare: against the ground truth (every frame must have it); label_space: the frames' (None: nuScenes')."""
    label_space = label_space or nuscenes_label_space()
    pred_colours = track_colours([(f.xyz[:, :2], f.pred) for f in frames], label_space)
    if not compare:
        return ScenePlan(scene, grid, pred_colours, None, None, label_space)
    if any(f.gt is None for f in frames):
        raise ValueError("comparing with the ground truth needs it in every frame")
    gt_colours = track_colours([(f.xyz[:, :2], f.gt) for f in frames], label_space)
    return ScenePlan(scene, grid, pred_colours, gt_colours, scene_errors(frames, label_space), label_space)


def _tags(xy: np.ndarray, labels: np.ndarray, keep: np.ndarray, colours: Mapping[int, Colour], grid: BevGrid,
          text: str = "{id}") -> list[Tag]:
    ids, centre, counts = label_centroids(xy, labels, keep)
    rows, cols = grid.pixels(centre)
    return [Tag(text.format(id=i % LABEL_DIVISOR), r, c, colours.get(i, UNMATCHED))
            for i, r, c, n in zip(ids.tolist(), rows.tolist(), cols.tolist(), counts.tolist(), strict=True)
            if r >= 0 and n >= TAG_MIN_POINTS]


def _in_view(xy: np.ndarray, grid: BevGrid) -> np.ndarray:
    return grid.pixels(xy)[0] >= 0


def prediction_colours(frame: FrameData, plan: ScenePlan) -> dict[int, Colour]:
    """Each predicted track's colour in this frame: its own, or with ground truth that of the instance it mostly
    covers (UNMATCHED where none)."""
    if plan.gt_colours is None:
        return plan.pred_colours
    return {p: plan.gt_colours.get(g, UNMATCHED) if g else UNMATCHED
            for p, g in covered_instances(frame.pred, frame.gt, plan.label_space).items()}


def label_panel(xyz: np.ndarray, labels: np.ndarray, colours: Mapping[int, Colour], grid: BevGrid,
                caption: str, label_space: LabelSpace | None = None) -> Panel:
    """A panel of points in their labels' colours (stuff and void in their classes' of the label space, None:
    nuScenes'), every track's id beside its centroid."""
    tracks = track_mask(labels, label_space)
    # Track points with no colour of their own (all on void, say) are drawn UNMATCHED, not in their class colour.
    table = {**{int(v): UNMATCHED for v in np.unique(np.asarray(labels)[tracks]).tolist()}, **colours}
    image = bev_image(xyz, colour_table(labels, table, class_colours(label_space)), labels, grid,
                      label_space=label_space)
    in_view = _in_view(xyz[:, :2], grid)
    return Panel(image, caption, _tags(xyz[:, :2], labels, tracks & in_view, table, grid))


def error_panel(frame: FrameData, errors: FrameErrors, grid: BevGrid, label_space: LabelSpace | None = None
                ) -> Panel:
    colours = np.array([ERROR_COLOURS[k] for k in range(len(ERROR_COLOURS))], dtype=np.uint8)
    rows, cols = grid.pixels(frame.xyz[:, :2])
    z = np.clip(frame.xyz[:, 2].astype(np.float64), -1e3, 1e3)
    image = rasterise(rows, cols, colours[errors.kind], errors.kind * 1e4 + z, grid.size)
    xy, in_view = frame.xyz[:, :2], rows >= 0
    tags = []
    for kind, labels, text in ((ID_SWITCH, frame.pred, "switch {id}"), (MISSED, frame.gt, "missed {id}")):
        keep = (errors.kind == kind) & track_mask(labels, label_space) & in_view
        tags += _tags(xy, labels, keep, {int(v): ERROR_COLOURS[kind] for v in np.unique(labels[keep])}, grid, text)
    return Panel(image, "errors", tags)


def class_legend(label_space: LabelSpace | None = None) -> list[tuple[str, Colour | None]]:
    """The stuff classes of the label space (None: nuScenes') in their colours, void first."""
    label_space = label_space or nuscenes_label_space()
    colours = class_colours(label_space)
    stuff = [(label_space.class_names[c], tuple(int(v) for v in colours[c])) for c in label_space.stuff_classes]
    return [("void", VOID), *stuff, ("things: one colour per track, its id beside it", None)]


def error_legend() -> list[tuple[str, Colour | None]]:
    kinds = (ID_SWITCH, MISSED, FALSE_POSITIVE, WRONG_CLASS, CORRECT, NOT_SCORED)
    return [("errors:", None), *((KIND_NAMES[k], ERROR_COLOURS[k]) for k in kinds),
            ("prediction: white = covers no instance", None)]


def render_frame(frame: FrameData, index: int, count: int, plan: ScenePlan) -> np.ndarray:
    """(H, W, 3) uint8 frame `index` of `count` of the scene."""
    title = f"{plan.scene}  keyframe {index:03d} of {count}"
    space = plan.label_space
    pred = label_panel(frame.xyz, frame.pred, prediction_colours(frame, plan), plan.grid, "prediction", space)
    if plan.errors is None:
        return compose_frame([pred], title, plan.grid, [class_legend(space)])
    errors = plan.errors[index]
    truth = label_panel(frame.xyz, frame.gt, plan.gt_colours, plan.grid, "ground truth", space)
    pred = Panel(pred.image, "prediction, in the colour of the instance it covers", pred.tags)
    return compose_frame([truth, pred, error_panel(frame, errors, plan.grid, space)],
                         f"{title}  ·  {errors.summary()}", plan.grid, [class_legend(space), error_legend()])

