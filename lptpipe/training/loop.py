"""The training loop: SGD with momentum, warm-up + step schedule, gradient clipping, AMP on CUDA, checkpoints.

One iteration: set the learning rate of this step, read batch i of the seeded order, sum the network's
named losses, backpropagate, clip the gradient's L2 norm, step, log. Every `checkpoint_every`
iterations (and at the end) the whole state is checkpointed, so `--resume` continues with the same
iteration, learning rate, data order and RNG: on the CPU a resumed run's losses equal an uninterrupted
run's bit for bit.

On several processes (setup.world, lptpipe.training.distributed) each rank reads its slice of batch i in
`accumulate` micro-batches, DistributedDataParallel averages the gradients after the last one, and rank 0 alone
writes the log, the checkpoints and the model; nothing written depends on the number of processes.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from lptpipe.device import parse_torch_device, usable_device
from lptpipe.errors import ConfigError, LptpipeError
from lptpipe.training import checkpointing as ckpt
from lptpipe.training.config import TrainingConfig
from lptpipe.training.data import BatchShare, SampleOrder, TripletDataset, batches
from lptpipe.training.distributed import World, broadcast, mean_over_ranks
from lptpipe.training.imagenet import init_backbone_from_imagenet
from lptpipe.training.run_dir import FINAL_MODEL, TrainingLog, write_run
from lptpipe.training.statistics import normalisation_of, statistics_sample
from lptpipe.training.sync_batchnorm import batchnorm_for_training


class TrainingError(LptpipeError):
    """Training cannot go on (a non-finite loss, a checkpoint that does not fit the run)."""


@dataclass
class TrainingSetup:
    """Everything one training run needs, resolved and checked by the command."""

    out: Path
    dataset: TripletDataset
    model_config: Any  # lptpipe.model.config.ModelConfig
    training: TrainingConfig
    identity: dict[str, Any]  # what run.json pins (see run_dir)
    device: str = "cpu"
    workers: int = 0
    threads: int | None = None  # torch CPU threads; None keeps torch's default
    init_imagenet: Path | None = None
    init_from: Path | None = None  # a trained lptpipe checkpoint: every weight and its input normalisation
    progress: bool = True
    echo: Callable[[str], None] = print
    reschedule: dict[str, Any] | None = None  # a --resume that changes the schedule's length (resolve)
    world: World = field(default_factory=World)  # this process's rank among the training processes


@dataclass
class TrainingOutcome:
    start_iteration: int
    iterations: int
    final_model: Path
    entries: list[dict[str, Any]] = field(default_factory=list)  # the log entries of this session


def compute_normalisation(dataset: TripletDataset, training: TrainingConfig, progress: bool):
    """Mean and std per channel over the valid pixels of the native images of a seeded sample of triplets."""
    indices = statistics_sample(len(dataset), training.normalisation_samples, training.seed)
    bar = tqdm(indices, desc="normalisation statistics", unit="triplet", disable=not progress, leave=False)
    return normalisation_of(dataset.native_image(i) for i in bar)


def find_backbone(model: torch.nn.Module) -> torch.nn.Module:
    """The EfficientNet backbone of the network (the one with the PCM in front; the REN is the other one)."""
    from lptpipe.model.efficientnet import EfficientNetFeatures

    candidates = [m for m in model.modules() if isinstance(m, EfficientNetFeatures) and m.in_channels != 1]
    if len(candidates) != 1:
        raise TrainingError(f"expected one EfficientNet backbone in the model, found {len(candidates)}")
    return candidates[0]


def resolve_device(device: str) -> torch.device:
    return usable_device(parse_torch_device(device, "--device must be cpu or cuda (or cuda:N)"), f"--device {device}")


def amp_dtype(training: TrainingConfig, device: torch.device) -> torch.dtype | None:
    """The autocast dtype: the protocol's AMP on CUDA, where bf16 falls back to fp16 (with a GradScaler) where
    unsupported; on the CPU bf16 where training.amp_on_cpu asks for it (`--amp bf16`), else none."""
    if device.type == "cpu" and training.amp_on_cpu:
        return torch.bfloat16
    if device.type != "cuda" or training.amp == "none":
        return None
    if training.amp == "bf16" and torch.cuda.is_bf16_supported():
        return torch.bfloat16
    return torch.float16


def _record_reschedule(out: Path, setup: TrainingSetup, training: TrainingConfig) -> None:
    """run.json takes the new schedule (a later --resume continues it) and keeps the history of changes."""
    from lptpipe.training.run_dir import read_run

    saved = read_run(out)
    assert saved is not None  # resolve checked it
    change = setup.reschedule
    assert change is not None
    extra = {k: v for k, v in saved.items() if k not in ("format", "identity")}
    extra["training"] = training.to_dict()
    extra["schedule_changes"] = [*saved.get("schedule_changes", []), change]
    write_run(out, setup.identity, extra)
    setup.echo(
        f"{out}: schedule changed at iteration {change['at_iteration']}: {change['from']['iterations']} -> "
        f"{change['to']['iterations']} iterations, lr steps {change['from']['lr_steps']} -> "
        f"{change['to']['lr_steps']}"
    )


def model_metadata(setup: TrainingSetup) -> dict[str, str]:
    """What every checkpoint of the run records besides its iteration: how it was trained, and on what."""
    return {
        "training": json.dumps(setup.training.to_dict(), sort_keys=True),
        "projection": json.dumps(setup.identity.get("project", {}), sort_keys=True),
        "data": json.dumps({k: setup.identity.get(k) for k in ("version", "split", "num_scans")}, sort_keys=True),
    }


def _save_final(final: Path, model: torch.nn.Module, metadata: dict[str, str]) -> None:
    from lptpipe.model.checkpoint import save_checkpoint

    save_checkpoint(final, model, metadata=metadata)  # atomic: temp file + rename


# The log entries' keys that hold wall times: they differ from run to run, the rest is reproducible.
TIMING_KEYS = ("time", "elapsed", "data_wait")


def _timed(stream: Iterator[Any], waits: list[float]) -> Iterator[Any]:
    """The items of `stream`, the seconds each took to arrive appended to `waits`: how long a step waited for its
    batch (the background loader's workers are meant to make that zero)."""
    items = iter(stream)
    while True:
        start = time.perf_counter()
        try:
            item = next(items)
        except StopIteration:
            return
        waits.append(time.perf_counter() - start)
        yield item


def _grouped(stream: Iterator[Any], size: int) -> Iterator[list[Any]]:
    """The items of `stream` in lists of `size`: the micro-batches of one optimiser step."""
    items = iter(stream)
    while group := list(itertools.islice(items, size)):
        yield group


def _slowest(world: World, seconds: float) -> float:
    """The longest of the ranks' waits: a step goes at the pace of the rank whose data came last."""
    if not world.distributed:
        return seconds
    import torch.distributed as dist

    value = torch.tensor([seconds], dtype=torch.float64)
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return float(value.item())


def train_mode(model: torch.nn.Module, training: TrainingConfig) -> None:
    """model.train(), batch norm held in evaluation mode where training.freeze_batchnorm asks for it."""
    model.train()
    if training.freeze_batchnorm:
        for module in model.modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                module.eval()


def run_training(setup: TrainingSetup, *, resume: bool) -> TrainingOutcome:
    """Train (or resume) the run `setup` describes; returns where it ended and this session's log entries."""
    threads = torch.get_num_threads()
    if setup.threads is not None:
        torch.set_num_threads(setup.threads)
    try:
        return _run_training(setup, resume=resume)
    finally:
        torch.set_num_threads(threads)


def _run_training(setup: TrainingSetup, *, resume: bool) -> TrainingOutcome:
    from lptpipe.model.checkpoint import load_checkpoint
    from lptpipe.model.efficientlpt import build_efficientlpt

    training = setup.training
    out = setup.out
    world = setup.world
    leader = world.leader  # rank 0 alone writes the run folder; every rank reads it
    device = resolve_device(setup.device)
    schedule = training.schedule()
    order = SampleOrder(len(setup.dataset), training.seed)
    if leader:
        ckpt.remove_stale_temporaries(out)

    if resume:
        folder = ckpt.latest_checkpoint(out)
        if folder is None:
            raise ConfigError(f"{out}: --resume, but the run has no checkpoint yet; start it without --resume")
        state = ckpt.read_training_state(folder)
        model = load_checkpoint(folder / ckpt.MODEL_FILE, device=str(device), expected_config=setup.model_config)
        sampler = state["sampler"]
        if (sampler["num_items"], sampler["batch_size"]) != (len(setup.dataset), training.batch_size):
            raise ConfigError(
                f"{folder / ckpt.STATE_FILE}: the run read {sampler['num_items']} samples in batches of "
                f"{sampler['batch_size']}, now {len(setup.dataset)} in batches of {training.batch_size} "
                f"(has the dataset changed?)"
            )
        start = int(state["iteration"])
        normalisation = model.normalisation
        if setup.reschedule is not None and leader:
            _record_reschedule(out, setup, training)
        if start >= training.iterations:
            setup.echo(f"{out}: the run already finished its {training.iterations} iterations; nothing to do")
            final = out / FINAL_MODEL
            if leader and not final.is_file():  # killed between its last checkpoint and the final model
                TrainingLog(out, start).close()  # iterations logged after the checkpoint are not in the model
                _save_final(final, model, {**model_metadata(setup), "iteration": str(start)})
            return TrainingOutcome(start_iteration=start, iterations=training.iterations, final_model=final)
        setup.echo(f"resuming {out} at iteration {start} of {training.iterations} (lr {schedule.lr(start):.6g})")
    else:
        torch.manual_seed(training.seed)
        imagenet_info = None
        if setup.init_from is not None:
            # The weights were learnt on inputs normalised by the checkpoint's statistics: keep them.
            model = load_checkpoint(setup.init_from, expected_config=setup.model_config, retune=True).train()
            normalisation, stats_info = model.normalisation, None
            setup.echo(f"initialised from {setup.init_from}: every weight and its input normalisation")
        else:
            # Rank 0 computes the statistics; the others take its numbers rather than read the same triplets again.
            normalisation, stats_info = broadcast(
                world, compute_normalisation(setup.dataset, training, setup.progress) if leader else None
            )
            setup.echo(
                f"normalisation from {stats_info['triplets']} triplets ({stats_info['pixels']} pixels): "
                f"mean {[round(v, 4) for v in normalisation.mean]}, std {[round(v, 4) for v in normalisation.std]}"
            )
            torch.manual_seed(training.seed)
            model = build_efficientlpt(setup.model_config, normalisation)
        if setup.init_imagenet is not None:
            report = init_backbone_from_imagenet(find_backbone(model), setup.init_imagenet)
            setup.echo(report.summary(setup.init_imagenet))
            imagenet_info = {
                "loaded": len(report.loaded),
                "dropped": [name for name, _ in report.dropped],
                "mismatched": [[name, list(a), list(b)] for name, a, b in report.mismatched],
                "unexpected": report.unexpected,
                "not_loaded": report.not_loaded,
            }
        model.to(device)
        if leader:
            write_run(
                out,
                setup.identity,
                {
                    "normalisation": normalisation.to_dict(),
                    "normalisation_sample": stats_info,
                    "imagenet_init": imagenet_info,
                    "samples": len(setup.dataset),
                    "training": training.to_dict(),
                },
            )
        start = 0
        state = None

    model.set_per_triplet(training.per_triplet)
    # Batch norm over the micro-batches of every rank together, as one process would see them.
    model = batchnorm_for_training(model, device, world.distributed, training.per_triplet).to(device)
    train_mode(model, training)
    network: torch.nn.Module = model
    if world.distributed:
        network = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    optimizer = torch.optim.SGD(
        model.parameters(), lr=schedule.lr(min(start, training.iterations - 1)), momentum=training.momentum,
        weight_decay=training.weight_decay,
    )
    dtype = amp_dtype(training, device)
    scaler = torch.amp.GradScaler("cuda", enabled=dtype == torch.float16)
    if state is not None:
        ckpt.restore_momentum(model, optimizer, ckpt.read_momentum(folder), folder / ckpt.OPTIMIZER_FILE)
        if state.get("grad_scaler") and scaler.is_enabled():
            scaler.load_state_dict(state["grad_scaler"])
        ckpt.restore_rng_state(state["rng"], folder / ckpt.STATE_FILE)
    setup.dataset.normalisation = normalisation
    setup.dataset.draw_seeds = training.seed if training.per_triplet else None

    metadata = model_metadata(setup)

    def checkpoint(iteration: int, last_entry: dict[str, Any]) -> None:
        if not leader:
            return
        state_out = {
            "iteration": iteration,
            "lr": schedule.lr(iteration) if iteration < training.iterations else None,
            "sampler": {
                **order.position(iteration, training.batch_size),
                "seed": training.seed,
                "num_items": len(setup.dataset),
                "batch_size": training.batch_size,
            },
            "rng": ckpt.rng_state(),
            "grad_scaler": scaler.state_dict() if scaler.is_enabled() else None,
            "last_log": last_entry,
        }
        ckpt.save_training_checkpoint(
            out, model, optimizer, state_out, metadata={**metadata, "iteration": str(iteration)}
        )

    log = TrainingLog(out, start) if leader else None
    entries: list[dict[str, Any]] = []
    bar = tqdm(
        total=training.iterations,
        initial=start,
        desc="train",
        unit="it",
        disable=not (setup.progress and leader),
        dynamic_ncols=True,
    )
    accumulate = training.accumulate
    share = BatchShare(world.rank, world.world_size, accumulate)
    session_start = time.perf_counter()
    try:
        tick = time.perf_counter()
        waits: list[float] = []
        stream = _grouped(
            _timed(
                batches(setup.dataset, order, training.batch_size, start, training.iterations, setup.workers, share),
                waits,
            ),
            accumulate,
        )
        for iteration, micro_batches in zip(range(start, training.iterations), stream, strict=True):
            lr = schedule.lr(iteration)
            for group in optimizer.param_groups:
                group["lr"] = lr
            optimizer.zero_grad(set_to_none=True)
            names, summed = None, None
            for k, (images, targets) in enumerate(micro_batches):
                images = images.to(device, non_blocking=True)
                targets = [t.to(device) for t in targets] if device.type != "cpu" else targets
                # The gradients are averaged over the ranks once, after the last micro-batch.
                syncing = network is model or k == accumulate - 1
                with contextlib.nullcontext() if syncing else network.no_sync():
                    with torch.autocast(device_type=device.type, dtype=dtype or torch.float32,
                                        enabled=dtype is not None):
                        losses = network(images, targets)
                    total = sum(losses.values())
                    scaler.scale(total if accumulate == 1 else total / accumulate).backward()
                names = list(losses)
                values = torch.stack([*(v.detach().float() for v in losses.values()), total.detach().float()])
                summed = values if summed is None else summed + values
            assert names is not None and summed is not None
            step_wait = sum(waits[-accumulate:])
            means = summed.to("cpu", torch.float64)
            if accumulate > 1:
                means = means / accumulate
            means = mean_over_ranks(world, means).tolist()
            loss_values = dict(zip(names, means[:-1], strict=True))
            if not math.isfinite(means[-1]):
                raise TrainingError(
                    f"iteration {iteration}: the loss is not finite ({loss_values}); the last checkpoint is intact "
                    f"(lower --lr, or check the data)"
                )
            scaler.unscale_(optimizer)
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), training.grad_clip_norm)
            scaler.step(optimizer)
            scaler.update()

            now = time.perf_counter()
            entry = {
                "iteration": iteration,
                "lr": lr,
                **loss_values,
                "loss": means[-1],
                "grad_norm": float(grad_norm),
                "time": round(now - tick, 4),
                "data_wait": round(_slowest(world, step_wait), 4),
                "elapsed": round(now - session_start, 3),
            }
            tick = now
            if log is not None:
                log.write(entry)
            entries.append(entry)
            bar.update(1)
            bar.set_postfix(loss=f"{entry['loss']:.4f}", lr=f"{lr:.3g}")
            done = iteration + 1
            if done % training.checkpoint_every == 0 or done == training.iterations:
                checkpoint(done, entry)
    finally:
        bar.close()
        if log is not None:
            log.close()

    final = out / FINAL_MODEL
    if leader:
        _save_final(final, model, {**metadata, "iteration": str(training.iterations)})
    if entries:
        rate = len(entries) / max(entries[-1]["elapsed"], 1e-9)
        mean_last = sum(e["loss"] for e in entries[-10:]) / len(entries[-10:])
        setup.echo(f"trained iterations {start}..{training.iterations - 1} ({rate:.3g} it/s); "
                   f"mean loss of the last {len(entries[-10:])}: {mean_last:.4f}; model: {final}")
    return TrainingOutcome(start_iteration=start, iterations=training.iterations, final_model=final, entries=entries)
