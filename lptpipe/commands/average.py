"""`lptpipe average`: one checkpoint whose weights are the mean of several trained ones (a model soup)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def average(
    checkpoints: Annotated[
        list[Path],
        typer.Argument(help="Two or more lptpipe checkpoints (.safetensors) of the same config and normalisation."),
    ],
    out: Annotated[Path, typer.Option("--out", help="The averaged checkpoint to write (.safetensors).")],
    force: Annotated[bool, typer.Option("--force", help="Replace --out if it exists.")] = False,
) -> None:
    """Average the weights of trained checkpoints into one, for `lptpipe run --checkpoint`.

    Runs that start from the same model and train on by the same schedule (e.g. several `lptpipe train
    --init-from` cycles from one checkpoint, with different --seed) end near each other, and the mean of their
    weights is often better than any one of them. Every floating tensor, BatchNorm statistics included, is the
    members' mean. Each checkpoint may be given once (by content). The checkpoint records its members' file
    names and sha256 digests.
    """
    from lptpipe.errors import ConfigError
    from lptpipe.paths import check_file_target
    from lptpipe.training.averaging import write_average

    check_file_target(out, "--out", "the checkpoint file to write (.safetensors)")
    if out.exists() and not force:
        raise ConfigError(f"{out}: already exists; pass --force to replace it")
    if out.resolve() in {p.resolve() for p in checkpoints}:
        raise ConfigError(f"{out}: is one of the checkpoints to average; write the average to another file")
    write_average(checkpoints, out)
    typer.echo(f"wrote {out}: the mean of {len(checkpoints)} checkpoints")
