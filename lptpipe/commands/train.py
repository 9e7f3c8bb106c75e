"""`lptpipe train`: train EfficientLPT on accumulated triplets by the paper's protocol."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from lptpipe.data.dataset import FORMAT_HELP, DatasetFormat
from lptpipe.errors import ConfigError
from lptpipe.pipeline.progress import PROGRESS_HELP, QUIET_HELP, show_bars
from lptpipe.training.distributed import DEFAULT_TIMEOUT_S

if TYPE_CHECKING:
    from lptpipe.training.resolve import TrainOptions


def train(
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="Run folder: run.json (what the run is), log.jsonl (loss and lr per iteration), checkpoints/ "
            "(the last checkpoint) and, at the end, model.safetensors (the trained model, for "
            "`lptpipe run --backend model --checkpoint`). Must be new or empty unless --resume. With --recipe: the "
            "recipe's folder, a run folder a step (see --recipe).",
        ),
    ],
    data: Annotated[
        Path | None,
        typer.Option(
            "--data", help="Dataset root: nuScenes (holds samples/, panoptic/, v1.0-*/) or SemanticKITTI (holds "
            "sequences/). Required for a new run."
        ),
    ] = None,
    version: Annotated[
        str | None,
        typer.Option("--version", help="nuScenes table version, e.g. v1.0-trainval or v1.0-mini. Required for a new "
                     "nuScenes run; a SemanticKITTI root has none."),
    ] = None,
    dataset_format: Annotated[DatasetFormat | None, typer.Option("--format", help=FORMAT_HELP)] = None,
    split: Annotated[
        str | None,
        typer.Option(
            "--split",
            help="Official split to train on, every keyframe of every scene (nuScenes train, val, mini_train, ...; "
            "SemanticKITTI train, valid; not test, which has no ground truth). Default: train.",
        ),
    ] = None,
    config: Annotated[
        str | None,
        typer.Option(
            "--config",
            help="Model configuration: efficientlpt-b5 (the paper's), efficientlpt-lite (CPU-sized) or a .toml "
            "path. Its training protocol is its table in manifests/training.toml. Required for a new run.",
        ),
    ] = None,
    iters: Annotated[
        int | None, typer.Option("--iters", min=1, help="Total iterations (default: the config's protocol).")
    ] = None,
    batch_size: Annotated[
        int | None, typer.Option("--batch-size", min=1, help="Triplets per iteration (default: the protocol's).")
    ] = None,
    lr: Annotated[
        float | None,
        typer.Option("--lr", min=0.0, help="Base learning rate, before warm-up and steps (default: the protocol's)."),
    ] = None,
    device: Annotated[
        str,
        typer.Option(
            "--device",
            help="cpu, cuda or cuda:N. Mixed precision (the protocol's amp) is used on CUDA only, unless --amp bf16.",
        ),
    ] = "cpu",
    resume: Annotated[
        bool,
        typer.Option(
            "--resume",
            help="Continue the run in --out from its last checkpoint: same iteration, learning rate, data order "
            "and RNG. Options left out are taken from the run; options given must agree with it.",
        ),
    ] = False,
    seed: Annotated[
        int | None,
        typer.Option(
            "--seed", min=0, help="Seed of the initialisation, the data order and the statistics sample (default 0)."
        ),
    ] = None,
    workers: Annotated[
        int,
        typer.Option(
            "--workers", min=0, help="Background processes that prepare batches (0: read them in this process)."
        ),
    ] = 0,
    amp: Annotated[
        str | None,
        typer.Option(
            "--amp",
            help="Mixed precision: bf16, fp16 or none (default: the protocol's, bf16, on CUDA only). On the CPU "
            "--amp bf16 turns on bf16 autocast (much slower there; for checking the mixed-precision path); fp16 "
            "is CUDA only.",
        ),
    ] = None,
    threads: Annotated[
        int | None,
        typer.Option(
            "--threads",
            min=1,
            help="torch CPU threads for the training step (default: torch's, one per core). On a busy machine "
            "fewer threads can be much faster. Resume with the same number for bit-identical losses.",
        ),
    ] = None,
    checkpoint_every: Annotated[
        int | None,
        typer.Option(
            "--checkpoint-every", min=1, help="Checkpoint every N iterations (and at the end; default: the protocol's)."
        ),
    ] = None,
    init_imagenet: Annotated[
        Path | None,
        typer.Option(
            "--init-imagenet",
            help="ImageNet EfficientNet state dict in timm's tf_efficientnet_* layout (.safetensors, or a plain "
            "state-dict file read with torch.load(weights_only=True)) to initialise the backbone; SE, the "
            "classifier and the stem conv are dropped and what did not load is listed.",
        ),
    ] = None,
    init_from: Annotated[
        Path | None,
        typer.Option(
            "--init-from",
            help="A trained lptpipe checkpoint (model.safetensors, e.g. the shipped default) to start a new run "
            "from: every weight and its input normalisation (not recomputed); its network must equal --config's, "
            "except for the input size and fields that only choose targets, samples, losses or test-time "
            "selection (e.g. --set model.input_height=128 or --set model.rpn.pos_iou_thresh=0.5), which the run "
            "takes from --config and --set. "
            "The optimizer starts afresh with the run's schedule.",
        ),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Override a parameter (repeatable): model.<field> (e.g. model.input_height=64), "
            "training.<field> (e.g. training.warmup_iters=50), project.<field> or accumulate.num_scans.",
        ),
    ] = None,
    nproc: Annotated[
        int | None,
        typer.Option(
            "--nproc",
            min=1,
            help="Train on N processes on this machine, one per GPU with --device cuda (cuda:0 .. cuda:N-1), or N CPU "
            "processes with --device cpu: the same as `torchrun --nproc-per-node N -m lptpipe train ...` (torch's "
            "elastic launcher). --batch-size stays the whole batch, split over the processes. Several machines: "
            "torchrun (README, \"Training on several GPUs\").",
        ),
    ] = None,
    accumulate: Annotated[
        int | None,
        typer.Option(
            "--accumulate",
            min=1,
            help="Micro-batches each process runs before an optimiser step (training.accumulate; default 1): the "
            "micro-batch per device is batch / (processes x K), so K trades memory for time.",
        ),
    ] = None,
    dist_timeout: Annotated[
        float,
        typer.Option(
            "--dist-timeout",
            min=1.0,
            help="Seconds a process of a distributed run waits for the others (to start, and at every step) before "
            "it stops with an error naming its rank.",
        ),
    ] = DEFAULT_TIMEOUT_S,
    quiet: Annotated[bool, typer.Option("--quiet", help=QUIET_HELP)] = False,
    progress: Annotated[bool | None, typer.Option("--progress/--no-progress", help=PROGRESS_HELP)] = None,
    recipe: Annotated[
        str | None,
        typer.Option(
            "--recipe",
            help="Train by a recipe instead of one run: a TOML file, or the name of one in manifests/recipes (e.g. "
            "efficientlpt-lite-shipped, the shipped model's). Its runs and averages go in --out, each in its "
            "folder (01-first, 02-cycle2, ..., 12-round1-sibling1, 12-round1-mean, ...), each run from the model "
            "before it; --out/model.safetensors is the last one and --out/recipe.toml the recipe. The same command "
            "again resumes: a step with its model is kept, one with a checkpoint resumed. Takes --data, --version, "
            "--split, --device, --threads, --workers, --checkpoint-every, --quiet and --progress; the recipe gives "
            "the rest.",
        ),
    ] = None,
) -> None:
    """Train EfficientLPT on the accumulated triplets (t-2, t-1, t) of a split.

    Samples are projected exactly as `lptpipe run` projects them. SGD with momentum, linear warm-up from
    lr/3, step decay, weight decay, gradient clipping; input normalisation statistics are computed from
    the training split and stored in the checkpoint. Losses and the learning rate go to RUN/log.jsonl.

    With --recipe, the runs and weight averages of a recipe (lptpipe/training/recipe.py) instead: a first run,
    cycles each started from the model before it, rounds of siblings averaged into one.
    """
    from lptpipe.training.recipe import load_recipe, recipe_path, run_recipe, train_in_folder
    from lptpipe.training.resolve import TrainOptions

    def echo(message: str) -> None:
        typer.echo(message, err=True)

    if nproc is not None and nproc > 1:
        given = dict(locals())
        if recipe is None:  # every error a rank would meet, met once here before any process starts
            _check_before_launch(given, nproc)
        launch_ranks(nproc, threads, dist_timeout, device, _rank_args(given))
        return

    if recipe is not None:
        from lptpipe.training.distributed import world_from_env

        if world_from_env().distributed:
            raise ConfigError("--recipe under torchrun: a recipe trains on one process for now; run its steps as "
                              "single runs (lptpipe train --init-from the step before) to train them on several")
        given = {
            "--config": config is not None,
            "--iters": iters is not None,
            "--batch-size": batch_size is not None,
            "--lr": lr is not None,
            "--seed": seed is not None,
            "--set": bool(set_),
            "--init-from": init_from is not None,
            "--init-imagenet": init_imagenet is not None,
            "--resume": resume,
            "--amp": amp is not None,
            "--accumulate": accumulate is not None,
        }
        refused = [name for name, present in given.items() if present]
        if refused:
            raise ConfigError(f"--recipe cannot be combined with {', '.join(refused)}: the recipe gives every run's "
                              "settings, and the same command again resumes it")
        common = TrainOptions(out=out, data=data, version=version, split=split, device=device, workers=workers,
                              threads=threads, checkpoint_every=checkpoint_every,
                              progress=show_bars(progress, quiet))
        run_recipe(load_recipe(recipe_path(recipe)), common, echo)
        return

    options = single_run_options(dict(locals()), show_bars(progress, quiet))
    train_in_folder(options, echo)


def amp_overrides(amp: str | None, device: str) -> list[str]:
    """The training overrides --amp stands for: training.amp, and on the CPU training.amp_on_cpu (bf16 only)."""
    from lptpipe.training.config import AMP_MODES

    if amp is None:
        return []
    if amp not in AMP_MODES:
        raise ConfigError(f"--amp {amp}: give one of {', '.join(AMP_MODES)}")
    if not device.strip().lower().startswith("cpu"):
        return [f"training.amp={amp}"]
    if amp == "fp16":
        raise ConfigError("--amp fp16 needs --device cuda: fp16 autocast with a gradient scaler is a GPU mode; on the "
                          "CPU use --amp bf16")
    return [f"training.amp={amp}", f"training.amp_on_cpu={'true' if amp == 'bf16' else 'false'}"]


# The options a rank started by --nproc takes as they were given (name in train()'s signature -> its flag).
_RANK_OPTIONS = {
    "out": "--out", "data": "--data", "version": "--version", "dataset_format": "--format", "split": "--split",
    "config": "--config",
    "iters": "--iters", "batch_size": "--batch-size", "lr": "--lr", "device": "--device", "seed": "--seed",
    "workers": "--workers", "amp": "--amp", "threads": "--threads", "checkpoint_every": "--checkpoint-every",
    "init_imagenet": "--init-imagenet", "init_from": "--init-from", "accumulate": "--accumulate",
    "dist_timeout": "--dist-timeout", "recipe": "--recipe",
}


def _rank_args(given: dict) -> list[str]:
    """`train ...` for each rank: the command's options as given, without --nproc."""
    args = ["train"]
    for name, flag in _RANK_OPTIONS.items():
        if given.get(name) is not None:
            args += [flag, str(given[name])]
    for override in given.get("set_") or ():
        args += ["--set", override]
    if given.get("resume"):
        args.append("--resume")
    if given.get("quiet"):
        args.append("--quiet")
    if given.get("progress") is not None:
        args.append("--progress" if given["progress"] else "--no-progress")
    return args


def launch_ranks(nproc: int, threads: int | None, timeout_s: float, device: str, args: list[str]) -> None:
    """`train` as `nproc` ranks on this machine (lptpipe.training.distributed.launch_local)."""
    from lptpipe.pipeline.threads import environment, thread_env, threads_per_worker
    from lptpipe.training.distributed import launch_local, world_from_env

    if world_from_env().distributed:
        raise ConfigError("--nproc inside a job torchrun started: give the processes to torchrun, or --nproc alone")
    if "--recipe" in args:
        raise ConfigError("--recipe with --nproc: a recipe trains on one process for now; run its steps as single "
                          "runs (lptpipe train --init-from the step before) to train them on several")
    environ = {}
    if device.strip().lower() == "cpu":
        # Each CPU rank gets its share of the cores; gloo between processes of one machine stays on the loopback.
        environ = {**thread_env(threads_per_worker(nproc, threads)), "GLOO_SOCKET_IFNAME": "lo"}
    with environment(environ):  # the ranks inherit it
        launch_local(nproc, args, timeout_s=timeout_s)


def single_run_options(given: dict, progress: bool) -> TrainOptions:
    """The TrainOptions of one run from train()'s arguments as given (its locals)."""
    from lptpipe.training.resolve import TrainOptions

    return TrainOptions(
        out=given["out"], data=given["data"], version=given["version"], split=given["split"], config=given["config"],
        dataset_format=str(given["dataset_format"]) if given["dataset_format"] is not None else None,
        iters=given["iters"], batch_size=given["batch_size"], lr=given["lr"], device=given["device"],
        resume=given["resume"], seed=given["seed"], workers=given["workers"], threads=given["threads"],
        checkpoint_every=given["checkpoint_every"], accumulate=given["accumulate"],
        dist_timeout=given["dist_timeout"], init_imagenet=given["init_imagenet"], init_from=given["init_from"],
        overrides=(*(given["set_"] or ()), *amp_overrides(given["amp"], given["device"])), progress=progress,
    )


def _check_before_launch(given: dict, nproc: int) -> None:
    """Resolve the run as rank 0 of `nproc` would (read-only): a bad option or a batch that does not split stops
    the command before the ranks start."""
    from lptpipe.training.distributed import World
    from lptpipe.training.resolve import resolve

    resolve(single_run_options(given, progress=False), echo=lambda _message: None, world=World(0, nproc, 0, nproc))
