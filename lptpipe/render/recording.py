"""A scene as a Rerun recording (lptpipe view): the log calls, from points, labels, poses and boxes already read.

Entity layout (docs/formats.md, "Viewer recording"):

    world                          static: annotation context (the label space's classes, names and colours), Z up
    world/ego                      per keyframe: the ego pose, world from ego; axes
    world/ego/vehicle              static: an outline of the car in the ego frame
    world/<source>/points          per keyframe: the scan in the world frame, class ids, track ids as keypoint ids
    world/<source>/tracks          per keyframe: one marker per track at its points' centroid, "<class> <id>"
    world/ground_truth/boxes       per keyframe: the annotated 3D boxes (nuScenes only)

<source> is `prediction` (the work dir's labels) or `ground_truth` (the dataset's panoptic labels, where it has
them), both in the dataset's label space (nuScenes' challenge classes, SemanticKITTI's learning classes). Every
keyframe is logged on two timelines: `keyframe` (its index in the scene) and `time` (its timestamp). A point shows
only at its own keyframe; the viewer's visible time range shows the scans accumulated.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from lptpipe.data.annotations import Boxes
from lptpipe.label_space import LabelSpace
from lptpipe.render.palette import class_colours
from lptpipe.render.video import KEYFRAME_HZ
from lptpipe.taxonomy import LABEL_DIVISOR, Taxonomy, load_taxonomy

KEYFRAME_TIMELINE = "keyframe"
TIME_TIMELINE = "time"
PREDICTION = "prediction"
GROUND_TRUTH = "ground_truth"
SOURCES = (PREDICTION, GROUND_TRUTH)
WORLD = "world"
EGO = f"{WORLD}/ego"
GROUND_TRUTH_BOXES = f"{WORLD}/{GROUND_TRUTH}/boxes"
KEYFRAME_RATE_HZ = KEYFRAME_HZ["nuscenes"]  # nuScenes' annotated keyframes, the default

# The ego vehicle's outline in its own frame (origin at the rear axle, x forward): a car of nuScenes' Renault Zoe's
# size, only so that the pose can be seen; its exact dimensions are nowhere in the dataset.
EGO_HALF_SIZE = (2.05, 0.9, 0.78)
EGO_CENTRE = (1.3, 0.0, 0.78)


def points_entity(source: str) -> str:
    return f"{WORLD}/{source}/points"


def tracks_entity(source: str) -> str:
    return f"{WORLD}/{source}/tracks"


@dataclass(frozen=True)
class Frame:
    """One keyframe as the recording shows it."""

    timestamp_us: int
    ego_to_world: np.ndarray  # (4, 4)
    points: np.ndarray  # (N, 3) float32, world frame
    labels: Mapping[str, np.ndarray]  # source -> (N,) panoptic labels (class * 1000 + instance)
    boxes: Boxes | None  # None: the dataset has no box annotations


def annotation_context(label_space: LabelSpace) -> rr.AnnotationContext:
    """Class id -> class name and palette colour, for every class of the label space."""
    colours = class_colours(label_space)
    return rr.AnnotationContext([
        rr.AnnotationInfo(id=i, label=name, color=tuple(int(c) for c in colours[i]))
        for i, name in enumerate(label_space.class_names)
    ])


def split_labels(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Panoptic labels -> (class ids, instance ids), both uint16: what Points3D takes as class and keypoint ids."""
    labels = np.asarray(labels).astype(np.uint16, copy=False)
    return labels // LABEL_DIVISOR, labels % LABEL_DIVISOR


def track_markers(points: np.ndarray, labels: np.ndarray, label_space: LabelSpace) -> rr.Points3D:
    """One marker per thing instance of the frame, at the centroid of its points, labelled "<class> <track id>"
    so that the ids read in the 3D view without hovering over single points."""
    classes, instances = split_labels(labels)
    is_track = (instances > 0) & np.isin(classes, label_space.thing_classes)
    keys, inverse = np.unique(np.asarray(labels)[is_track], return_inverse=True)
    counts = np.bincount(inverse, minlength=len(keys)).astype(np.float64)
    centroids = np.stack([np.bincount(inverse, weights=points[is_track, d].astype(np.float64), minlength=len(keys))
                          for d in range(3)], axis=1) / np.maximum(counts, 1.0)[:, None]
    key_classes, key_ids = split_labels(keys)
    names = label_space.class_names
    texts = [f"{names[c]} {i}" for c, i in zip(key_classes.tolist(), key_ids.tolist(), strict=True)]
    return rr.Points3D(centroids.reshape(-1, 3), class_ids=key_classes, keypoint_ids=key_ids, labels=texts,
                       radii=rr.Radius.ui_points(5.0), show_labels=True)


def box_classes(categories: Sequence[str], taxonomy: Taxonomy) -> np.ndarray:
    """General category names -> challenge ids (0 for a name the taxonomy does not know)."""
    index = {name: i for i, name in enumerate(taxonomy.general_names)}
    general = np.array([index.get(name, 0) for name in categories], dtype=np.int64)
    return taxonomy.general_to_challenge[general].astype(np.uint16)


def box_archetype(boxes: Boxes, taxonomy: Taxonomy) -> rr.Boxes3D:
    """nuScenes boxes (size width, length, height; rotation w, x, y, z) as Rerun's (half sizes along the box's own
    x, y, z; quaternions x, y, z, w)."""
    w, length, h = boxes.sizes.reshape(-1, 3).T
    q = boxes.rotations.reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    classes = box_classes(boxes.categories, taxonomy)
    return rr.Boxes3D(
        centers=boxes.centers.reshape(-1, 3),
        half_sizes=np.stack([length, w, h], axis=1) / 2.0,
        quaternions=q[:, [1, 2, 3, 0]],
        class_ids=classes,
        labels=[taxonomy.challenge_names[c] for c in classes.tolist()],
        show_labels=False,
    )


def ego_transform(ego_to_world: np.ndarray) -> rr.Transform3D:
    return rr.Transform3D(translation=ego_to_world[:3, 3], mat3x3=ego_to_world[:3, :3])


def blueprint(sources: Sequence[str], fps: float = KEYFRAME_RATE_HZ) -> rrb.Blueprint:
    """One 3D view per source side by side, each with the ego and the ground-truth boxes, and the time panel
    playing at `fps`, the dataset's keyframe rate."""
    views = [
        rrb.Spatial3DView(
            name=source.replace("_", " "),
            origin=f"/{WORLD}",
            contents=[f"+ /{WORLD}/{source}/**", f"+ /{EGO}/**", f"+ /{GROUND_TRUTH_BOXES}"],
        )
        for source in sources
    ]
    # Played at the keyframe rate, so that a second in the viewer is a second of the drive.
    panel = rrb.TimePanel(state="expanded", timeline=KEYFRAME_TIMELINE, fps=fps)
    return rrb.Blueprint(rrb.Horizontal(*views), panel)


def log_static(rec: rr.RecordingStream, label_space: LabelSpace) -> None:
    rec.log(WORLD, annotation_context(label_space), static=True)
    rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(f"{EGO}/vehicle", rr.Boxes3D(centers=[EGO_CENTRE], half_sizes=[EGO_HALF_SIZE], colors=[(230, 230, 230)]),
            static=True)


def log_frame(rec: rr.RecordingStream, index: int, frame: Frame, label_space: LabelSpace) -> None:
    rec.set_time(KEYFRAME_TIMELINE, sequence=index)
    rec.set_time(TIME_TIMELINE, timestamp=np.datetime64(int(frame.timestamp_us), "us"))
    rec.log(EGO, ego_transform(frame.ego_to_world), rr.TransformAxes3D(2.0))
    for source, labels in frame.labels.items():
        classes, instances = split_labels(labels)
        rec.log(points_entity(source), rr.Points3D(frame.points, class_ids=classes, keypoint_ids=instances))
        rec.log(tracks_entity(source), track_markers(frame.points, labels, label_space))
    if frame.boxes is not None:  # nuScenes' sample annotations: in its challenge classes
        rec.log(GROUND_TRUTH_BOXES, box_archetype(frame.boxes, load_taxonomy()))


def log_scene(rec: rr.RecordingStream, frames: Iterable[Frame], label_space: LabelSpace) -> int:
    """Log the static entities and every frame, in order; returns the number of frames logged."""
    log_static(rec, label_space)
    count = 0
    for count, frame in enumerate(frames, start=1):
        log_frame(rec, count - 1, frame, label_space)
    return count
