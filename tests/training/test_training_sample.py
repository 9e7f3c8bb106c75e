"""triplet_sample: a training sample built exactly as the pipeline builds what a backend sees."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lptpipe.geometry.accumulate import MemberScan, merge_scans
from lptpipe.geometry.projection import ProjectionParams, project_points
from lptpipe.inference.oracle import oracle_image, oracle_rng
from lptpipe.label_space import nuscenes_label_space
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.taxonomy import load_taxonomy
from lptpipe.training.sample import triplet_sample


def project_params() -> ProjectionParams:
    return ProjectionParams.from_mapping(load_stage_defaults()["project"])


class _Context:
    """The part of a StageContext that the infer stage's triplet reader uses."""

    def __init__(self, resources, scene: str, work: Path) -> None:
        self.resources, self.scene, self.work = resources, scene, work

    def upstream_path(self, name: str) -> Path:
        return self.work / self.scene / f"{name}.parquet"


def test_triplet_sample_is_what_the_infer_stage_feeds_a_backend(mini_root: Path, mini_reader, tmp_path) -> None:
    # One code path: the pipeline's accumulate + project and the oracle give the same image and labels.
    from lptpipe.pipeline.run_config import RunSettings
    from lptpipe.workdir import execute
    from lptpipe_stages import infer
    from lptpipe_stages.resources import PipelineResources

    name = "scene-0103"
    settings = RunSettings(dataroot=str(mini_root), version="v1.0-mini", scenes=(name,),
                           overrides=("infer.backend=oracle",))
    result = execute(tmp_path, settings, only_stage=None, show_progress=False, from_stage=None)
    assert result.ok
    resources = PipelineResources(str(mini_root), "v1.0-mini")
    scene = mini_reader.scene(name)
    params = project_params()
    for item in infer._triplets(_Context(resources, name, tmp_path), needs_gt=True):
        image, panoptic = triplet_sample(scene, item.triplet, params)
        np.testing.assert_array_equal(image, item.image)
        oracle = oracle_image(item.pixel_point, item.ground_truth, oracle_rng(0, name, item.triplet),
                              nuscenes_label_space())
        np.testing.assert_array_equal(panoptic.semantic, oracle.semantic)
        np.testing.assert_array_equal(panoptic.instance, oracle.instance)
        np.testing.assert_array_equal(panoptic.instance_class, oracle.instance_class)


def test_triplet_sample_merges_past_scans_and_labels_kept_points(mini_scene) -> None:
    scene = mini_scene
    params = project_params()
    image, panoptic = triplet_sample(scene, 2, params, rng=np.random.default_rng(7))
    assert image.shape == (5, params.height, params.width) and image.dtype == np.float32
    panoptic.validate()
    members = [scene.keyframes[i] for i in (0, 1, 2)]
    clouds = [s.load_points() for s in members]
    triplet = merge_scans([MemberScan(c.points, c.valid, s.sensor_to_ego, s.ego_to_global)
                           for c, s in zip(clouds, members, strict=True)])
    projection = project_points(np.concatenate((triplet.xyz, triplet.intensity[:, None]), 1), triplet.valid, params)
    np.testing.assert_array_equal(image, projection.image)
    kept = projection.pixel_point >= 0
    gt = np.concatenate([s.load_panoptic() for s in members])[projection.pixel_point[kept]]
    np.testing.assert_array_equal(panoptic.semantic[kept], load_taxonomy().to_challenge(gt))
    assert (panoptic.semantic[~kept] == 0).all()
    # Pixels from all three member scans are present.
    assert set(np.unique(triplet.member[projection.pixel_point[kept]])) == {0, 1, 2}
    with pytest.raises(IndexError, match="no keyframe 9"):
        triplet_sample(scene, 9, params)
