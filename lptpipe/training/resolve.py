"""From the options of `lptpipe train` to a checked TrainingSetup (or a clear error before any work).

A fresh run takes the model config by name or path, its training protocol from manifests/training.toml,
the projection and accumulation from manifests/stages.toml, then --set overrides, then the explicit
options. A --resume takes all of these from the run's run.json, and an option given again must agree
with it (checkpoint_every, device and workers may change; they do not change the numbers).

The length of the schedule (--iters and training.lr_steps) may also change on a --resume, to lengthen a
run or to shorten one whose budget ran out, as long as every iteration already trained keeps its learning
rate: the iterations done are then exactly those of the new schedule. run.json records each change.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lptpipe.config_files import load_stage_defaults
from lptpipe.data.dataset import DatasetFormat, detect_format, open_dataset, sensor_of
from lptpipe.errors import ConfigError
from lptpipe.geometry.accumulate import check_num_scans
from lptpipe.overrides import apply_overrides
from lptpipe.training.config import TrainingConfig, load_training_config
from lptpipe.training.distributed import DEFAULT_TIMEOUT_S, World, rank_device
from lptpipe.training.loop import TrainingSetup, find_backbone, resolve_device
from lptpipe.training.run_dir import RUN_FILE, check_fresh_out, check_log, check_same_run, read_run

# Training parameters that do not change what a run computes: not part of its identity.
NOT_IDENTITY = ("checkpoint_every",)
# Parameters that may change on a --resume where the iterations already done keep their learning rates.
SCHEDULE_LENGTH = ("iterations", "lr_steps")


@dataclass(frozen=True)
class TrainOptions:
    out: Path
    data: Path | None = None
    version: str | None = None
    dataset_format: str | None = None  # lptpipe.data.dataset.DatasetFormat; None: told from the folders
    split: str | None = None
    config: str | None = None
    iters: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    device: str = "cpu"
    resume: bool = False
    seed: int | None = None
    workers: int = 0
    threads: int | None = None
    checkpoint_every: int | None = None
    accumulate: int | None = None
    init_imagenet: Path | None = None
    init_from: Path | None = None
    overrides: tuple[str, ...] = ()
    progress: bool = True
    dist_timeout: float = DEFAULT_TIMEOUT_S  # seconds a rank waits for the others (torchrun runs)


def _pipeline_sections(sensor: str) -> dict[str, dict[str, Any]]:
    """The projection and accumulation the pipeline runs with on this sensor's scans (manifests/stages.toml with
    manifests/sensors.toml)."""
    stages = load_stage_defaults(sensor=sensor)
    return {"project": dict(stages["project"]), "accumulate": dict(stages["accumulate"])}


def _explicit(options: TrainOptions) -> dict[str, Any]:
    given = {
        "iterations": options.iters,
        "batch_size": options.batch_size,
        "lr": options.lr,
        "seed": options.seed,
        "checkpoint_every": options.checkpoint_every,
        "accumulate": options.accumulate,
    }
    return {k: v for k, v in given.items() if v is not None}


def resolve(
    options: TrainOptions, echo: Callable[[str], None] = print, world: World | None = None
) -> tuple[TrainingSetup, bool]:
    """The run to do and whether it resumes; every user error is raised here, before any training. `world`: this
    process's rank among the training processes (torchrun's), one process where None."""
    from lptpipe.geometry.projection import ProjectionParams
    from lptpipe.model.checkpoint import config_differences, read_checkpoint_config, weight_differences
    from lptpipe.model.config import ModelConfig, load_model_config
    from lptpipe.training.checkpointing import sha256 as ckpt_sha256
    from lptpipe.training.data import TripletDataset, ViewAugmentation, split_samples

    out = Path(options.out)
    saved = read_run(out)
    resume = options.resume
    has_checkpoint = (out / "checkpoints" / "latest.json").is_file()
    if resume:
        if saved is None:
            raise ConfigError(f"--resume: {out} holds no training run (no run.json); start one without --resume")
        if not has_checkpoint:
            raise ConfigError(f"--resume: {out} has no checkpoint yet; start the run again without --resume")
        check_log(out)  # a damaged log is refused before the run changes anything
        ident = saved["identity"]  # read_run checked that it holds every key read here
        data = Path(options.data) if options.data is not None else Path(ident["data"])
        dataset_format = ident.get("format", DatasetFormat.nuscenes.value)  # recorded for KITTI runs only
        if options.dataset_format is not None and options.dataset_format != dataset_format:
            raise ConfigError(f"--format {options.dataset_format}: {out} trains on a {dataset_format} dataset")
        version = options.version or ident["version"]
        split = options.split or ident["split"]
        model_base = load_model_config(options.config) if options.config else _saved_model(out, ident)
        training_base = TrainingConfig.from_dict(saved["training"], f"{out / 'run.json'}")
        sections = {"project": dict(ident["project"]), "accumulate": {"num_scans": ident["num_scans"]}}
        init_imagenet = options.init_imagenet if options.init_imagenet is not None else ident["init_imagenet"]
        if options.init_from is not None:
            raise ConfigError("--init-from starts a new run from a checkpoint; a --resume continues from its own")
        init_from = ident.get("init_from")
    else:
        if saved is not None and has_checkpoint:
            raise ConfigError(
                f"{out}: already holds a training run with checkpoints; "
                "pass --resume to continue it, or use a new --out"
            )
        if saved is None:
            check_fresh_out(out)
        dataset_format = options.dataset_format
        if dataset_format is None and options.data is not None and Path(options.data).is_dir():
            dataset_format = detect_format(options.data).value
        # A root that is not there is refused where the data is read, after the checks of the other options.
        needs_version = dataset_format != DatasetFormat.kitti
        missing = [name for name, v in (("--data", options.data), ("--version", options.version),
                                        ("--config", options.config)) if v is None and (needs_version or
                                                                                       name != "--version")]
        if missing:
            raise ConfigError(f"a new training run needs {', '.join(missing)}")
        data, version, split = Path(options.data), options.version or "", options.split or "train"
        model_base = load_model_config(options.config)
        training_base = load_training_config(model_base.name)
        sections = _pipeline_sections(sensor_of(dataset_format or DatasetFormat.nuscenes))
        init_imagenet = options.init_imagenet
        init_from = None
        if options.init_from is not None:
            if init_imagenet is not None:
                raise ConfigError("--init-from and --init-imagenet exclude each other: a checkpoint already holds "
                                  "a trained backbone")
            if not Path(options.init_from).is_file():
                raise ConfigError(f"{options.init_from}: --init-from checkpoint not found")
            init_from = {"path": str(Path(options.init_from).resolve()), "sha256": ckpt_sha256(options.init_from)}

    params = apply_overrides(
        {"model": model_base.to_dict(), "training": training_base.to_dict(), **sections}, options.overrides
    )
    model_config = ModelConfig.from_dict(params["model"])
    training = TrainingConfig.from_dict({**params["training"], **_explicit(options)}, "training options")
    projection = ProjectionParams.from_mapping(params["project"])
    num_scans = check_num_scans(params["accumulate"]["num_scans"])
    if init_imagenet is not None and not resume:
        if not Path(init_imagenet).is_file():
            raise ConfigError(f"{init_imagenet}: --init-imagenet file not found")
        check_imagenet_file(Path(init_imagenet), model_config)  # before the data is read or any statistic computed

    if init_from is not None and not resume:
        stored, _ = read_checkpoint_config(options.init_from)
        blocking = weight_differences(stored, model_config)
        if blocking:
            raise ConfigError(
                f"{options.init_from}: --init-from checkpoint is a {stored.name!r} network that differs from the "
                f"run's {model_config.name!r}: " + "; ".join(blocking)
            )
        retuned = config_differences(stored, model_config)
        if retuned:
            echo(f"{options.init_from}: the run retunes (the weights mean the same): " + "; ".join(retuned))

    world = world if world is not None else World()
    device = rank_device(options.device, world)
    resolve_device(device)
    training.micro_batch(world.world_size)  # the batch splits over the processes and micro-batches, or an error
    reader = open_dataset(data, dataset_format, version or None)
    if model_config.label_space != reader.label_space.name:
        raise ConfigError(f"model config {model_config.name!r} labels the {model_config.label_space} classes and "
                          f"{reader.location} is in the {reader.label_space.name} label space: give a config made "
                          f"for it (--config efficientlpt-lite-kitti for SemanticKITTI)")
    keys = split_samples(reader, split)
    identity = {
        "data": str(Path(data).resolve()),
        "version": version,
        "split": split,
        "model": model_config.to_dict(),
        "training": _training_identity(training.to_dict()),
        "project": params["project"],
        "num_scans": num_scans,
        "init_imagenet": str(Path(init_imagenet).resolve()) if init_imagenet is not None else None,
    }
    if init_from is not None:  # only then: runs from before the option keep their identity
        identity["init_from"] = init_from
    if dataset_format == DatasetFormat.kitti:  # likewise: nuScenes runs keep the identity they had
        identity["format"] = dataset_format
    reschedule = None
    if saved is not None:
        saved_identity = {**saved["identity"], "training": _training_identity(saved["identity"]["training"])}
        check_same_run(out, {**saved, "identity": saved_identity}, identity)
        if resume:
            reschedule = check_reschedule(out, TrainingConfig.from_dict(saved["training"], str(out / "run.json")),
                                          training)
    dataset = TripletDataset(
        reader, keys, projection, num_scans, (model_config.input_height, model_config.input_width),
        augmentation=ViewAugmentation(training.augment_yaw, training.augment_mirror, training.seed),
        mask_gap=training.mask_gap,
    )
    setup = TrainingSetup(
        out=out,
        dataset=dataset,
        model_config=model_config,
        training=training,
        identity=identity,
        device=device,
        workers=options.workers,
        threads=options.threads,  # a rank's default: what its launcher set (OMP_NUM_THREADS; --nproc divides the CPUs)
        init_imagenet=Path(init_imagenet) if init_imagenet is not None and not resume else None,
        init_from=Path(options.init_from) if init_from is not None and not resume else None,
        progress=options.progress,
        echo=echo,
        reschedule=reschedule,
        world=world,
    )
    return setup, resume


def _saved_model(out: Path, identity: dict[str, Any]) -> Any:
    from lptpipe.model.config import ModelConfig

    try:
        return ModelConfig.from_dict(identity["model"])
    except ConfigError as e:
        raise ConfigError(f"{out / RUN_FILE}: identity.model: {e}") from None


def check_imagenet_file(path: Path, model_config: Any) -> None:
    """ConfigError unless the state dict at `path` fits the backbone of `model_config` (see training.imagenet).

    The network is built on the meta device: only the backbone's names, shapes and dtypes are needed.
    """
    import torch

    from lptpipe.model.efficientlpt import build_efficientlpt
    from lptpipe.model.normalisation import Normalisation
    from lptpipe.training.imagenet import check_imagenet_init

    with torch.random.fork_rng(devices=[]), torch.device("meta"):
        model = build_efficientlpt(model_config, Normalisation((1.0,) * 5, (1.0,) * 5))
    check_imagenet_init(find_backbone(model).state_dict(), path)


def _training_identity(training: dict[str, Any]) -> dict[str, Any]:
    # A field added later is left out at its default, so runs from before it keep their identity.
    later = TrainingConfig.later_defaults()
    return {
        k: v
        for k, v in training.items()
        if k not in NOT_IDENTITY + SCHEDULE_LENGTH and not (k in later and v == later[k])
    }


def check_reschedule(out: Path, saved: TrainingConfig, now: TrainingConfig) -> dict[str, Any] | None:
    """None when the schedule is unchanged; else the change to record, once it is known to keep the past.

    The run is at the iteration of its latest checkpoint; the steps before it must be the same in both
    schedules (warm-up and base lr are identity, so the learning rates of iterations done are then equal).
    """
    from lptpipe.training import checkpointing as ckpt

    if (saved.iterations, tuple(saved.lr_steps)) == (now.iterations, tuple(now.lr_steps)):
        return None
    folder = ckpt.latest_checkpoint(out)
    if folder is None:
        raise ConfigError(f"--resume: {out} has no checkpoint yet; start the run again without --resume")
    done = int(ckpt.read_training_state(folder)["iteration"])
    if now.iterations < done:
        raise ConfigError(
            f"{out}: the run has trained {done} iterations already; --iters {now.iterations} must be at least "
            f"that (--iters {done} ends the run at its checkpoint)"
        )
    past_old = [s for s in saved.lr_steps if s < done]
    past_new = [s for s in now.lr_steps if s < done]
    if past_old != past_new:
        raise ConfigError(
            f"{out}: training.lr_steps {list(now.lr_steps)} change the learning rate of iterations already trained "
            f"(the run is at iteration {done}; its steps before that were {past_old}); only steps from "
            f"iteration {done} on may change"
        )
    return {
        "at_iteration": done,
        "from": {"iterations": saved.iterations, "lr_steps": list(saved.lr_steps)},
        "to": {"iterations": now.iterations, "lr_steps": list(now.lr_steps)},
    }
