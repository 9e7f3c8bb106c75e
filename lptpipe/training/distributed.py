"""Training on several processes with torch.distributed, as torchrun (or `lptpipe train --nproc`) starts them.

torchrun gives each process RANK, WORLD_SIZE, LOCAL_RANK, LOCAL_WORLD_SIZE, MASTER_ADDR and MASTER_PORT; a process
without WORLD_SIZE is the single-process run. Each rank trains on its own device (cuda:LOCAL_RANK, or the CPU with
gloo), reads its slice of every batch (lptpipe.training.data.BatchShare) and averages its gradients with the others
(DistributedDataParallel); rank 0 alone writes the run folder. `--nproc N` starts N such processes on this machine
through torch's elastic launcher, the engine underneath torchrun, and turns a rank's failure into one line that
names it.
"""

from __future__ import annotations

import datetime
import json
import os
import signal
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from lptpipe.errors import ConfigError, LptpipeError

if TYPE_CHECKING:  # torch is imported where it is used: the command line loads this module for its defaults
    import torch

# How long a rank waits for the others (the rendezvous, every collective) before it gives up; `--dist-timeout`.
DEFAULT_TIMEOUT_S = 300


class DistributedError(LptpipeError):
    """A rank failed, could not reach the others, or the launcher could not start them."""


@dataclass(frozen=True)
class World:
    """This process's place among the training processes (the single-process run: rank 0 of 1)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def leader(self) -> bool:
        """Rank 0: the process that writes the run folder."""
        return self.rank == 0


def world_from_env(environ: Mapping[str, str] | None = None) -> World:
    """The World torchrun's variables describe; World() where they are absent."""
    environ = os.environ if environ is None else environ
    if "WORLD_SIZE" not in environ:
        return World()
    values = {}
    for name, default in (("RANK", None), ("WORLD_SIZE", None), ("LOCAL_RANK", "0"), ("LOCAL_WORLD_SIZE", "1")):
        text = environ.get(name, default)
        if text is None:
            raise ConfigError(f"WORLD_SIZE is set but {name} is not: start the processes with torchrun")
        try:
            values[name] = int(text)
        except ValueError:
            raise ConfigError(f"the environment's {name}={text!r} is not an integer (set by torchrun?)") from None
    world = World(values["RANK"], values["WORLD_SIZE"], values["LOCAL_RANK"], values["LOCAL_WORLD_SIZE"])
    if world.world_size < 1 or not 0 <= world.rank < world.world_size or world.local_rank < 0:
        raise ConfigError(f"the environment's RANK={world.rank}, WORLD_SIZE={world.world_size}, "
                          f"LOCAL_RANK={world.local_rank} do not describe a rank of a job")
    return world


def rank_device(device: str, world: World) -> str:
    """--device for this rank: cuda means cuda:LOCAL_RANK; a fixed cuda:N cannot serve several ranks."""
    text = device.strip().lower()
    if not world.distributed or text == "cpu":
        return device
    if text == "cuda":
        return f"cuda:{world.local_rank}"
    raise ConfigError(f"--device {device} with {world.world_size} processes: give --device cuda (each rank takes "
                      f"cuda:LOCAL_RANK) or --device cpu")


def start(world: World, device: torch.device, timeout_s: float) -> None:
    """Join the process group (nccl on CUDA, gloo on the CPU), or DistributedError naming the rank and the address
    once `timeout_s` has passed without the others."""
    import torch
    import torch.distributed as dist

    if not world.distributed:
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    where = f"{os.environ.get('MASTER_ADDR', '?')}:{os.environ.get('MASTER_PORT', '?')}"
    try:
        dist.init_process_group(
            backend, init_method="env://", rank=world.rank, world_size=world.world_size,
            timeout=datetime.timedelta(seconds=timeout_s),
        )
        dist.barrier()  # every rank is there: a missing one fails here, within the timeout, not in the first step
    except (RuntimeError, ValueError, OSError) as e:
        cause = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DistributedError(
            f"rank {world.rank} of {world.world_size} could not reach the other processes at {where} within "
            f"{timeout_s:g} s ({cause}): are all ranks started, and is MASTER_ADDR an address every machine reaches?"
        ) from None


def stop() -> None:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def agree(world: World, error: BaseException | None) -> None:
    """Every rank learns whether any rank failed at a step they all take (reading the run, checking the data): the
    ones that failed raise their own error, the others a DistributedError naming the first that failed, so that no
    rank waits for one that has given up."""
    import torch.distributed as dist

    if not world.distributed:
        if error is not None:
            raise error
        return
    messages: list[Any] = [None] * world.world_size
    dist.all_gather_object(messages, None if error is None else str(error))
    if error is not None:
        raise error
    failed = [(rank, message) for rank, message in enumerate(messages) if message is not None]
    if failed:
        rank, message = failed[0]
        raise DistributedError(f"rank {rank} stopped: {message}")


def broadcast(world: World, value: Any) -> Any:
    """Rank 0's `value` on every rank."""
    import torch.distributed as dist

    if not world.distributed:
        return value
    box = [value if world.leader else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def mean_over_ranks(world: World, values: torch.Tensor) -> torch.Tensor:
    """The element-wise mean of `values` over the ranks (a float64 CPU tensor on the CPU, else on the device)."""
    import torch.distributed as dist

    if not world.distributed:
        return values
    total = values.clone()
    dist.all_reduce(total)
    return total / world.world_size


def record_failure(error: object) -> None:
    """Where torch's elastic agent started this process, leave it the error's one-line message (the file it names in
    TORCHELASTIC_ERROR_FILE), so that the launcher's report says why the rank stopped."""
    path = os.environ.get("TORCHELASTIC_ERROR_FILE")
    if not path:
        return
    try:
        with open(path, "w", encoding="utf-8") as f:
            json.dump({"message": str(error), "timestamp": int(time.time())}, f)
    except OSError:
        pass  # the report then gives the exit status alone


def failure_line(rank: int, failure: Any) -> str:
    """One line for the elastic agent's ProcessFailure of `rank`: the rank's own error message where it left one,
    else its signal or exit status, and what is left of the run."""
    message = failure.message if isinstance(failure.message, str) else json.dumps(failure.message)
    if failure.exitcode > 0 and failure.error_file_data.get("message"):
        return f"rank {rank}: {message}"
    how = (f"was killed by {failure.signal_name()}" if failure.exitcode < 0
           else f"exited with status {failure.exitcode} (its output above says why)")
    return (f"rank {rank} (pid {failure.pid}) {how}; the job stopped, the last checkpoint is intact and --resume "
            f"continues from it")


def launch_local(nproc: int, rank_args: Sequence[str], *, timeout_s: float) -> None:
    """Run `python -m lptpipe <rank_args>` as `nproc` ranks on this machine (torch's elastic launcher, with a c10d
    rendezvous on the loopback, no restarts), each with this process's environment; DistributedError with one line
    naming the rank that failed first.

    A rank that dies takes the others down: the agent sees it within a second and stops the rest.
    """
    import sys

    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    config = LaunchConfig(
        min_nodes=1,
        max_nodes=1,
        nproc_per_node=nproc,
        run_id=f"lptpipe-{uuid.uuid4().hex[:12]}",
        rdzv_backend="c10d",
        rdzv_endpoint="127.0.0.1:0",
        rdzv_timeout=int(timeout_s),
        max_restarts=0,
        monitor_interval=0.5,
        local_addr="127.0.0.1",
    )
    try:
        elastic_launch(config, sys.executable)("-m", "lptpipe", *rank_args)
    except ChildFailedError as e:
        # The agent stops the other ranks with SIGTERM once one failed: the cause is a rank that failed otherwise.
        failures = sorted(e.failures.items(), key=lambda item: (item[1].exitcode == -signal.SIGTERM,
                                                                 item[1].timestamp, item[0]))
        raise DistributedError(failure_line(*failures[0])) from None
