"""Errors that lptpipe reports to its user as one clear line, never as a bare traceback."""

from __future__ import annotations

from pathlib import Path


class LptpipeError(Exception):
    """Base of every error the command line prints as a message instead of a traceback."""


class DatasetError(LptpipeError):
    """A dataset file is missing or malformed. The message names the file and the problem."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class ConfigError(LptpipeError):
    """A manifest, parameter override or checkpoint does not fit what lptpipe expects."""
