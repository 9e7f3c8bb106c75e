"""backproject: RangeNet++ KNN voting carries the panoptic range image back to every accumulated point.

The vote is over the triplet's panoptic ids, so a point's class and local instance travel together,
hidden points (those whose pixel keeps a closer point) included. Invalid points get void.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pyarrow as pa

from lptpipe.geometry.knn import check_knn_params, knn_vote
from lptpipe.panoptic_image import panoptic_ids
from lptpipe.pipeline.parquet_io import RowGroupReader, RowGroupWriter, column_numpy
from lptpipe.pipeline.stage import Stage, StageContext
from lptpipe_stages import infer, project

SCHEMA = pa.schema(
    [
        ("semantic", pa.uint8()),  # class of the dataset's label space, 0 = void
        ("instance", pa.uint16()),  # local instance id of the triplet, 0 for stuff and void
    ]
)


def range_image_of_kept(
    rows: np.ndarray, cols: np.ndarray, ranges: np.ndarray, kept: np.ndarray, height: int, width: int
) -> np.ndarray:
    image = np.full((height, width), -1.0, dtype=np.float32)
    image[rows[kept].astype(np.int64), cols[kept].astype(np.int64)] = ranges[kept]
    return image


def check_params(params: Mapping[str, Any]) -> None:
    check_knn_params(params["window"], params["k"], params["cutoff"], params["sigma"])


def run(ctx: StageContext) -> None:
    knn = {name: ctx.params[name] for name in ("window", "k", "cutoff", "sigma")}
    label_space = ctx.resources.label_space
    height, width = project.image_size(ctx.upstream_path("project"))
    with (
        RowGroupReader(ctx.upstream_path("project"), project.SCHEMA) as proj,
        RowGroupReader(ctx.upstream_path("infer"), infer.SCHEMA) as inf,
        RowGroupWriter(ctx.output, SCHEMA) as out,
    ):
        if proj.num_row_groups != inf.num_row_groups:
            raise ValueError(f"project has {proj.num_row_groups} triplets but infer {inf.num_row_groups}")
        for t in ctx.progress(range(proj.num_row_groups), total=proj.num_row_groups, desc=f"{ctx.scene} backproject"):
            p = proj.read_row_group(t)
            rows = column_numpy(p, "row").astype(np.int32)
            cols = column_numpy(p, "col").astype(np.int32)
            ranges = column_numpy(p, "range")
            kept = column_numpy(p, "kept").astype(bool)
            ids = panoptic_ids(infer.panoptic_from_columns(inf.read_row_group(t), height, width), label_space)
            votes = knn_vote(
                range_image_of_kept(rows, cols, ranges, kept, height, width),
                ids.image,
                rows,
                cols,
                ranges,
                num_labels=ids.num_ids,
                window=int(knn["window"]),
                k=int(knn["k"]),
                cutoff=float(knn["cutoff"]),
                sigma=float(knn["sigma"]),
            )
            votes = np.where(rows >= 0, votes, 0)
            out.write({"semantic": ids.id_class[votes], "instance": ids.id_instance[votes]})


STAGE = Stage("backproject", "1", run, upstream=("project", "infer"), params="backproject", check=check_params)
