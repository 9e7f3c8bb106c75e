"""`lptpipe status`: a table of scenes by stages for a work dir."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def status(
    work: Annotated[Path, typer.Option("--work", help="Work dir of an earlier `lptpipe run`.")],
    fast: Annotated[
        bool, typer.Option("--fast", help="Read the manifests only; do not hash inputs to detect stale stages.")
    ] = False,
) -> None:
    """Show, per scene and stage: done, stale (inputs or parameters changed), failed, running, interrupted
    (a run was killed there), missing (never ran, or its output was deleted or damaged), unreadable (the
    scene's manifest cannot be read)."""
    from lptpipe.pipeline.run_config import load_settings
    from lptpipe.pipeline.status import render_status, work_status
    from lptpipe.workdir import pipeline_resources
    from lptpipe_stages import STAGES

    settings = load_settings(work)
    if fast:
        table = work_status(work, settings.scenes, STAGES)
    else:
        table = work_status(work, settings.scenes, STAGES, settings.params(), pipeline_resources(settings))
    typer.echo(render_status(table))
