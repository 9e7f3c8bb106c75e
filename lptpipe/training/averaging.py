"""Weight averaging of trained checkpoints (a "model soup", Wortsman et al. 2022; SWA, Izmailov et al. 2018).

Runs that start from the same model and train on by the same schedule end near each other in weight space, and
their weights' mean is often a better model than any one of them: the noise of each run's last steps averages
out. Only networks of the same config and input normalisation can be averaged: the mean of weights that mean
different things is nothing. Every floating tensor, BatchNorm running statistics included, is the mean of the
members' (computed in float64); an integer buffer (BatchNorm's num_batches_tracked, unused in eval mode) takes
the largest member's value.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import torch

from lptpipe.errors import ConfigError
from lptpipe.model.checkpoint import (
    RESERVED_KEYS,
    config_differences,
    load_checkpoint,
    read_checkpoint_metadata,
    save_checkpoint,
)
from lptpipe.model.efficientlpt import EfficientLPT
from lptpipe.training.checkpointing import sha256

AVERAGED_FROM_KEY = "averaged_from"


def average_state_dicts(states: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The element-wise mean of state dicts with the same names and shapes (integer buffers: the largest value)."""
    if not states:
        raise ValueError("nothing to average")
    names = list(states[0])
    for i, state in enumerate(states[1:], start=1):
        if list(state) != names:
            raise ValueError(f"state dict {i} holds other tensors than state dict 0")
    averaged = {}
    for name in names:
        members = [state[name] for state in states]
        first = members[0]
        if any(m.shape != first.shape for m in members):
            raise ValueError(f"{name}: shapes differ, {[tuple(m.shape) for m in members]}")
        if first.is_floating_point():
            total = torch.zeros(first.shape, dtype=torch.float64)
            for member in members:
                total += member.detach().to("cpu", torch.float64)
            averaged[name] = (total / len(members)).to(first.dtype)
        else:
            averaged[name] = torch.stack([m.detach().cpu() for m in members]).amax(dim=0)
    return averaged


def average_checkpoints(paths: Sequence[str | Path]) -> EfficientLPT:
    """The network whose weights are the mean of the checkpoints' (see the module docstring), in eval mode.

    ConfigError, naming the file, if fewer than two are given or one differs from the first in its config or
    input normalisation.
    """
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise ConfigError(f"averaging needs at least two checkpoints, got {len(paths)}")
    models = [load_checkpoint(p) for p in paths]
    reference, first = models[0], paths[0]
    for path, model in zip(paths[1:], models[1:], strict=True):
        differences = config_differences(reference.config, model.config)
        if differences:
            raise ConfigError(f"{path}: its config differs from {first}'s, so their weights cannot be averaged: "
                              + "; ".join(differences))
        if model.normalisation != reference.normalisation:
            raise ConfigError(f"{path}: its input normalisation differs from {first}'s ({model.normalisation} vs "
                              f"{reference.normalisation}), so their weights cannot be averaged")
    reference.load_state_dict(average_state_dicts([m.state_dict() for m in models]), strict=True)
    return reference.eval()


def distinct_members(paths: Sequence[str | Path]) -> list[str]:
    """The sha256 of each checkpoint; ConfigError naming them if two have the same content.

    A member given twice (or two copies of one file) would silently weigh double in the mean.
    """
    paths = [Path(p) for p in paths]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise ConfigError(f"{missing[0]}: checkpoint file not found")
    digests = [sha256(p) for p in paths]
    first_of: dict[str, Path] = {}
    for path, digest in zip(paths, digests, strict=True):
        if digest in first_of:
            same = "the same file" if first_of[digest].resolve() == path.resolve() else "the same content"
            raise ConfigError(f"{path}: {same} as {first_of[digest]} (sha256 {digest[:12]}...); each checkpoint "
                              f"may be averaged once")
        first_of[digest] = path
    return digests


def averaged_metadata(paths: Sequence[str | Path], digests: Sequence[str] | None = None) -> dict[str, str]:
    """What an averaged checkpoint records: its members and the metadata all of them share.

    Each member is {"file": its name, "sha256": its digest}: the digest tells members apart where every one is
    some run's model.safetensors, and no path of this machine enters the file. `digests`: the members' sha256,
    if known.
    """
    paths = [Path(p) for p in paths]
    digests = list(digests) if digests is not None else [sha256(p) for p in paths]
    member_metadata = [
        {k: v for k, v in read_checkpoint_metadata(p).items() if k not in RESERVED_KEYS} for p in paths
    ]
    shared = {
        key: value for key, value in member_metadata[0].items()
        if key != AVERAGED_FROM_KEY and all(m.get(key) == value for m in member_metadata[1:])
    }
    members = [
        {"file": p.name, "sha256": d} for p, d in zip(paths, digests, strict=True)
    ]
    return {**shared, AVERAGED_FROM_KEY: json.dumps(members)}


def write_average(paths: Sequence[str | Path], out: str | Path) -> EfficientLPT:
    """Average distinct checkpoints (distinct_members) and save the result to out (atomically), with
    averaged_metadata."""
    digests = distinct_members(paths)
    model = average_checkpoints(paths)
    save_checkpoint(out, model, metadata=averaged_metadata(paths, digests))
    return model
