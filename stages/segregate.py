"""segregate: the triplet's labels split back into its member scans, each in its own point order.

One row group per triplet; rows are member scans oldest first, each full length (its invalid points
void), so row j of member m is point j of that scan.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from lptpipe.pipeline.parquet_io import RowGroupReader, RowGroupWriter, column_numpy
from lptpipe.pipeline.stage import Stage, StageContext
from lptpipe_stages import accumulate, backproject

SCHEMA = pa.schema(
    [
        ("scan", pa.int32()),  # keyframe index of the member scan
        ("point", pa.int32()),  # index in that scan
        ("semantic", pa.uint8()),
        ("instance", pa.uint16()),  # local instance id of the triplet
    ]
)


def segregate(
    scan: np.ndarray, point: np.ndarray, valid: np.ndarray, semantic: np.ndarray, instance: np.ndarray
) -> dict[str, np.ndarray]:
    """Member scans in order, each point at its own index; a clear error if a member is not complete."""
    order = np.lexsort((point, scan))
    scan, point = scan[order], point[order]
    starts = np.flatnonzero(np.r_[True, scan[1:] != scan[:-1]])
    sizes = np.diff(np.r_[starts, len(scan)])
    expected = np.concatenate([np.arange(n) for n in sizes]) if len(sizes) else np.zeros(0, np.int64)
    if not np.array_equal(point, expected):
        raise ValueError("accumulate output does not hold every point of each member scan exactly once")
    keep = valid[order]
    return {
        "scan": scan.astype(np.int32),
        "point": point.astype(np.int32),
        "semantic": np.where(keep, semantic[order], 0).astype(np.uint8),
        "instance": np.where(keep, instance[order], 0).astype(np.uint16),
    }


def run(ctx: StageContext) -> None:
    with (
        RowGroupReader(ctx.upstream_path("accumulate"), accumulate.SCHEMA) as acc,
        RowGroupReader(ctx.upstream_path("backproject"), backproject.SCHEMA) as bp,
        RowGroupWriter(ctx.output, SCHEMA) as out,
    ):
        if acc.num_row_groups != bp.num_row_groups:
            raise ValueError(f"accumulate has {acc.num_row_groups} triplets but backproject {bp.num_row_groups}")
        for t in ctx.progress(range(acc.num_row_groups), total=acc.num_row_groups, desc=f"{ctx.scene} segregate"):
            a = acc.read_row_group(t, columns=["scan", "point", "valid"])
            b = bp.read_row_group(t)
            out.write(
                segregate(
                    column_numpy(a, "scan"),
                    column_numpy(a, "point"),
                    column_numpy(a, "valid").astype(bool),
                    column_numpy(b, "semantic"),
                    column_numpy(b, "instance"),
                )
            )


STAGE = Stage("segregate", "1", run, upstream=("accumulate", "backproject"), params=None)
