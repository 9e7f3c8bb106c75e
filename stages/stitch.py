"""stitch: scene-wide track ids, by the streaming reducer over consecutive triplets.

One row group per keyframe, in keyframe order: the final label of every point of that keyframe's
scan (class * 1000 + track id, in the dataset's label space), as the nuScenes submission encodes it. With
stitch.later_view_vote the labels of a scan are voted from every triplet that holds it
(lptpipe/tracking/later_views.py), so a keyframe is written two triplets after its own.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pyarrow as pa

from lptpipe.pipeline.parquet_io import RowGroupReader, RowGroupWriter, column_numpy
from lptpipe.pipeline.stage import Stage, StageContext
from lptpipe.tracking.later_views import LaterViewVote
from lptpipe.tracking.stitch import StitchParams, TrackStitcher
from lptpipe_stages import accumulate, segregate

SCHEMA = pa.schema([("label", pa.uint16())])
MAX_REUSE_NOTES = 5  # the manifest names the first few reused ids and counts the rest


def members_of(group: pa.Table) -> list[tuple[int, np.ndarray, np.ndarray]]:
    scan = column_numpy(group, "scan")
    semantic = column_numpy(group, "semantic")
    instance = column_numpy(group, "instance")
    starts = np.flatnonzero(np.r_[True, scan[1:] != scan[:-1]])
    ends = np.r_[starts[1:], len(scan)]
    return [(int(scan[a]), semantic[a:b], instance[a:b]) for a, b in zip(starts, ends, strict=True)]


def write_in_order(out: RowGroupWriter, scans: list[tuple[int, np.ndarray]], written: int) -> int:
    """Writes (scan index, labels) as the next row groups, which must be keyframes `written`, `written` + 1, ...;
    returns the count written so far."""
    for scan_index, label in scans:
        if scan_index != written:
            raise ValueError(f"stitch would write scan {scan_index} as keyframe {written}")
        out.write({"label": label})
        written += 1
    return written


def check_params(params: Mapping[str, Any]) -> None:
    StitchParams.from_mapping(params)


def run(ctx: StageContext) -> None:
    params = StitchParams.from_mapping(ctx.params)
    label_space = ctx.resources.label_space
    stitcher = TrackStitcher(params, num_scans=accumulate.num_scans_of(ctx.upstream_path("accumulate")),
                             label_space=label_space)
    # With the vote, a scan waits for every later triplet that holds it.
    later = LaterViewVote(stitcher.num_scans - 1 if params.later_view_vote else 0, label_space)
    reused = 0
    written = 0
    with (
        RowGroupReader(ctx.upstream_path("segregate"), segregate.SCHEMA) as src,
        RowGroupWriter(ctx.output, SCHEMA) as out,
    ):
        for t in ctx.progress(range(src.num_row_groups), total=src.num_row_groups, desc=f"{ctx.scene} stitch"):
            stitched = stitcher.push(members_of(src.read_row_group(t)))
            if stitched.scan_index != t:
                raise ValueError(f"triplet {t} ends with scan {stitched.scan_index}, expected scan {t}")
            written = write_in_order(out, later.push(stitched.scan_index, stitched.members), written)
            for event in stitched.events:
                reused += 1
                if reused <= MAX_REUSE_NOTES:
                    ctx.note(event.message)
        written = write_in_order(out, later.finish(), written)
    if reused > MAX_REUSE_NOTES:
        ctx.note(f"{reused} track ids in all were given again because a class ran out of its 999 ids")


STAGE = Stage("stitch", "1", run, upstream=("accumulate", "segregate"), params="stitch", check=check_params)
