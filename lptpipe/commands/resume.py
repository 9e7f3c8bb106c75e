"""`lptpipe resume`: rerun what failed, was interrupted or is stale in a work dir; nothing else."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def resume(
    work: Annotated[Path, typer.Option("--work", help="Work dir of an earlier `lptpipe run`.")],
    jobs: Annotated[
        int | None, typer.Option("--jobs", min=1, help="Scenes in parallel (default: as the run was started).")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bars.")] = False,
) -> None:
    """Continue a run with the settings recorded in <work>/run.json.

    Stages that are done and current are skipped; those that failed, were killed, or whose inputs or
    parameters changed run again, with everything after them.
    """
    from lptpipe.inference.model_backend import check_checkpoint_fits
    from lptpipe.pipeline.run_config import load_settings
    from lptpipe.workdir import execute

    settings = load_settings(work)
    check_checkpoint_fits(settings.checkpoint, settings.params())
    result = execute(work, settings, jobs=jobs, show_progress=not quiet)
    typer.echo(result.summary(), err=True)
    if not result.ok:
        raise typer.Exit(1)
