"""accumulate: for every keyframe t, the keyframe scans t-2, t-1, t merged in t's LiDAR frame.

One row group per triplet (keyframe t); rows are the member scans' points, oldest member first, each
member in its own file order and full length (invalid points included, flagged).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from lptpipe.geometry.accumulate import MemberScan, check_num_scans, merge_scans, triplet_members
from lptpipe.pipeline.errors import WorkFileError
from lptpipe.pipeline.parquet_io import RowGroupWriter, parquet_schema
from lptpipe.pipeline.stage import Stage, StageContext
from lptpipe_stages.resources import PipelineResources, keyframe_scan_files, scene_input_files

SCHEMA = pa.schema(
    [
        ("member", pa.uint8()),  # 0 = oldest member scan; the last member is the current scan t
        ("scan", pa.int32()),  # keyframe index of the member scan in the scene
        ("point", pa.int32()),  # index of the point in its own scan
        ("x", pa.float32()),  # in the sensor frame of scan t
        ("y", pa.float32()),
        ("z", pa.float32()),
        ("intensity", pa.float32()),
        ("ring", pa.uint8()),
        ("valid", pa.bool_()),
    ]
)


def inputs(scene: str, params: Mapping[str, Any], resources: PipelineResources) -> list[Path]:
    return scene_input_files(scene, resources) + keyframe_scan_files(scene, resources)


def num_scans_of(path: Path) -> int:
    """The triplet size an accumulate output was made with (kept in its schema metadata)."""
    metadata = parquet_schema(path).metadata or {}
    try:
        return int(metadata[b"num_scans"])
    except (KeyError, ValueError):
        raise WorkFileError(path, "no num_scans in the schema metadata: rerun the accumulate stage") from None


def check_params(params: Mapping[str, Any]) -> None:
    check_num_scans(params["num_scans"])


def run(ctx: StageContext) -> None:
    resources: PipelineResources = ctx.resources
    keyframes = resources.scene(ctx.scene).keyframes
    num_scans = check_num_scans(ctx.params["num_scans"])
    loaded: dict[int, MemberScan] = {}  # only the scans the next triplet still needs: bounded memory
    invalid: list[str] = []
    schema = SCHEMA.with_metadata({"num_scans": str(num_scans)})
    with RowGroupWriter(ctx.output, schema) as out:
        for t in ctx.progress(range(len(keyframes)), total=len(keyframes), desc=f"{ctx.scene} accumulate"):
            members = triplet_members(t, num_scans)
            for old in [i for i in loaded if i < members[0]]:
                del loaded[old]
            for i in members:
                if i not in loaded:
                    scan = keyframes[i]
                    cloud = scan.load_points()
                    if cloud.num_invalid:
                        invalid.append(f"{cloud.path.name} ({cloud.num_invalid} of {cloud.num_points})")
                    loaded[i] = MemberScan(cloud.points, cloud.valid, scan.sensor_to_ego, scan.ego_to_global)
            triplet = merge_scans([loaded[i] for i in members])
            out.write(
                {
                    "member": triplet.member,
                    "scan": np.asarray(members, dtype=np.int32)[triplet.member],
                    "point": triplet.point_index,
                    "x": np.ascontiguousarray(triplet.xyz[:, 0]),
                    "y": np.ascontiguousarray(triplet.xyz[:, 1]),
                    "z": np.ascontiguousarray(triplet.xyz[:, 2]),
                    "intensity": triplet.intensity,
                    "ring": triplet.ring,
                    "valid": triplet.valid,
                }
            )
    if invalid:
        ctx.note("points with NaN or infinite values were marked invalid in " + ", ".join(invalid))


STAGE = Stage("accumulate", "1", run, upstream=(), params="accumulate", inputs=inputs, check=check_params)
