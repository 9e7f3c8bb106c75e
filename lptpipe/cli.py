"""The `lptpipe` command line.

Each command's body lives in `lptpipe/commands/<name>.py`; this module only assembles them, and
turns lptpipe's own errors into one clear message and a non-zero exit code.
Command modules import heavy libraries (torch, numba code) inside their functions, so that
`lptpipe --help` stays fast.
"""

from __future__ import annotations

import sys

import typer

from lptpipe.errors import LptpipeError

app = typer.Typer(
    name="lptpipe",
    help="EfficientLPT LiDAR panoptic tracking over whole nuScenes sequences, as an offline batch pipeline.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Commands, one module each (lptpipe/commands/<name>.py), registered in the order --help lists them.


def main() -> None:
    try:
        app()
    except LptpipeError as e:
        typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
