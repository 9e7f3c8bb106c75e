"""`lptpipe resume`: rerun what failed, was interrupted or is stale in a work dir; nothing else."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lptpipe.pipeline.executors import RESUME_EXECUTOR_HELP, RESUME_RAY_ADDRESS_HELP, RETRIES_HELP, Executor
from lptpipe.pipeline.progress import PROGRESS_HELP, QUIET_HELP, VERBOSE_HELP, show_bars


def resume(
    work: Annotated[Path, typer.Option("--work", help="Work dir of an earlier `lptpipe run`.")],
    jobs: Annotated[
        int | None, typer.Option("--jobs", min=1, help="Scenes in parallel (default: as the run was started).")
    ] = None,
    threads: Annotated[
        int | None,
        typer.Option("--threads", min=1, help="torch, numba and BLAS threads per worker (default: as the run was "
                     "started; for a run without --threads, the CPUs this process may use divided by --jobs)."),
    ] = None,
    executor: Annotated[Executor | None, typer.Option("--executor", help=RESUME_EXECUTOR_HELP)] = None,
    ray_address: Annotated[str | None, typer.Option("--ray-address", help=RESUME_RAY_ADDRESS_HELP)] = None,
    retries: Annotated[int, typer.Option("--retries", min=0, help=RETRIES_HELP)] = 1,
    quiet: Annotated[bool, typer.Option("--quiet", help=QUIET_HELP)] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help=VERBOSE_HELP)] = False,
    progress: Annotated[bool | None, typer.Option("--progress/--no-progress", help=PROGRESS_HELP)] = None,
    from_stage: Annotated[
        str | None,
        typer.Option("--from", help="Rerun this stage and every stage after it in every scene, whatever their state "
                     "(e.g. outputs an older lptpipe wrote, without a recorded sha256, that you suspect damaged)."),
    ] = None,
) -> None:
    """Continue a run with the settings recorded in <work>/run.json.

    Stages that are done and current are skipped; those that failed, were killed, or whose inputs or
    parameters changed run again, with everything after them. An output whose file is gone or whose footer is
    damaged is rebuilt; one recorded damaged (its bytes changed: see `lptpipe status --verify`), or found
    damaged as a stage is about to read it, is rebuilt with every stage after it.
    """
    from lptpipe.inference.model_backend import check_checkpoint_fits
    from lptpipe.pipeline.run_config import load_settings
    from lptpipe.workdir import execute

    settings = load_settings(work)
    check_checkpoint_fits(settings.checkpoint, settings.params())
    result = execute(work, settings, jobs=jobs, threads=threads, from_stage=from_stage,
                     show_progress=show_bars(progress, quiet), executor=None if executor is None else str(executor),
                     ray_address=ray_address, retries=retries, verbose=verbose and not quiet)
    typer.echo(result.summary(), err=True)
    if not result.ok:
        raise typer.Exit(1)
