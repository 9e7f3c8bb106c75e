"""<work>/run.json: the configuration a run was started with, so `resume --work W` needs nothing else.

save_run_config / load_run_config read and write the file; RunSettings is what `lptpipe run` records in it
(dataset, scenes, overrides, checkpoint, whether the dataset may lead out of its root through symbolic links, the
checkpoint's recommended settings it applies: with_recommended), read back by resume, status, submit and eval.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from lptpipe import __version__
from lptpipe.atomic import atomic_write_text
from lptpipe.data.dataset import Dataset, DatasetFormat, open_dataset, sensor_of
from lptpipe.errors import ConfigError
from lptpipe.overrides import apply_overrides
from lptpipe.paths import check_folder_target
from lptpipe.pipeline.errors import WorkFileError
from lptpipe.pipeline.executors import EXECUTORS, LOCAL
from lptpipe.pipeline.params import StageParams, load_stage_defaults
from lptpipe.pipeline.plan import check_stage_params
from lptpipe.pipeline.stage import Stage
from lptpipe.timestamps import utc_now

RUN_CONFIG_NAME = "run.json"
RUN_CONFIG_FORMAT = 1
# Where a run's settings come from, besides its overrides: the checkpoint's recommended settings, the stage defaults
# asked for (--method-defaults), or the stage defaults where nothing was recommended (the oracle, or a checkpoint
# that recommends nothing).
SETTINGS_SOURCES = ("checkpoint", "method-defaults", "none")


def _json_default(value: Any) -> Any:
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, tuple | set | frozenset):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def save_run_config(work_dir: str | Path, config: Mapping[str, Any]) -> Path:
    """Write <work>/run.json atomically (creating the work dir) and return its path."""
    work_dir = Path(work_dir)
    check_folder_target(work_dir, "--work")
    work_dir.mkdir(parents=True, exist_ok=True)
    data = {"format": RUN_CONFIG_FORMAT, "lptpipe_version": __version__, "saved": utc_now(), "config": dict(config)}
    try:
        text = json.dumps(data, indent=2, sort_keys=True, default=_json_default, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"run configuration cannot be recorded in {RUN_CONFIG_NAME}: {e}") from None
    path = work_dir / RUN_CONFIG_NAME
    atomic_write_text(path, text + "\n")
    return path


def load_run_config(work_dir: str | Path) -> dict[str, Any]:
    """The `config` saved by save_run_config; a clear error if W is not an lptpipe work dir."""
    check_folder_target(Path(work_dir), "--work")
    path = Path(work_dir) / RUN_CONFIG_NAME
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise WorkFileError(path, "not found: is this the work dir of an lptpipe run?") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise WorkFileError(path, f"not valid JSON ({e})") from None
    if not isinstance(data, dict) or data.get("format") != RUN_CONFIG_FORMAT or not isinstance(
        data.get("config"), dict
    ):
        raise WorkFileError(path, f"not an lptpipe run configuration of format {RUN_CONFIG_FORMAT}")
    return data["config"]


@dataclass(frozen=True)
class RunSettings:
    """What a run was asked: recorded in run.json, read back by resume, status, submit and eval."""

    dataroot: str
    version: str
    scenes: tuple[str, ...]
    overrides: tuple[str, ...] = ()
    checkpoint: str | None = None
    jobs: int = 1
    threads: int | None = None  # per worker; None: the CPUs divided by the workers (lptpipe.pipeline.threads)
    # Where the scenes ran (lptpipe.pipeline.executors) and the Ray cluster's address (None: a Ray started there):
    # resume runs them the same way unless told otherwise. A run.json from before they were recorded reads as local.
    executor: str = LOCAL
    ray_address: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    allow_symlinks_outside: bool = False  # `lptpipe run --allow-symlinks-outside`: NuScenesReader's option
    # The checkpoint's recommended settings the run applies before its overrides (with_recommended), and where the
    # run's settings come from (SETTINGS_SOURCES); a run.json from before they were recorded reads as none.
    recommended: tuple[str, ...] = ()
    settings_source: str = "none"
    # The dataset's layout (lptpipe.data.dataset.DatasetFormat); a run.json from before it was recorded is nuScenes.
    dataset_format: str = DatasetFormat.nuscenes.value

    def reader(self) -> Dataset:
        """The dataset of the run, opened as the run opened it."""
        return open_dataset(self.dataroot, self.dataset_format, self.version,
                            allow_symlinks_outside=self.allow_symlinks_outside)

    @property
    def sensor(self) -> str:
        return sensor_of(self.dataset_format)

    def to_json(self) -> dict[str, Any]:
        return {
            "dataroot": self.dataroot,
            "version": self.version,
            "scenes": list(self.scenes),
            "overrides": list(self.overrides),
            "checkpoint": self.checkpoint,
            "jobs": self.jobs,
            "threads": self.threads,
            "executor": self.executor,
            "ray_address": self.ray_address,
            "allow_symlinks_outside": self.allow_symlinks_outside,
            "recommended": list(self.recommended),
            "settings_source": self.settings_source,
            "format": self.dataset_format,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any], path: Path) -> RunSettings:
        try:
            settings = cls(
                dataroot=str(data["dataroot"]),
                version=str(data["version"]),
                scenes=tuple(data["scenes"]),
                overrides=tuple(data.get("overrides", ())),
                checkpoint=data.get("checkpoint"),
                jobs=int(data.get("jobs", 1)),
                threads=data.get("threads"),  # absent before lptpipe recorded it: automatic
                executor=data.get("executor", LOCAL),
                ray_address=data.get("ray_address"),
                allow_symlinks_outside=data.get("allow_symlinks_outside", False),
                recommended=tuple(data.get("recommended", ())),
                settings_source=data.get("settings_source", "none"),
                dataset_format=data.get("format", DatasetFormat.nuscenes.value),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise WorkFileError(path, f"run settings are incomplete or malformed ({e})") from None
        # A hand edit must not turn "scene-0061" into ten one-letter scenes.
        for name, value in (("scenes", data["scenes"]), ("overrides", data.get("overrides", [])),
                            ("recommended", data.get("recommended", []))):
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise WorkFileError(path, f"run settings: {name!r} must be a list of strings, got {value!r}")
        if settings.checkpoint is not None and not isinstance(settings.checkpoint, str):
            raise WorkFileError(path, f"run settings: 'checkpoint' must be a path or null, got {settings.checkpoint!r}")
        if settings.threads is not None and (
            isinstance(settings.threads, bool) or not isinstance(settings.threads, int) or settings.threads < 1
        ):
            raise WorkFileError(path, f"run settings: 'threads' must be a positive integer or null, got "
                                      f"{settings.threads!r}")
        if settings.executor not in EXECUTORS:
            raise WorkFileError(path, f"run settings: 'executor' must be one of {', '.join(EXECUTORS)}, got "
                                      f"{settings.executor!r}")
        if settings.ray_address is not None and not isinstance(settings.ray_address, str):
            raise WorkFileError(path, f"run settings: 'ray_address' must be a string or null, got "
                                      f"{settings.ray_address!r}")
        if not isinstance(settings.allow_symlinks_outside, bool):
            raise WorkFileError(path, f"run settings: 'allow_symlinks_outside' must be true or false, got "
                                      f"{settings.allow_symlinks_outside!r}")
        if settings.dataset_format not in set(DatasetFormat):
            raise WorkFileError(path, f"run settings: 'format' must be one of {', '.join(DatasetFormat)}, got "
                                      f"{settings.dataset_format!r}")
        if settings.settings_source not in SETTINGS_SOURCES:
            raise WorkFileError(path, f"run settings: 'settings_source' must be one of "
                                      f"{', '.join(SETTINGS_SOURCES)}, got {settings.settings_source!r}")
        if settings.recommended and settings.settings_source != "checkpoint":
            raise WorkFileError(path, f"run settings: 'recommended' holds settings but 'settings_source' is "
                                      f"{settings.settings_source!r}, not 'checkpoint'")
        return settings

    def params(self) -> StageParams:
        """The stage defaults (with the dataset sensor's: manifests/sensors.toml), then the recommended settings, then
        the overrides: a --set wins over all."""
        return apply_overrides(load_stage_defaults(sensor=self.sensor), [*self.recommended, *self.overrides])

    def checked_params(self, stages: Sequence[Stage]) -> StageParams:
        """params(), each section checked by its stage (ConfigError): what a new run must pass before it is
        recorded. status and submit read params() unchecked: a work dir made with infer.device = cuda is still
        listed and submitted on a machine without a GPU."""
        params = self.params()
        check_stage_params(stages, params)
        return params


def load_settings(work_dir: Path) -> RunSettings:
    return RunSettings.from_json(load_run_config(work_dir), Path(work_dir) / RUN_CONFIG_NAME)


def record_settings(work_dir: Path, settings: RunSettings, notes: list[str] | None = None) -> RunSettings:
    """Save the settings of a new run, merged with those of earlier runs in the same work dir.

    A work dir holds one dataset version and one configuration. Scenes accumulate (earlier ones first), so
    `resume` and `status` cover every scene the work dir holds; the stage parameters and the checkpoint are
    the new run's, for every scene (what this changes for the scenes the run does not cover goes to `notes`).
    Another data root is taken where it holds every scene of the work dir (a moved dataset: fingerprints hash
    contents, not paths, so only what differs reruns); another version is refused.
    """
    work_dir = Path(work_dir)
    if (work_dir / RUN_CONFIG_NAME).exists():
        old = load_settings(work_dir)
        if old.dataset_format != settings.dataset_format:
            raise ConfigError(
                f"{work_dir} holds a run of the {old.dataset_format} dataset {old.dataroot}; it cannot also hold the "
                f"{settings.dataset_format} dataset {settings.dataroot}: use another --work"
            )
        if old.version != settings.version:
            raise ConfigError(
                f"{work_dir} holds a run of {old.dataroot} ({old.version}); it cannot also hold "
                f"{settings.dataroot} ({settings.version}): use another --work"
            )
        if Path(old.dataroot).resolve() != Path(settings.dataroot).resolve():
            reader = settings.reader()
            absent = [s for s in old.scenes if s not in set(reader.scene_names)]
            if absent:
                raise ConfigError(
                    f"{work_dir} holds a run of {old.dataroot} ({old.version}); {settings.dataroot} lacks "
                    f"{len(absent)} of its scenes ({', '.join(absent[:5])}), so it is another dataset: use another "
                    f"--work"
                )
            if notes is not None:
                notes.append(f"{work_dir} now reads {settings.dataroot} instead of {old.dataroot}; stages rerun "
                             f"only where the files' content differs")
        others = [s for s in old.scenes if s not in set(settings.scenes)]
        if notes is not None and others:
            changed = settings_change(old, settings)
            if changed:
                shown = ", ".join(others[:5]) + (", ..." if len(others) > 5 else "")
                notes.append(
                    f"the settings of {work_dir} change for all its scenes ({changed}): the {len(others)} scene(s) "
                    f"this run does not cover ({shown}) keep their labels, now stale, until `lptpipe resume --work "
                    f"{work_dir}` reruns them with these settings (a work dir holds one configuration; use another "
                    f"--work to keep both)"
                )
        scenes = tuple(dict.fromkeys([*old.scenes, *settings.scenes]))
        settings = replace(settings, scenes=scenes)
    save_run_config(work_dir, settings.to_json())
    return settings


def settings_change(old: RunSettings, new: RunSettings) -> str:
    """What differs between two settings' effective stage parameters and checkpoints, in one line ('' if nothing)."""
    before, after = old.params(), new.params()
    changes = [
        f"{section}.{key}: {before.get(section, {}).get(key)!r} -> {after.get(section, {}).get(key)!r}"
        for section in sorted(set(before) | set(after))
        for key in sorted(set(before.get(section, {})) | set(after.get(section, {})))
        if before.get(section, {}).get(key) != after.get(section, {}).get(key)
    ]
    if old.checkpoint != new.checkpoint and "model" in (before["infer"]["backend"], after["infer"]["backend"]):
        shipped = "the shipped model"
        changes.append(f"checkpoint: {old.checkpoint or shipped} -> {new.checkpoint or shipped}")
    return ", ".join(changes)


def with_recommended(settings: RunSettings, stages: Sequence[Stage], method_defaults: bool = False) -> RunSettings:
    """A new run's `settings` with the settings it runs by recorded: for the model backend, the checkpoint's
    recommended settings (lptpipe.model.checkpoint.read_recommended_settings), unless `method_defaults` asks for
    the stage defaults; for the oracle none, whatever is asked (a recommendation is for a network). ConfigError,
    naming the checkpoint, where its recommendation is malformed, names what a checkpoint may not set, or fails a
    stage's check."""
    from lptpipe.inference.model_backend import resolve_checkpoint
    from lptpipe.model.checkpoint import read_recommended_settings

    defaults = load_stage_defaults(sensor=settings.sensor)
    # The backend is the user's: a checkpoint may not recommend one (NOT_RECOMMENDABLE).
    backend = apply_overrides(defaults, list(settings.overrides))["infer"]["backend"]
    asked = "method-defaults" if method_defaults else "none"
    if backend != "model" or method_defaults:
        return replace(settings, recommended=(), settings_source=asked)
    checkpoint = resolve_checkpoint(settings.checkpoint)
    recommendation = read_recommended_settings(checkpoint, defaults)
    if recommendation is None:
        return replace(settings, recommended=(), settings_source="none")
    try:
        check_stage_params(stages, apply_overrides(defaults, list(recommendation.settings)))
    except ConfigError as e:
        raise ConfigError(f"{checkpoint}: its recommended settings fail a stage's check: {e}") from None
    return replace(settings, recommended=recommendation.settings, settings_source="checkpoint")


def settings_line(settings: RunSettings) -> str | None:
    """One line on where a model run's settings come from, for `lptpipe run` and `demo` to print; None for the
    oracle, which no recommendation concerns."""
    from lptpipe.overrides import split_override

    if settings.params()["infer"]["backend"] != "model":
        return None
    if settings.settings_source == "method-defaults":
        return ("settings: the method's defaults (manifests/stages.toml), as --method-defaults asks, not the "
                "checkpoint's recommended ones")
    if settings.settings_source != "checkpoint":
        return "settings: the method's defaults (manifests/stages.toml): the checkpoint recommends none"

    def key(text: str) -> str:
        section, keys, _ = split_override(text)
        return ".".join([section, *keys])

    own = {key(text) for text in settings.overrides}
    replaced = [key(text) for text in settings.recommended if key(text) in own]
    line = f"settings: the checkpoint's recommended ({', '.join(settings.recommended)})"
    if replaced:
        line += f", but your --set for {', '.join(replaced)}"
    return line + "; --method-defaults for the method's defaults (manifests/stages.toml)"
