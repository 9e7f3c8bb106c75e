"""Training checkpoints: weights, optimiser momentum, iteration, RNG and data-order position, with no pickle.

RUN/checkpoints/iter_<N>/ holds
  model.safetensors      the network (lptpipe.model.checkpoint.save_checkpoint: weights + config + normalisation)
  optimizer.safetensors  SGD momentum buffers, keyed by parameter name
  state.json             iteration, learning rate, sampler position, RNG states, GradScaler state and the
                         sha256 of the two tensor files
A checkpoint is written into a temporary folder that is renamed into place; RUN/checkpoints/latest.json,
replaced atomically afterwards, is the commit point. Older checkpoints are deleted once a newer one is
committed, so a run keeps its last checkpoint (and, at the end, the final one and RUN/model.safetensors).
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from torch import nn

from lptpipe.atomic import WriteError, as_os_error, atomic_write_text, fsync_dir, fsync_file
from lptpipe.errors import ConfigError

CHECKPOINTS_DIR = "checkpoints"
LATEST = "latest.json"
MODEL_FILE = "model.safetensors"
OPTIMIZER_FILE = "optimizer.safetensors"
STATE_FILE = "state.json"
STATE_FORMAT = "lptpipe-train-state/1"
MOMENTUM_PREFIX = "momentum."


def checkpoint_name(iteration: int) -> str:
    return f"iter_{iteration:07d}"


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


# ------------------------------------------------------------------------------------------------
# RNG and optimiser state


def rng_state() -> dict[str, Any]:
    """The global torch RNG states (CPU, and every CUDA device if CUDA is in use), JSON-ready."""
    state: dict[str, Any] = {"torch": base64.b64encode(torch.get_rng_state().numpy().tobytes()).decode("ascii")}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = [base64.b64encode(s.numpy().tobytes()).decode("ascii") for s in torch.cuda.get_rng_state_all()]
    return state


def _state_tensor(text: str) -> torch.Tensor:
    return torch.frombuffer(bytearray(base64.b64decode(text, validate=True)), dtype=torch.uint8)


def check_rng_state(state: Any, path: Path) -> None:
    """ConfigError naming `path` unless `state` is an RNG record that restore_rng_state can restore.

    The CPU state is tried on a forked RNG (torch alone knows which bytes it accepts); CUDA states are checked
    for their encoding only, since this machine may have no GPU to try them on.
    """
    if not isinstance(state, dict) or not isinstance(state.get("torch"), str):
        raise ConfigError(f"{path}: damaged training state: 'rng' holds no torch RNG state")
    cuda = state.get("cuda", [])
    if not isinstance(cuda, list) or not all(isinstance(s, str) for s in cuda):
        raise ConfigError(f"{path}: damaged training state: 'rng.cuda' is not a list of RNG states")
    try:
        for text in cuda:
            _state_tensor(text)
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(_state_tensor(state["torch"]))
    except (binascii.Error, ValueError, RuntimeError) as e:
        raise ConfigError(f"{path}: damaged training state: its RNG state cannot be restored ({e})") from None


def restore_rng_state(state: dict[str, Any], path: Path) -> None:
    """Restore the RNG states of rng_state(); ConfigError naming `path` (the state file) if they do not fit."""
    check_rng_state(state, path)
    try:
        torch.set_rng_state(_state_tensor(state["torch"]))
        if "cuda" in state and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([_state_tensor(s) for s in state["cuda"]])
    except (ValueError, RuntimeError) as e:
        raise ConfigError(f"{path}: damaged training state: its RNG state cannot be restored ({e})") from None


def momentum_tensors(model: nn.Module, optimizer: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    """The SGD momentum buffer of every parameter that has one, by parameter name, on the CPU."""
    out = {}
    for name, param in model.named_parameters():
        buffer = optimizer.state.get(param, {}).get("momentum_buffer")
        if buffer is not None:
            out[MOMENTUM_PREFIX + name] = buffer.detach().to("cpu").contiguous()
    return out


def restore_momentum(model: nn.Module, optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], path: Path):
    params = dict(model.named_parameters())
    unknown = sorted(k for k in tensors if not k.startswith(MOMENTUM_PREFIX) or k[len(MOMENTUM_PREFIX) :] not in params)
    if unknown:
        raise ConfigError(f"{path}: momentum for parameters the model does not have: {', '.join(unknown[:5])}")
    for key, value in tensors.items():
        param = params[key[len(MOMENTUM_PREFIX) :]]
        if value.shape != param.shape:
            raise ConfigError(
                f"{path}: momentum {key} has shape {list(value.shape)}, the parameter {list(param.shape)}"
            )
        optimizer.state[param]["momentum_buffer"] = value.to(device=param.device, dtype=param.dtype).clone()


# ------------------------------------------------------------------------------------------------
# Writing and reading checkpoints


def save_training_checkpoint(
    run_dir: Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    state: dict[str, Any],
    *,
    metadata: dict[str, str],
) -> Path:
    """Write checkpoint `state["iteration"]` atomically, commit it as the latest and delete older ones."""
    from safetensors.torch import save_file

    from lptpipe.model.checkpoint import save_checkpoint

    root = run_dir / CHECKPOINTS_DIR
    root.mkdir(parents=True, exist_ok=True)
    name = checkpoint_name(int(state["iteration"]))
    tmp = root / f".tmp-{name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        save_checkpoint(tmp / MODEL_FILE, model, metadata=metadata)
        save_file(momentum_tensors(model, optimizer), str(tmp / OPTIMIZER_FILE))
        record = {
            "format": STATE_FORMAT,
            **state,
            "sha256": {MODEL_FILE: sha256(tmp / MODEL_FILE), OPTIMIZER_FILE: sha256(tmp / OPTIMIZER_FILE)},
        }
        (tmp / STATE_FILE).write_text(json.dumps(record, indent=1, sort_keys=True) + "\n", encoding="utf-8")
        for file in (MODEL_FILE, OPTIMIZER_FILE, STATE_FILE):
            fsync_file(tmp / file)
        final = root / name
        if final.exists():  # left by a run killed between this rename and the commit below
            shutil.rmtree(final)
        os.replace(tmp, final)
        fsync_dir(root)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        cause = as_os_error(e)
        if cause is not None:  # a full or read-only disk: name the checkpoint, not the temporary folder just removed
            raise WriteError(root / name, cause) from e
        raise
    atomic_write_text(root / LATEST, json.dumps({"checkpoint": name, "iteration": int(state["iteration"])}) + "\n")
    for old in root.iterdir():
        if old.name != name and old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
    return final


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The committed latest checkpoint folder of a run, or None if it has none."""
    pointer = run_dir / CHECKPOINTS_DIR / LATEST
    if not pointer.is_file():
        return None
    try:
        name = json.loads(pointer.read_text(encoding="utf-8"))["checkpoint"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"{pointer}: unreadable checkpoint pointer ({e})") from e
    folder = run_dir / CHECKPOINTS_DIR / str(name)
    if not folder.is_dir():
        raise ConfigError(f"{pointer}: points at {folder}, which does not exist")
    return folder


def read_training_state(folder: Path) -> dict[str, Any]:
    """state.json of a checkpoint folder, after checking that its tensor files are the ones it was written with."""
    path = folder / STATE_FILE
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: unreadable training state ({e})") from e
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise ConfigError(f"{path}: not a training state of format {STATE_FORMAT}")
    _check_state_record(state, path)
    for file, digest in state["sha256"].items():
        if not (folder / file).is_file():
            raise ConfigError(f"{folder / file}: missing from the checkpoint")
        if sha256(folder / file) != digest:
            raise ConfigError(f"{folder / file}: content differs from the checkpoint's record (corrupt file?)")
    return state


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _check_state_record(state: dict[str, Any], path: Path) -> None:
    """What a resume reads from state.json is there and of its type, so a hand-edited file is an error naming
    it and the field, not a KeyError or a RuntimeError deep in the loop."""
    if not _is_count(state.get("iteration")):
        raise ConfigError(f"{path}: damaged training state: 'iteration' must be a non-negative integer, got "
                          f"{state.get('iteration')!r}")
    sampler = state.get("sampler")
    if not isinstance(sampler, dict):
        raise ConfigError(f"{path}: damaged training state: no 'sampler' (the data order's position)")
    bad = [key for key in ("num_items", "batch_size") if not _is_count(sampler.get(key))]
    if bad:
        raise ConfigError(f"{path}: damaged training state: sampler.{', sampler.'.join(bad)} must be "
                          f"non-negative integers")
    digests = state.get("sha256")
    if not isinstance(digests, dict) or set(digests) != {MODEL_FILE, OPTIMIZER_FILE}:
        raise ConfigError(f"{path}: damaged training state: 'sha256' must hold the digests of {MODEL_FILE} and "
                          f"{OPTIMIZER_FILE}")
    if not isinstance(state.get("grad_scaler"), dict | None):
        raise ConfigError(f"{path}: damaged training state: 'grad_scaler' must be a table or null")
    check_rng_state(state.get("rng"), path)


def read_momentum(folder: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(folder / OPTIMIZER_FILE), device="cpu")


def remove_stale_temporaries(run_dir: Path) -> None:
    """Delete half-written checkpoint folders of a run that was killed while writing one."""
    root = run_dir / CHECKPOINTS_DIR
    if root.is_dir():
        for entry in root.iterdir():
            if entry.name.startswith(".tmp-") and entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)
            elif entry.name.startswith(".tmp-"):
                entry.unlink(missing_ok=True)
