"""The ordered stage list as a graph: validation, and which stages a run considers or forces."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from lptpipe.errors import ConfigError
from lptpipe.pipeline.stage import Stage


@dataclass(frozen=True)
class Selection:
    """Which stages a run looks at (`considered`, in graph order) and which it reruns even if up to date."""

    considered: tuple[str, ...]
    forced: frozenset[str]
    only: str | None = None  # only_stage mode: upstream must already be done and current


class StageGraph:
    """An explicit, ordered list of stages; every stage's upstream must come earlier in the list."""

    def __init__(self, stages: Sequence[Stage]) -> None:
        if not stages:
            raise ConfigError("the pipeline has no stages")
        seen: dict[str, Stage] = {}
        for stage in stages:
            if not isinstance(stage, Stage):
                raise ConfigError(f"pipeline entry {stage!r} is not a Stage")
            if stage.name in seen:
                raise ConfigError(f"two stages are named {stage.name!r}")
            for up in stage.upstream:
                if up not in seen:
                    where = "later in the list" if any(s.name == up for s in stages) else "not in the pipeline"
                    raise ConfigError(f"stage {stage.name!r} reads {up!r}, which is {where}; list stages in run order")
            seen[stage.name] = stage
        self.stages: tuple[Stage, ...] = tuple(stages)
        self._by_name = seen

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.stages)

    def __getitem__(self, name: str) -> Stage:
        return self._by_name[name]

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def check_name(self, name: str, option: str) -> None:
        if name not in self._by_name:
            raise ConfigError(f"{option}: unknown stage {name!r}; the stages are {', '.join(self.names)}")

    def downstream_of(self, name: str) -> frozenset[str]:
        """`name` and every stage that reads it, directly or not."""
        reached = {name}
        for stage in self.stages:
            if any(up in reached for up in stage.upstream):
                reached.add(stage.name)
        return frozenset(reached)

    def select(self, from_stage: str | None = None, only_stage: str | None = None) -> Selection:
        """Normal run: all stages, none forced. from_stage: it and its downstream rerun even if up to date,
        the stages before it run only if stale. only_stage: just that one, rerun."""
        if from_stage is not None and only_stage is not None:
            raise ConfigError("--from and --only exclude each other; give one")
        if only_stage is not None:
            self.check_name(only_stage, "--only")
            return Selection(considered=(only_stage,), forced=frozenset({only_stage}), only=only_stage)
        if from_stage is not None:
            self.check_name(from_stage, "--from")
            return Selection(considered=self.names, forced=self.downstream_of(from_stage))
        return Selection(considered=self.names, forced=frozenset())
