"""The `lptpipe` command line.

Each command's body lives in `lptpipe/commands/<name>.py`; this module only assembles them, and
turns lptpipe's own errors, and a file system's (read-only, full), into one clear message and a non-zero exit
code.
Command modules import heavy libraries (torch, numba code) inside their functions, so that
`lptpipe --help` stays fast.
"""

from __future__ import annotations

import inspect
import os
import sys

import typer

from lptpipe.atomic import describe_os_error
from lptpipe.errors import LptpipeError

app = typer.Typer(
    name="lptpipe",
    help="EfficientLPT LiDAR panoptic tracking over whole nuScenes sequences, as an offline batch pipeline.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)


def _paragraphs(doc: str | None) -> str:
    """A docstring as --help shows it best: the lines of each paragraph joined, paragraphs kept apart."""
    text = inspect.cleandoc(doc or "")
    return "\n\n".join(" ".join(p.split()) for p in text.split("\n\n"))


def _register(name: str, command: object) -> None:
    app.command(name, help=_paragraphs(command.__doc__))(command)


# Commands, one module each (lptpipe/commands/<name>.py), registered in the order --help lists them.
from lptpipe.commands import average as _average  # noqa: E402
from lptpipe.commands import demo as _demo  # noqa: E402
from lptpipe.commands import eval as _eval  # noqa: E402
from lptpipe.commands import render as _render  # noqa: E402
from lptpipe.commands import resume as _resume  # noqa: E402
from lptpipe.commands import run as _run  # noqa: E402
from lptpipe.commands import status as _status  # noqa: E402
from lptpipe.commands import submit as _submit  # noqa: E402
from lptpipe.commands import synth as _synth  # noqa: E402
from lptpipe.commands import train as _train  # noqa: E402
from lptpipe.commands import validate_submission as _validate_submission  # noqa: E402
from lptpipe.commands import view as _view  # noqa: E402

_register("demo", _demo.demo)
_register("run", _run.run)
_register("resume", _resume.resume)
_register("status", _status.status)
_register("submit", _submit.submit)
_register("validate-submission", _validate_submission.validate_submission)
_register("eval", _eval.eval_command)
_register("render", _render.render)
_register("view", _view.view)
_register("synth", _synth.synth)
_register("train", _train.train)
_register("average", _average.average)


def main() -> None:
    try:
        app()
    except LptpipeError as e:
        _tell_the_launcher(e)
        typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
        sys.exit(2)
    except OSError as e:
        # A folder made read-only, a full disk, a quota: the file and the cause, as lptpipe's own errors say them.
        _tell_the_launcher(describe_os_error(e))
        typer.secho(f"error: {describe_os_error(e)}", fg=typer.colors.RED, err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        _say_interrupted()
        sys.exit(130)
    except SystemExit as e:
        # typer turns Ctrl-C into a silent exit 130 (an Exit raised from the KeyboardInterrupt).
        if e.code == 130 and isinstance(getattr(e.__context__, "__cause__", None), KeyboardInterrupt):
            _say_interrupted()
        raise


def _tell_the_launcher(error: object) -> None:
    # A rank of a distributed training: torch's elastic launcher reports this message for it (lptpipe train --nproc).
    if "TORCHELASTIC_ERROR_FILE" in os.environ:
        from lptpipe.training.distributed import record_failure

        record_failure(error)


def _say_interrupted() -> None:
    # Every output is renamed into place when complete, so what finished is kept and nothing is half written.
    typer.secho("interrupted: what had finished is kept; `lptpipe resume --work W` continues a run, "
                "`lptpipe train ... --resume` a training", fg=typer.colors.RED, err=True)


if __name__ == "__main__":
    main()
