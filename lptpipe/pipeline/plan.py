"""Planning one scene: the effective parameters, raw inputs and fingerprint of every stage.

Planning reads no work files; it depends only on the stage list, the parameters and the raw input
contents, so the runner and the status view compute the same fingerprints. The runner plans in the
parent process, so one DigestCache serves all scenes (a table shared by every scene is hashed once).
"""

from __future__ import annotations

import os
import traceback
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lptpipe.errors import ConfigError, LptpipeError
from lptpipe.pipeline.errors import describe_error
from lptpipe.pipeline.fingerprint import DigestCache, inputs_digest, stage_fingerprint
from lptpipe.pipeline.graph import StageGraph
from lptpipe.pipeline.stage import Stage


@dataclass(frozen=True)
class StagePlan:
    """What a stage would be for one scene. `fingerprint` is None when it could not be planned:
    `error` says why for the stage itself, `blocked_by` names the upstream stage that failed."""

    stage: str
    fingerprint: str | None
    params: dict[str, Any] = field(default_factory=dict)
    upstream: dict[str, str] = field(default_factory=dict)  # upstream name -> fingerprint
    inputs_digest: str | None = None
    raw_inputs: tuple[Path, ...] = ()
    error: str | None = None
    traceback: str | None = None
    blocked_by: str | None = None


@dataclass(frozen=True)
class ScenePlan:
    scene: str
    stages: tuple[StagePlan, ...]

    def __getitem__(self, name: str) -> StagePlan:
        for plan in self.stages:
            if plan.stage == name:
                return plan
        raise KeyError(name)


def stage_params(stage: Stage, params: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The effective parameters one stage reads (a copy), or {} for a stage without a section."""
    if stage.params is None:
        return {}
    if stage.params not in params:
        raise ConfigError(f"stage {stage.name!r} reads parameter section [{stage.params}], which "
                          f"stages.toml does not have (sections: {', '.join(sorted(params))})")
    return dict(params[stage.params])


def check_param_sections(graph: StageGraph, params: Mapping[str, Mapping[str, Any]]) -> None:
    for stage in graph.stages:
        stage_params(stage, params)


def check_stage_params(stages: Iterable[Stage], params: Mapping[str, Mapping[str, Any]]) -> None:
    """Each stage's own check of its effective parameters (ConfigError naming the parameter)."""
    for stage in stages:
        if stage.check is not None:
            stage.check(stage_params(stage, params))


def input_paths(listed: Iterable[Any], stage: str) -> tuple[Path, ...]:
    """The paths an inputs function returned, checked to be path-like."""
    if isinstance(listed, str | os.PathLike):
        raise ConfigError(f"stage {stage!r}: inputs() must return a list of paths, not one path")
    paths = []
    for item in listed:
        if not isinstance(item, str | os.PathLike):
            raise ConfigError(f"stage {stage!r}: inputs() returned {item!r}, which is not a path")
        paths.append(Path(item))
    return tuple(paths)


def plan_scene(
    graph: StageGraph,
    params: Mapping[str, Mapping[str, Any]],
    scene: str,
    resources: Any,
    digests: DigestCache,
) -> ScenePlan:
    """Fingerprint every stage of `scene`. A stage whose inputs cannot be listed or read is planned
    with its error (the scene fails at that stage); its downstream stages are blocked."""
    plans: dict[str, StagePlan] = {}
    for stage in graph.stages:
        own = stage_params(stage, params)
        broken = next((up for up in stage.upstream if plans[up].fingerprint is None), None)
        if broken is not None:
            plans[stage.name] = StagePlan(stage.name, None, own, blocked_by=broken)
            continue
        upstream = {up: plans[up].fingerprint for up in stage.upstream}
        try:
            listed = input_paths(stage.inputs(scene, own, resources), stage.name) if stage.inputs else ()
            digest = inputs_digest([digests.digest(p) for p in listed])
        except Exception as e:
            # A DatasetError names the file and the problem; only other errors need their traceback.
            tb = None if isinstance(e, LptpipeError) else traceback.format_exc()
            plans[stage.name] = StagePlan(stage.name, None, own, upstream, error=describe_error(e), traceback=tb)
            continue
        fingerprint = stage_fingerprint(stage.name, stage.version, own, upstream, digest)
        plans[stage.name] = StagePlan(stage.name, fingerprint, own, upstream, digest, listed)
    return ScenePlan(scene, tuple(plans[s.name] for s in graph.stages))
