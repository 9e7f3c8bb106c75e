"""Errors of the stage runner. Each is an LptpipeError, so the command line prints it as one line."""

from __future__ import annotations

from lptpipe.errors import LptpipeError, PathError


class WorkFileError(PathError):
    """A file under the work dir (manifest, run.json, stage output) is missing or not as lptpipe wrote it."""


class SchemaMismatchError(WorkFileError):
    """A Parquet file's columns are not the ones its reader expects."""


class SceneLockedError(LptpipeError):
    """Another lptpipe process holds the lock of a scene's work dir."""


class StageOutputError(LptpipeError):
    """A stage returned without writing the one Parquet file it owes the runner."""


def describe_error(error: BaseException) -> str:
    """The one-line message a user sees: lptpipe's own errors as they are, others prefixed by their type."""
    if isinstance(error, LptpipeError):
        return str(error)
    text = str(error)
    return f"{type(error).__name__}: {text}" if text else type(error).__name__
