"""A stage definition and the context its function receives.

A stage is a plain value: a name, a code version, the stages it reads, the section of
manifests/stages.toml it takes its parameters from, a function that lists its raw input files for a
scene, and the function that does the work. It writes exactly one Parquet file, to `ctx.output`
(a temporary name); the runner renames it to `<work>/<scene>/<name>.parquet` once the function
returned. No registry: a pipeline is an ordered list of stages given to the runner.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from lptpipe.errors import ConfigError

STAGE_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


class ProgressFn(Protocol):
    """`progress(iterable, total=None, desc=None)`: yields the items of `iterable`, showing progress or not."""

    def __call__(self, iterable: Iterable[Any], total: int | None = None, desc: str | None = None) -> Iterable[Any]:
        ...


# inputs(scene, params, resources) -> the raw files the stage reads for that scene, in a meaningful order.
InputsFn = Callable[[str, Mapping[str, Any], Any], Iterable[str | os.PathLike[str]]]

# check(params) raises ConfigError for a value the stage cannot run with.
CheckFn = Callable[[Mapping[str, Any]], None]


@dataclass
class StageContext:
    """What a stage function gets for one scene. It must write its output to `output` and nothing else."""

    scene: str
    scene_dir: Path  # <work>/<scene>
    params: Mapping[str, Any]  # the effective parameters of the stage's section (empty if it has none)
    upstream: Mapping[str, Path]  # upstream stage name -> its finished output file
    raw_inputs: tuple[Path, ...]  # what the stage's inputs function listed (already digested)
    output: Path  # temporary file in scene_dir; the runner renames it into place after success
    resources: Any  # opaque, passed through from the caller (e.g. the dataset reader)
    progress: ProgressFn  # a tqdm bar in-process, silent in worker processes
    notes: list[str] = field(default_factory=list)

    def note(self, message: str) -> None:
        """Something the user should hear about (e.g. track ids reused): kept in the manifest and the summary."""
        self.notes.append(message)

    def upstream_path(self, name: str) -> Path:
        """The output file of upstream stage `name`; a clear error if the stage did not declare it."""
        try:
            return self.upstream[name]
        except KeyError:
            declared = ", ".join(self.upstream) or "none"
            raise ConfigError(f"stage reads {name!r}, which is not among its declared upstream stages ({declared})")\
                from None


RunFn = Callable[[StageContext], None]


def output_file_name(stage_name: str) -> str:
    """The file a stage leaves in its scene's work dir."""
    return f"{stage_name}.parquet"


@dataclass(frozen=True)
class Stage:
    """One node of the pipeline graph.

    name: also the output file name, `<name>.parquet`. version: bump it whenever the function's output
    changes for the same inputs, so existing outputs become stale. params: the section of stages.toml
    the stage reads (None: no parameters). inputs: lists the raw files that enter the fingerprint by
    content (scans, tables, checkpoint); None: the stage reads only its upstream outputs. check: tests
    the stage's parameters before any scene runs, so that a value out of range stops the command at
    once rather than failing every scene after the stages before it have run.
    """

    name: str
    version: str
    run: RunFn
    upstream: Sequence[str] = ()
    params: str | None = None
    inputs: InputsFn | None = None
    check: CheckFn | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not STAGE_NAME.match(self.name):
            raise ConfigError(f"stage name {self.name!r} must be lower case letters, digits and '_'")
        if not isinstance(self.version, str) or not self.version:
            raise ConfigError(f"stage {self.name!r}: version must be a non-empty string")
        if not callable(self.run):
            raise ConfigError(f"stage {self.name!r}: run must be a function taking a StageContext")
        if self.inputs is not None and not callable(self.inputs):
            raise ConfigError(f"stage {self.name!r}: inputs must be a function (scene, params, resources)")
        if self.check is not None and not callable(self.check):
            raise ConfigError(f"stage {self.name!r}: check must be a function taking the stage's parameters")
        if isinstance(self.upstream, str):
            raise ConfigError(f"stage {self.name!r}: upstream must be a sequence of stage names, not a string")
        upstream = tuple(self.upstream)
        if self.name in upstream:
            raise ConfigError(f"stage {self.name!r} lists itself as upstream")
        if len(set(upstream)) != len(upstream):
            raise ConfigError(f"stage {self.name!r}: upstream {upstream} names a stage twice")
        object.__setattr__(self, "upstream", upstream)

    @property
    def output_name(self) -> str:
        return output_file_name(self.name)

    @property
    def temp_name(self) -> str:
        return output_file_name(self.name) + ".tmp"
