"""`lptpipe eval`: score a submission folder on a split, with the official devkit's metrics."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lptpipe.errors import LptpipeError

_DATA_HELP = "nuScenes dataset root (holds <version>/ tables and panoptic/<version>/ ground truth)."
_VERSION_HELP = "Dataset version: v1.0-trainval or v1.0-mini (v1.0-test has no ground truth)."
_SPLIT_HELP = "Official split to score: val, mini_val, train, ... Every keyframe of every scene is scored."
_RESULTS_HELP = "Results folder: panoptic/<split>/<token>_panoptic.npz and <split>/submission.json."
_TASK_HELP = ("tracking or segmentation. The task scored is the one submission.json names, as in the devkit "
              "and on the server; give --task to insist on one: a submission.json naming another is then an error.")
_MIN_POINTS_HELP = ("Instances with fewer points are no FP/FN in PQ (and need more than this many for LSTQ and TQ). "
                    "15, the devkit's default and the challenge's value.")
_OUT_HELP = "Where to write the metrics JSON (the devkit's <task>-result.json structure)."
_PROGRESS_HELP = "Show a progress bar on stderr."


class InvalidSubmissionError(LptpipeError):
    """The submission cannot be scored; the message lists every problem the validator found."""

    def __init__(self, results: Path, problems: list) -> None:
        self.problems = problems
        files = len({p.path for p in problems})
        lines = [f"submission in {results} cannot be scored: {len(problems)} problem(s) in {files} file(s)"]
        for p in problems:
            try:
                shown = p.path.relative_to(results)
            except ValueError:
                shown = p.path
            lines.append(f"  {shown}: {p.message}")
        super().__init__("\n".join(lines))


def eval_command(
    data: Annotated[Path, typer.Option("--data", help=_DATA_HELP)],
    results: Annotated[Path, typer.Option("--results", help=_RESULTS_HELP)],
    out: Annotated[Path, typer.Option("--out", help=_OUT_HELP)],
    version: Annotated[str, typer.Option("--version", help=_VERSION_HELP)] = "v1.0-trainval",
    split: Annotated[str, typer.Option("--split", help=_SPLIT_HELP)] = "val",
    task: Annotated[str | None, typer.Option("--task", help=_TASK_HELP)] = None,
    min_inst_points: Annotated[int, typer.Option("--min-inst-points", min=0, help=_MIN_POINTS_HELP)] = 15,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help=_PROGRESS_HELP)] = True,
) -> None:
    """Score a Panoptic nuScenes submission exactly as the official devkit does, and faster.

    The numbers and the JSON layout are those of nuscenes-devkit 1.2.0
    (python -m nuscenes.eval.panoptic.evaluate): "segmentation" with PQ, SQ,
    RQ, mIoU, PQ-dagger and per-class PQ/SQ/RQ/IoU, and for tracking also
    "tracking" with PAT, PQ, TQ, PTQ, sPTQ, LSTQ, S_assoc, MOTSA, sMOTSA,
    MOTSP, PTQ-dagger and per-class PTQ/sPTQ/IoU. The submission is first
    checked as a whole (`lptpipe validate-submission`); if anything is wrong,
    every problem is listed and nothing is scored (exit 2). Writes --out and
    prints a per-class table in percent.
    """
    import json

    from lptpipe.data.nuscenes import NuScenesReader
    from lptpipe.evaluation.evaluate import evaluate
    from lptpipe.evaluation.sources import SubmissionFolder
    from lptpipe.evaluation.table import render_table
    from lptpipe.submission.layout import check_task, submission_json_path
    from lptpipe.submission.validator import validate_submission

    if task is not None:
        check_task(task)
    reader = NuScenesReader(data, version)
    problems = validate_submission(results, reader, split, task=task)
    if problems:
        raise InvalidSubmissionError(results, problems)
    # The validator has checked that submission.json exists and names a valid task.
    with open(submission_json_path(results, split)) as f:
        scored_task = json.load(f)["meta"]["task"]

    metrics = evaluate(reader, split, SubmissionFolder(results, split), task=scored_task,
                       min_inst_points=min_inst_points, progress=progress)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    with open(tmp, "w") as f:
        json.dump(metrics, f, indent=2)
    tmp.replace(out)
    typer.echo(render_table(metrics, title=f"Panoptic nuScenes {scored_task}, {version} {split}, "
                                          f"min_inst_points {min_inst_points}: {results}"))
    typer.echo(f"metrics written to {out}")
