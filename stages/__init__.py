"""Pipeline stages: thin jobs that read their inputs, call lptpipe, and write one Parquet file per scene.

STAGES is the pipeline in run order; lptpipe.pipeline runs it scene by scene.
"""

from __future__ import annotations

from lptpipe_stages import accumulate, backproject, infer, project, segregate, stitch

STAGES = (accumulate.STAGE, project.STAGE, infer.STAGE, backproject.STAGE, segregate.STAGE, stitch.STAGE)
STAGE_NAMES = tuple(s.name for s in STAGES)
