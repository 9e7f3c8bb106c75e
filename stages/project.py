"""project: each accumulated point's pixel in the triplet's range image, and whether its pixel keeps it."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from lptpipe.errors import ConfigError
from lptpipe.geometry.projection import ProjectionParams, project_pixels
from lptpipe.pipeline.errors import WorkFileError
from lptpipe.pipeline.parquet_io import RowGroupReader, RowGroupWriter, column_numpy, parquet_schema
from lptpipe.pipeline.stage import Stage, StageContext
from lptpipe_stages import accumulate

SCHEMA = pa.schema(
    [
        ("row", pa.int16()),  # -1 for an invalid point
        ("col", pa.int16()),  # -1 for an invalid point
        ("range", pa.float32()),  # metres; 0 for an invalid point
        ("kept", pa.bool_()),  # the point its pixel keeps (the closest one)
    ]
)


def points_of(group: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """(P, 4) float32 [x, y, z, intensity] and (P,) valid from an accumulate row group."""
    points = np.stack([column_numpy(group, c) for c in ("x", "y", "z", "intensity")], axis=1).astype(np.float32)
    return points, column_numpy(group, "valid").astype(bool)


def pixel_point_image(rows: np.ndarray, cols: np.ndarray, kept: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W) int32 index of the point each pixel keeps, -1 where empty, rebuilt from project's columns."""
    image = np.full((height, width), -1, dtype=np.int32)
    index = np.flatnonzero(kept)
    image[rows[index].astype(np.int64), cols[index].astype(np.int64)] = index.astype(np.int32)
    return image


def image_size(path: Path) -> tuple[int, int]:
    """(height, width) of the range images a project output was made for (kept in its schema metadata)."""
    metadata = parquet_schema(path).metadata or {}
    try:
        return int(metadata[b"height"]), int(metadata[b"width"])
    except (KeyError, ValueError):
        raise WorkFileError(path, "no range image size in the schema metadata: rerun the project stage") from None


def check_params(params: Mapping[str, Any]) -> ProjectionParams:
    """The [project] parameters, within what the stage's int16 pixel columns can hold."""
    projection = ProjectionParams.from_mapping(params)
    if projection.height > 32767 or projection.width > 32767:
        raise ConfigError(
            f"project: image {projection.height} x {projection.width} does not fit int16 pixel coordinates"
        )
    return projection


def run(ctx: StageContext) -> None:
    params = check_params(ctx.params)
    schema = SCHEMA.with_metadata({"height": str(params.height), "width": str(params.width)})
    with (
        RowGroupReader(ctx.upstream_path("accumulate"), accumulate.SCHEMA) as src,
        RowGroupWriter(ctx.output, schema) as out,
    ):
        for group in ctx.progress(src.iter_row_groups(), total=src.num_row_groups, desc=f"{ctx.scene} project"):
            points, valid = points_of(group)
            proj = project_pixels(points, valid, params)
            ranges = np.where(proj.rows >= 0, proj.ranges, 0.0).astype(np.float32)
            out.write(
                {
                    "row": proj.rows.astype(np.int16),
                    "col": proj.cols.astype(np.int16),
                    "range": ranges,
                    "kept": proj.kept,
                }
            )


STAGE = Stage("project", "1", run, upstream=("accumulate",), params="project", check=check_params)
