"""One training sample: the range image of a triplet and its panoptic labels, both at the native size.

It is built exactly as the pipeline builds what the network sees at inference (stages accumulate, project and
infer): the keyframes t-num_scans+1 .. t merged in t's sensor frame (lptpipe.geometry.accumulate), projected with
the [project] parameters (lptpipe.geometry.projection), and the ground truth of the point each pixel keeps
rasterised by the oracle (lptpipe.inference.oracle). prepare_image / resize_panoptic / build_target take it to the
network input size.
"""

from __future__ import annotations

import numpy as np

from lptpipe.data.nuscenes import Scene
from lptpipe.geometry.accumulate import MemberScan, merge_scans, triplet_members
from lptpipe.geometry.projection import ProjectionParams, project_points
from lptpipe.geometry.transforms import transform_points
from lptpipe.inference.oracle import oracle_image, oracle_rng
from lptpipe.label_space import LabelSpace, nuscenes_label_space
from lptpipe.panoptic_image import PanopticImage

# Seed of the instance renumbering when no generator is given (the infer stage's default oracle seed).
DEFAULT_ORACLE_SEED = 0


def triplet_sample(
    reader_scene: Scene,
    keyframe_index: int,
    project_params: ProjectionParams,
    num_scans: int = 3,
    rng: np.random.Generator | None = None,
    view: np.ndarray | None = None,
    label_space: LabelSpace | None = None,
) -> tuple[np.ndarray, PanopticImage]:
    """(image (5, H, W) float32 [range, intensity, x, y, z], panoptic PanopticImage (H, W)) of keyframe t.

    reader_scene: a Scene of a dataset (lptpipe/data/dataset.py), with ground truth in label_space (default
    nuScenes').
    rng: renumbers the local instance ids (the oracle's rule); None draws them from oracle_rng(0, scene,
    keyframe), so the same triplet always gets the same ids.
    view: a 4x4 transform applied to the merged points before projection (training augmentation, e.g.
    lptpipe.geometry.transforms.yaw_mirror_transform); None projects them as the pipeline does.
    """
    keyframes = reader_scene.keyframes
    if not 0 <= keyframe_index < len(keyframes):
        raise IndexError(f"scene {reader_scene.name} has {len(keyframes)} keyframes, no keyframe {keyframe_index}")
    members, labels = [], []
    for i in triplet_members(keyframe_index, num_scans):
        scan = keyframes[i]
        cloud = scan.load_points()
        members.append(MemberScan(cloud.points, cloud.valid, scan.sensor_to_ego, scan.ego_to_global))
        labels.append(scan.load_ground_truth(cloud.num_points))
    triplet = merge_scans(members)
    xyz = triplet.xyz if view is None else transform_points(view, triplet.xyz)
    points = np.concatenate((xyz, triplet.intensity[:, None]), axis=1)
    projection = project_points(points, triplet.valid, project_params)
    if rng is None:
        rng = oracle_rng(DEFAULT_ORACLE_SEED, reader_scene.name, keyframe_index)
    space = label_space if label_space is not None else nuscenes_label_space()
    panoptic = oracle_image(projection.pixel_point, np.concatenate(labels), rng, space)
    return projection.image, panoptic
