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
    verify: Annotated[
        bool,
        typer.Option("--verify", help="Read every output whole and compare its sha256 with the one its manifest "
                     "recorded; what differs is recorded as damaged, for `lptpipe resume` to redo."),
    ] = False,
) -> None:
    """Show, per scene and stage: done, stale (inputs or parameters changed), failed, running, interrupted
    (a run was killed there), missing (never ran, or its output was deleted or its footer damaged), damaged (its
    bytes changed since its stage wrote them: found by --verify, or by a run, submit or eval reading it),
    unreadable (the scene's manifest, or an output, cannot be read).

    Without --verify no output is read beyond its footer, so a changed byte inside one shows as done.

    Exits 0 when every stage of every scene is done (and current), 1 otherwise: stale, failed, missing, damaged,
    running, interrupted or unreadable, so that a script can test `lptpipe status --work W` before a submit.
    With --fast a stale stage cannot be told, and counts as done.
    """
    from lptpipe.pipeline.run_config import load_settings
    from lptpipe.pipeline.status import record_found_damage, render_status, work_status
    from lptpipe.workdir import pipeline_resources
    from lptpipe_stages import STAGE_NAMES, STAGES

    settings = load_settings(work)
    verified = STAGE_NAMES if verify else ()
    if fast:
        table = work_status(work, settings.scenes, STAGES, verify=verified)
    else:
        table = work_status(work, settings.scenes, STAGES, settings.params(), pipeline_resources(settings),
                            verify=verified)
    typer.echo(render_status(table))
    held = record_found_damage(table) if verify else []
    if held:
        typer.echo(f"not recorded as damaged in the manifests of {', '.join(held)}: another run holds the scene (it "
                   "checks each output before reading it) or its folder cannot be written", err=True)
    if not table.complete:
        raise typer.Exit(1)
