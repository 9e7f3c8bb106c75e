"""Training recipes: every run and average that makes a model, in one TOML file, for `lptpipe train --recipe`.

A recipe is a first run of a model configuration's protocol, then cycles (each a run started from the model
before it, as `lptpipe train --init-from`, with its own schedule, seed and overrides), then rounds: sibling runs
from the model before the round whose weights are averaged (`lptpipe average`), the model before the round among
them where the round has base = true. The last model is the recipe's. manifests/recipes/ holds the named ones.

    config = "efficientlpt-lite"   # the model configuration (as --config: a name, or a .toml path relative to
                                   # the recipe); its protocol is its table in manifests/training.toml
    sets = [...]                   # optional: --set overrides of every run, before the run's own
    [first]                        # optional, and so is each of its fields (default: the protocol's)
    iterations = 2500
    batch_size = 4                 # the batch of every run of the recipe
    lr_steps = [1600, 2200]
    seed = 0
    sets = [...]                   # optional in every run: the run's own --set overrides
    [[cycles]]                     # each: iterations, lr_steps and seed required
    iterations = 1800
    lr_steps = [1150, 1580]
    seed = 1
    [[rounds]]
    base = true                    # required
    [[rounds.siblings]]            # one or more, each like a cycle
    [recommended]                  # optional: the test-time settings the final model recommends (its checkpoint's
    settings = [...]               # recommended_settings, which `lptpipe run` applies unless --method-defaults),
    chosen_on = "..."              # --set strings of the stages, and where they were chosen

Errors name the file and the field, tables of an array counted from 1 (cycles[2].seed: the second cycle's).
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lptpipe.config_files import config_dir, load_config_file
from lptpipe.errors import ConfigError
from lptpipe.training.resolve import TrainOptions
from lptpipe.training.run_dir import FINAL_MODEL

RECIPES_FOLDER = "recipes"
RECIPE_COPY = "recipe.toml"  # in the recipe's output folder: the recipe it ran
RECIPE_KEYS = ("config", "sets", "first", "cycles", "rounds", "recommended")
RECOMMENDED_KEYS = ("settings", "chosen_on")
FIRST_KEYS = ("iterations", "batch_size", "lr_steps", "seed", "sets")
CYCLE_KEYS = ("iterations", "lr_steps", "seed", "sets")
CYCLE_REQUIRED = ("iterations", "lr_steps", "seed")
ROUND_KEYS = ("base", "siblings")


@dataclass(frozen=True)
class Run:
    """One training run of a recipe; None: the protocol's value."""

    iterations: int | None
    lr_steps: tuple[int, ...] | None
    seed: int | None
    sets: tuple[str, ...] = ()
    batch_size: int | None = None  # the first run's only: the batch of every run


@dataclass(frozen=True)
class Round:
    """Sibling runs from the model before the round; the round's model is the mean of their weights (and of the
    model before the round, where base), or the one sibling's where it is alone."""

    base: bool
    siblings: tuple[Run, ...]


@dataclass(frozen=True)
class Recipe:
    source: Path = field(compare=False)  # where it was read; equal recipes may be in different files
    text: str = field(compare=False, repr=False)  # the file as read, for the copy in the output folder
    config: str
    sets: tuple[str, ...]
    first: Run
    cycles: tuple[Run, ...]
    rounds: tuple[Round, ...]
    # Stamped on the final model only; no run trains differently, so a folder the recipe trained before they were
    # added or changed is the same recipe's, and a second command restamps its model without training anything.
    recommended: tuple[str, ...] = field(default=(), compare=False)
    recommended_chosen_on: str = field(default="", compare=False)


@dataclass(frozen=True)
class TrainingStep:
    """A run to train in its folder, from the model of the step `start_from` (None: a fresh network)."""

    folder: str
    run: Run
    start_from: str | None
    batch_size: int | None
    overrides: tuple[str, ...]  # every --set of the run, in order


@dataclass(frozen=True)
class MeanStep:
    """The mean of the models of the steps `members` (`lptpipe average`)."""

    folder: str
    members: tuple[str, ...]


Step = TrainingStep | MeanStep


def recipe_path(name_or_path: str) -> Path:
    """A recipe by its name under manifests/recipes (e.g. "efficientlpt-lite-shipped") or its .toml path."""
    if name_or_path.endswith(".toml") or "/" in name_or_path or "\\" in name_or_path:
        path = Path(name_or_path)
        if not path.is_file():
            raise ConfigError(f"{path}: recipe file not found")
        return path
    path = config_dir() / RECIPES_FOLDER / f"{name_or_path}.toml"
    if not path.is_file():
        known = sorted(p.stem for p in (config_dir() / RECIPES_FOLDER).glob("*.toml"))
        raise ConfigError(f"unknown recipe {name_or_path!r}; the named ones are {', '.join(known) or 'none'} "
                          "(or give a path to a .toml file)")
    return path


def load_recipe(path: Path) -> Recipe:
    """The recipe in `path`, every field checked; ConfigError naming the file and the field."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        data = tomllib.loads(text)
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: unreadable recipe ({e})") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from e
    try:
        return _recipe(path, text, data)
    except _FieldError as e:
        raise ConfigError(f"{path}: {e.field}: {e.problem}") from None


class _FieldError(Exception):
    def __init__(self, name: str, problem: str) -> None:
        super().__init__(f"{name}: {problem}")
        self.field, self.problem = name, problem


def _recipe(path: Path, text: str, data: Mapping[str, Any]) -> Recipe:
    _check_keys(data, RECIPE_KEYS, (), "the recipe", "")
    if "config" not in data:
        raise _FieldError("config", "missing: the model configuration to train (e.g. config = \"efficientlpt-lite\")")
    config = data["config"]
    if not isinstance(config, str) or not config:
        raise _FieldError("config", f"must be the name or path of a model configuration, got {config!r}")
    first = _table(data.get("first", {}), "first")
    _check_keys(first, FIRST_KEYS, (), "[first]", "first.")
    rounds = []
    for number, table in enumerate(_tables(data.get("rounds", []), "rounds"), start=1):
        name = f"rounds[{number}]"
        _check_keys(table, ROUND_KEYS, ROUND_KEYS, "a round", f"{name}.")
        if not isinstance(table["base"], bool):
            raise _FieldError(f"{name}.base", f"must be true or false, got {table['base']!r}")
        siblings = _tables(table["siblings"], f"{name}.siblings")
        if not siblings:
            raise _FieldError(f"{name}.siblings", "a round needs at least one sibling (base alone is the model "
                                                  "before it)")
        rounds.append(Round(table["base"], tuple(_cycle(s, f"{name}.siblings[{i}]")
                                                 for i, s in enumerate(siblings, start=1))))
    recommended = _table(data.get("recommended", {}), "recommended")
    _check_keys(recommended, RECOMMENDED_KEYS, (), "[recommended]", "recommended.")
    settings = _sets(recommended.get("settings", []), "recommended.settings")
    chosen_on = recommended.get("chosen_on", "")
    if not isinstance(chosen_on, str) or (settings and not chosen_on.strip()):
        raise _FieldError("recommended.chosen_on", f"must say where the settings were chosen (which worlds), got "
                                                   f"{chosen_on!r}")
    return Recipe(
        source=path,
        text=text,
        config=config,
        sets=_sets(data.get("sets", []), "sets"),
        first=_run(first, "first", batch_size=_optional_int(first, "batch_size", "first.", 1)),
        cycles=tuple(_cycle(t, f"cycles[{i}]") for i, t in enumerate(_tables(data.get("cycles", []), "cycles"),
                                                                       start=1)),
        rounds=tuple(rounds),
        recommended=settings,
        recommended_chosen_on=chosen_on,
    )


def _check_keys(table: Mapping[str, Any], known: tuple[str, ...], required: tuple[str, ...], what: str,
                prefix: str) -> None:
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise _FieldError(f"{prefix}{unknown[0]}", f"unknown key ({what} has {', '.join(known)})")
    missing = [key for key in required if key not in table]
    if missing:
        raise _FieldError(f"{prefix}{missing[0]}", f"missing ({what} needs {', '.join(required)})")


def _table(value: Any, name: str) -> Mapping[str, Any]:
    if not isinstance(value, dict):
        raise _FieldError(name, f"must be a table, got {value!r}")
    return value


def _tables(value: Any, name: str) -> list[Mapping[str, Any]]:
    if not isinstance(value, list) or not all(isinstance(t, dict) for t in value):
        raise _FieldError(name, f"must be an array of tables ([[{name.split('[')[0]}]]), got {value!r}")
    return value


def _cycle(table: Mapping[str, Any], name: str) -> Run:
    _check_keys(table, CYCLE_KEYS, CYCLE_REQUIRED, "a cycle or sibling", f"{name}.")
    return _run(table, name)


def _run(table: Mapping[str, Any], name: str, batch_size: int | None = None) -> Run:
    prefix = f"{name}."
    lr_steps = table.get("lr_steps")
    if lr_steps is not None:
        if not isinstance(lr_steps, list) or not all(_is_int(s) and s >= 1 for s in lr_steps):
            raise _FieldError(f"{prefix}lr_steps", f"must be a list of positive integers, got {lr_steps!r}")
        lr_steps = tuple(lr_steps)
    return Run(
        iterations=_optional_int(table, "iterations", prefix, 1),
        lr_steps=lr_steps,
        seed=_optional_int(table, "seed", prefix, 0),
        sets=_sets(table.get("sets", []), f"{prefix}sets"),
        batch_size=batch_size,
    )


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _optional_int(table: Mapping[str, Any], key: str, prefix: str, least: int) -> int | None:
    value = table.get(key)
    if value is not None and not (_is_int(value) and value >= least):
        kind = "a positive integer" if least == 1 else "a non-negative integer"
        raise _FieldError(f"{prefix}{key}", f"must be {kind}, got {value!r}")
    return value


def _sets(value: Any, name: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(s, str) and "=" in s for s in value):
        raise _FieldError(name, f"must be a list of \"KEY=VALUE\" strings (as --set takes), got {value!r}")
    return tuple(value)


def plan(recipe: Recipe) -> tuple[Step, ...]:
    """The steps of the recipe in order, each in its folder: NN-first, NN-cycleK (K counting the first run as
    cycle 1), NN-roundR-siblingS and NN-roundR-mean, NN the step's place among the first run, cycles and rounds.
    """
    width = max(2, len(str(1 + len(recipe.cycles) + len(recipe.rounds))))
    batch = recipe.first.batch_size

    def training(folder: str, run: Run, start_from: str | None) -> TrainingStep:
        lr_steps = () if run.lr_steps is None else (f"training.lr_steps=[{','.join(map(str, run.lr_steps))}]",)
        return TrainingStep(folder, run, start_from, batch, (*recipe.sets, *lr_steps, *run.sets))

    steps: list[Step] = [training(f"{1:0{width}d}-first", recipe.first, None)]
    model = steps[0].folder
    for place, run in enumerate(recipe.cycles, start=2):
        steps.append(training(f"{place:0{width}d}-cycle{place}", run, model))
        model = steps[-1].folder
    for number, round_ in enumerate(recipe.rounds, start=1):
        prefix = f"{1 + len(recipe.cycles) + number:0{width}d}-round{number}"
        siblings = [training(f"{prefix}-sibling{s}", run, model) for s, run in enumerate(round_.siblings, start=1)]
        steps += siblings
        members = ([model] if round_.base else []) + [s.folder for s in siblings]
        if len(members) == 1:
            model = members[0]
        else:
            steps.append(MeanStep(f"{prefix}-mean", tuple(members)))
            model = steps[-1].folder
    return tuple(steps)


def model_config_reference(recipe: Recipe) -> str:
    """The recipe's config as --config takes it: a path relative to the recipe's folder, or a name."""
    config = recipe.config
    if (config.endswith(".toml") or "/" in config or "\\" in config) and not Path(config).is_absolute():
        return str(recipe.source.parent / config)
    return config


def check_steps(recipe: Recipe, steps: tuple[Step, ...]) -> None:
    """ConfigError, naming the recipe and the step, where a run's settings make no valid run, its network cannot
    start from the model before it, or a round's members cannot be averaged: found before hours of training."""
    from lptpipe.model.checkpoint import check_recommended_settings, config_differences, weight_differences
    from lptpipe.model.config import ModelConfig, load_model_config
    from lptpipe.overrides import apply_overrides
    from lptpipe.training.config import TrainingConfig, load_training_config

    base = load_model_config(model_config_reference(recipe))
    stages = load_config_file("stages.toml")
    defaults = {
        "model": base.to_dict(),
        "training": load_training_config(base.name).to_dict(),
        "project": dict(stages["project"]),
        "accumulate": dict(stages["accumulate"]),
    }
    networks: dict[str, ModelConfig] = {}
    for step in steps:
        try:
            if isinstance(step, TrainingStep):
                params = apply_overrides(defaults, step.overrides)
                network = ModelConfig.from_dict(params["model"])
                TrainingConfig.from_dict({**params["training"], **_explicit(step)}, "training")
                blocking = [] if step.start_from is None else weight_differences(networks[step.start_from], network)
                if blocking:
                    raise ConfigError(f"its network cannot start from {step.start_from}'s: " + "; ".join(blocking))
            else:
                network = networks[step.members[0]]
                for member in step.members[1:]:
                    differing = config_differences(network, networks[member])
                    if differing:
                        raise ConfigError(f"{member}'s config differs from {step.members[0]}'s, so their weights "
                                          "cannot be averaged: " + "; ".join(differing))
        except ConfigError as e:
            raise ConfigError(f"{recipe.source}: step {step.folder}: {e}") from None
        networks[step.folder] = network
    try:
        check_recommended_settings(recipe.recommended, stages)
    except ConfigError as e:
        raise ConfigError(f"{recipe.source}: recommended.settings: {e}") from None


def _explicit(step: TrainingStep) -> dict[str, int]:
    given = {"iterations": step.run.iterations, "batch_size": step.batch_size, "seed": step.run.seed}
    return {k: v for k, v in given.items() if v is not None}


def step_options(step: TrainingStep, folder: Path, previous_model: Path | None, resume: bool, config: str,
                 common: TrainOptions) -> TrainOptions:
    """The options of `lptpipe train` that train `step` in `folder` (common: data, device, threads, ...)."""
    return dataclasses.replace(
        common,
        out=folder,
        config=config,
        iters=step.run.iterations,
        batch_size=step.batch_size,
        seed=step.run.seed,
        overrides=step.overrides,
        init_from=None if resume else previous_model,
        resume=resume,
    )


def train_in_folder(options: TrainOptions, echo: Callable[[str], None]) -> None:
    """One `lptpipe train` run: its folder locked, resolved, trained (or resumed)."""
    from lptpipe.training import distributed
    from lptpipe.training.loop import run_training
    from lptpipe.training.resolve import resolve
    from lptpipe.training.run_dir import RunLock

    world = distributed.world_from_env()
    if world.distributed:
        _train_as_rank(options, echo, world)
        return
    # Locked before resolve reads the folder: what it checks (fresh, same run, latest checkpoint) stays true.
    lock = RunLock(options.out)
    with lock:
        try:
            setup, resuming = resolve(options, echo)
            run_training(setup, resume=resuming)
        except BaseException:
            lock.discard_if_unused()  # a run refused before it wrote anything leaves no folder
            raise


def _train_as_rank(options: TrainOptions, echo: Callable[[str], None], world: Any) -> None:
    """One rank of a distributed run (torchrun's environment): rank 0 holds the folder's lock and writes; every rank
    resolves the run, and they agree that all of them could before any trains."""
    import torch

    from lptpipe.training import distributed
    from lptpipe.training.loop import resolve_device, run_training
    from lptpipe.training.resolve import resolve
    from lptpipe.training.run_dir import RunLock

    say = echo if world.leader else (lambda _message: None)
    distributed.start(world, resolve_device(distributed.rank_device(options.device, world)), options.dist_timeout)
    lock = RunLock(options.out) if world.leader else None
    try:
        failure: BaseException | None = None
        try:
            if lock is not None:
                lock.acquire()
            setup, resuming = resolve(options, say, world)
        except Exception as e:  # every rank hears of it below, so that none waits for one that has given up
            failure = e
        try:
            distributed.agree(world, failure)
            threads = setup.threads or torch.get_num_threads()
            say(f"training on {world.world_size} processes ({'gloo' if setup.device == 'cpu' else 'nccl'}), "
                f"{setup.training.micro_batch(world.world_size)} triplet(s) per process and micro-batch, "
                f"{setup.training.accumulate} micro-batch(es) per step, {threads} thread(s) each")
            run_training(setup, resume=resuming)
        except BaseException:
            if lock is not None:
                lock.discard_if_unused()  # a run refused before it wrote anything leaves no folder
            raise
    finally:
        if lock is not None:
            lock.release()
        distributed.stop()


def run_recipe(recipe: Recipe, common: TrainOptions, echo: Callable[[str], None]) -> Path:
    """Run the recipe's steps in common.out, each in its folder, skipping those done and resuming those begun; the
    final model is copied to common.out/model.safetensors, which is returned."""
    from lptpipe.training.run_dir import RunLock

    out = Path(common.out)
    if common.data is None or common.version is None:
        raise ConfigError("--recipe needs --data and --version: the dataset every run of the recipe trains on")
    steps = plan(recipe)
    check_steps(recipe, steps)
    config = model_config_reference(recipe)
    lock = RunLock(out)
    with lock:
        try:
            claim_output(recipe, out)
        except BaseException:
            lock.discard_if_unused()
            raise
        for number, step in enumerate(steps, start=1):
            folder = out / step.folder
            model = folder / FINAL_MODEL
            where = f"recipe step {number}/{len(steps)}, {folder}"
            if model.is_file():
                if isinstance(step, TrainingStep):
                    check_trained_on(folder, common)
                echo(f"{where}: done already")
            elif isinstance(step, MeanStep):
                from lptpipe.training.averaging import write_average

                folder.mkdir(exist_ok=True)
                write_average([out / member / FINAL_MODEL for member in step.members], model)
                echo(f"{where}: the mean of {', '.join(step.members)}")
            else:
                train_step(step, folder, out, config, common, echo, where)
        final = out / steps[-1].folder / FINAL_MODEL
        finish_model(recipe, final, out / FINAL_MODEL)
    stamp = f", recommending {len(recipe.recommended)} test-time settings" if recipe.recommended else ""
    echo(f"{out / FINAL_MODEL}: the recipe's model ({final}{stamp})")
    return out / FINAL_MODEL


def finish_model(recipe: Recipe, final: Path, target: Path) -> None:
    """`target` becomes the recipe's model: a copy of `final` carrying the recipe's recommended settings, if any
    (lptpipe.model.checkpoint.write_recommended_settings, which gives the same bytes each time)."""
    if not recipe.recommended:
        copy_atomically(final, target)
        return
    from lptpipe.model.checkpoint import write_recommended_settings

    write_recommended_settings(final, target, recipe.recommended, recipe.recommended_chosen_on)


def train_step(step: TrainingStep, folder: Path, out: Path, config: str, common: TrainOptions,
               echo: Callable[[str], None], where: str) -> None:
    """Train the run of `step`: resumed where its folder has a checkpoint, else started from its previous model."""
    from lptpipe.training.checkpointing import latest_checkpoint

    resume = folder.is_dir() and latest_checkpoint(folder) is not None
    previous = None if step.start_from is None else out / step.start_from / FINAL_MODEL
    start = "resuming its checkpoint" if resume else f"training from {previous}" if previous else "training"
    echo(f"{where}: {start}")
    train_in_folder(step_options(step, folder, previous, resume, config, common), echo)


def claim_output(recipe: Recipe, out: Path) -> None:
    """out/recipe.toml: written in a new (or empty) folder; where it is there, it must be this recipe."""
    from lptpipe.atomic import atomic_write_text
    from lptpipe.locks import LOCK_NAME

    copy = out / RECIPE_COPY
    if copy.is_file():
        if load_recipe(copy) != recipe:
            raise ConfigError(f"{out}: made by the recipe {copy}, which differs from {recipe.source}; use a new "
                              f"--out for {recipe.source}")
        return
    if any(p.name != LOCK_NAME for p in out.iterdir()):
        raise ConfigError(f"{out}: exists, is not empty and holds no {RECIPE_COPY} (not a recipe's folder); use a "
                          "new --out")
    atomic_write_text(copy, recipe.text)


def check_trained_on(folder: Path, common: TrainOptions) -> None:
    """ConfigError where the finished run in `folder` trained on other data than the command names: a step that
    is done is not trained again, so a mix of two datasets would otherwise pass unseen."""
    from lptpipe.training.run_dir import read_run

    run = read_run(folder)
    if run is None:
        raise ConfigError(f"{folder}: holds a {FINAL_MODEL} but no run.json; remove the folder to train it again")
    identity = run["identity"]
    now = {"data": str(Path(common.data).resolve()), "version": common.version, "split": common.split or "train"}
    differing = [f"{key} {identity.get(key)!r}, now {value!r}" for key, value in now.items()
                 if identity.get(key) != value]
    if differing:
        raise ConfigError(f"{folder}: trained on other data ({'; '.join(differing)}); use a new --out")


def copy_atomically(source: Path, target: Path) -> None:
    """`target` becomes a copy of `source`; a reader (or a kill) sees the old file or the new, never a part."""
    import os
    import shutil

    from lptpipe.atomic import commit_file

    tmp = target.with_name(f"{target.name}.{os.getpid()}.tmp")
    try:
        shutil.copyfile(source, tmp)
        commit_file(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
