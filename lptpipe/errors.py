"""Errors that lptpipe reports to its user as one clear line, never as a bare traceback."""

from __future__ import annotations

from pathlib import Path


class LptpipeError(Exception):
    """Base of every error the command line prints as a message instead of a traceback."""


class PathError(LptpipeError):
    """A problem with one file or folder: the message is "<path>: <problem>"."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class DatasetError(PathError):
    """A dataset file is missing or malformed."""


class ConfigError(LptpipeError):
    """A manifest, parameter override or checkpoint does not fit what lptpipe expects."""
