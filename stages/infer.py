"""infer: a panoptic range image per triplet, from the oracle (ground truth) or the network.

One row group per triplet with one row per pixel (row-major): challenge class, compact local
instance id (0 for stuff and void), and the instance's confidence (0 where there is no instance).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from lptpipe.data.dataset import DatasetFormat
from lptpipe.geometry.projection import range_image
from lptpipe.inference.backend import InferenceBackend, TripletInput
from lptpipe.inference.oracle import OracleBackend
from lptpipe.inference.params import InferParams
from lptpipe.panoptic_image import PanopticImage
from lptpipe.pipeline.parquet_io import RowGroupReader, RowGroupWriter, column_numpy
from lptpipe.pipeline.prefetch import prefetch
from lptpipe.pipeline.stage import Stage, StageContext
from lptpipe_stages import accumulate, project
from lptpipe_stages.resources import PipelineResources, keyframe_label_files, scene_input_files

SCHEMA = pa.schema(
    [
        ("semantic", pa.uint8()),
        ("instance", pa.uint16()),
        ("score", pa.float32()),
    ]
)


# The network this process loaded last, by what it was loaded from and with: a pool worker or a Ray actor runs many
# scenes, and loads it once rather than once per scene. The checkpoint's size and modification time are in the key,
# so a file replaced between two scenes is loaded again.
_LOADED: dict[tuple[Any, ...], InferenceBackend] = {}


def make_backend(params: InferParams, resources: PipelineResources) -> InferenceBackend:
    if params.backend == "oracle":
        return OracleBackend(seed=params.seed, input_size=params.oracle_input_size, label_space=resources.label_space)
    from lptpipe.inference.model_backend import ModelBackend, check_label_space, resolve_checkpoint

    # `lptpipe run` checks every run's network against its dataset before it starts; here again for other label spaces
    # than nuScenes', whose check would open the dataset only for this.
    if resources.dataset_format != DatasetFormat.nuscenes:
        check_label_space(resources.checkpoint, resources.label_space, resources.reader.location)
    checkpoint = resolve_checkpoint(resources.checkpoint)
    stat = checkpoint.stat()
    fusion = params.fusion_overrides()
    range_gate = {"range_gate": params.range_gate, "range_gate_fill_width": params.range_gate_fill_width}
    key = (str(checkpoint.resolve()), stat.st_size, stat.st_mtime_ns, params.device, params.autocast,
           repr(sorted(fusion.items())), repr(sorted(range_gate.items())), params.flip_test)
    if key not in _LOADED:
        _LOADED.clear()  # one network at a time
        _LOADED[key] = ModelBackend.from_checkpoint(
            checkpoint, device=params.device, autocast=params.autocast, fusion=fusion, range_gate=range_gate,
            flip_test=params.flip_test,
        )
    return _LOADED[key]


def check_params(params: Mapping[str, Any]) -> InferParams:
    """The [infer] parameters, and for the network a device and autocast that go together; whether this machine
    has the device is asked when the backend is made, so that a run made on a GPU resumes its later stages on a
    CPU machine. The oracle ignores the fusion settings, but a wrong one is refused on either backend."""
    infer = InferParams.from_mapping(params)
    if infer.backend == "model":
        from lptpipe.inference.model_backend import parse_device

        parse_device(infer.device, infer.autocast)
    return infer


def inputs(scene: str, params: Mapping[str, Any], resources: PipelineResources) -> list[Path]:
    if InferParams.from_mapping(params).backend == "oracle":
        return scene_input_files(scene, resources) + keyframe_label_files(scene, resources)
    from lptpipe.inference.model_backend import resolve_checkpoint

    return [resolve_checkpoint(resources.checkpoint)]


def panoptic_columns(panoptic: PanopticImage) -> dict[str, np.ndarray]:
    instance = panoptic.instance.reshape(-1)
    scores = np.concatenate([[0.0], panoptic.instance_score]).astype(np.float32)
    return {
        "semantic": panoptic.semantic.reshape(-1).astype(np.uint8),
        "instance": instance.astype(np.uint16),
        "score": scores[instance.astype(np.int64)],
    }


def panoptic_from_columns(group: pa.Table, height: int, width: int) -> PanopticImage:
    """The PanopticImage of one infer row group (its instance table rebuilt from the pixels)."""
    semantic = column_numpy(group, "semantic").reshape(height, width)
    instance = column_numpy(group, "instance").reshape(height, width)
    score = column_numpy(group, "score")
    k = int(instance.max(initial=0))
    flat = instance.reshape(-1).astype(np.int64)
    first = np.full(k + 1, -1, dtype=np.int64)
    order = np.flatnonzero(flat)[::-1]
    first[flat[order]] = order
    if k and (first[1:] < 0).any():
        raise ValueError(f"infer output: instance ids are not compact 1..{k}")
    instance_class = semantic.reshape(-1)[first[1:]].astype(np.uint8)
    instance_score = score[first[1:]].astype(np.float32)
    return PanopticImage(
        semantic=semantic, instance=instance, instance_class=instance_class, instance_score=instance_score
    )


def _triplets(ctx: StageContext, needs_gt: bool) -> Iterator[TripletInput]:
    resources: PipelineResources = ctx.resources
    keyframes = resources.scene(ctx.scene).keyframes
    labels: dict[int, np.ndarray] = {}
    with (
        RowGroupReader(ctx.upstream_path("accumulate"), accumulate.SCHEMA) as acc,
        RowGroupReader(ctx.upstream_path("project"), project.SCHEMA) as proj,
    ):
        if acc.num_row_groups != proj.num_row_groups:
            raise ValueError(f"accumulate has {acc.num_row_groups} triplets but project {proj.num_row_groups}")
        height, width = project.image_size(ctx.upstream_path("project"))
        for t in range(acc.num_row_groups):
            a = acc.read_row_group(t)
            p = proj.read_row_group(t)
            rows, cols, kept = column_numpy(p, "row"), column_numpy(p, "col"), column_numpy(p, "kept")
            ranges = column_numpy(p, "range")
            pixel_point = project.pixel_point_image(rows, cols, kept, height, width)
            points, _ = project.points_of(a)
            image = range_image(points, pixel_point, ranges)
            gt = None
            if needs_gt:
                scans = column_numpy(a, "scan")
                members = np.unique(scans)
                for old in [i for i in labels if i < members[0]]:
                    del labels[old]
                for i in members:
                    if int(i) not in labels:
                        labels[int(i)] = keyframes[int(i)].load_ground_truth()
                gt = np.empty(len(scans), dtype=np.uint32)
                point = column_numpy(a, "point")
                for i in members:
                    sel = scans == i
                    gt[sel] = labels[int(i)][point[sel]]
            yield TripletInput(scene=ctx.scene, triplet=t, image=image, pixel_point=pixel_point, ground_truth=gt)


def run(ctx: StageContext) -> None:
    params = check_params(ctx.params)
    backend = make_backend(params, ctx.resources)
    batch_size = params.batch_size
    num = len(ctx.resources.scene(ctx.scene).keyframes)
    with RowGroupWriter(ctx.output, SCHEMA) as out:
        batch: list[TripletInput] = []
        # The next triplet's image is read while the network labels this one.
        triplets = prefetch(_triplets(ctx, backend.needs_ground_truth()), depth=batch_size + 1)
        for item in ctx.progress(triplets, total=num, desc=f"{ctx.scene} infer"):
            batch.append(item)
            if len(batch) == batch_size:
                for panoptic in backend.infer(batch):
                    out.write(panoptic_columns(panoptic))
                batch = []
        if batch:
            for panoptic in backend.infer(batch):
                out.write(panoptic_columns(panoptic))


# Version 2: the range-guided convs normalise their offsets per image in evaluation mode; with batch_size > 1
# or flip_test, version 1 gave other labels.
STAGE = Stage("infer", "2", run, upstream=("accumulate", "project"), params="infer", inputs=inputs, check=check_params)
