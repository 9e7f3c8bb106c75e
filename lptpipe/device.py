"""The torch device a setting names, and whether this machine has it: one parse and one check for training and
inference."""

from __future__ import annotations

import torch

from lptpipe.errors import ConfigError


def parse_torch_device(spec: str, expected: str) -> torch.device:
    """`spec` as a torch device of type cpu or cuda, else a ConfigError "<expected>, got <spec>"."""
    try:
        parsed = torch.device(spec)
    except (RuntimeError, TypeError) as e:
        raise ConfigError(f"{expected}, got {spec!r} ({e})") from None
    if parsed.type not in ("cpu", "cuda"):
        raise ConfigError(f"{expected}, got {spec!r}")
    return parsed


def usable_device(device: torch.device, setting: str) -> torch.device:
    """`device` if this machine has it, else a ConfigError that names `setting` (e.g. "--device cuda:7").

    torch itself accepts any cuda:N and fails only at the first tensor moved there, with "invalid device ordinal",
    after a checkpoint was read or a dataset scanned; this says up front which devices there are."""
    if device.type != "cuda":
        return device
    if not torch.cuda.is_available():
        raise ConfigError(f"{setting}: CUDA is not available on this machine (no usable CUDA device for torch "
                          f"{torch.__version__}); use cpu")
    count = torch.cuda.device_count()
    if device.index is not None and device.index >= count:
        raise ConfigError(f"{setting}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
    return device
