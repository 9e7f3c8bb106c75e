"""Initialising the backbone from an ImageNet EfficientNet state dict in timm's `tf_efficientnet_*` layout.

The backbone (lptpipe.model.efficientnet.EfficientNetFeatures) names its parameters as timm does, so the
dense part maps by name. Dropped on purpose, as in EfficientLPS: squeeze-and-excitation (the modified
backbone has none), the classifier (no pooling or classifier here) and the stem conv (timm's takes 3 RGB
channels; ours takes the PCM's output or the 5 range-image channels, so it is re-initialised). Everything
else that does not fit (a missing tensor, an unexpected one, a shape that differs) is listed, never
silently skipped.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from lptpipe.errors import ConfigError

# Source names dropped by design, with the reason the report gives.
DROPPED_BY_DESIGN: tuple[tuple[re.Pattern[str], str], ...] = (
    (re.compile(r"^blocks\.\d+\.\d+\.se\."), "squeeze-and-excitation (not in the modified backbone)"),
    (re.compile(r"^classifier\."), "ImageNet classifier (not in the backbone)"),
    (re.compile(r"^conv_stem\.weight$"), "stem conv (re-initialised: the input is the PCM / range image, not RGB)"),
)


@dataclass
class ImagenetInitReport:
    """What an ImageNet state dict did to the backbone."""

    loaded: list[str] = field(default_factory=list)  # backbone names copied from the state dict
    dropped: list[tuple[str, str]] = field(default_factory=list)  # (source name, why) dropped by design
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)  # name, src, ours
    unexpected: list[str] = field(default_factory=list)  # source names the backbone has no place for
    not_loaded: list[str] = field(default_factory=list)  # backbone names left at their initialisation

    def summary(self, source: str | Path) -> str:
        """A readable account: counts, then every tensor that did not load and why."""
        lines = [
            f"ImageNet init from {source}: {len(self.loaded)} backbone tensors loaded, "
            f"{len(self.dropped)} dropped by design, {len(self.mismatched)} shape mismatches, "
            f"{len(self.unexpected)} unexpected, {len(self.not_loaded)} backbone tensors not loaded"
        ]
        lines += [f"  dropped     {name}: {why}" for name, why in self.dropped if not why.startswith("squeeze")]
        se = sum(1 for _, why in self.dropped if why.startswith("squeeze"))
        if se:
            lines.append(f"  dropped     {se} squeeze-and-excitation tensors (blocks.*.*.se.*)")
        lines += [f"  mismatched  {name}: state dict {list(a)} vs backbone {list(b)}" for name, a, b in self.mismatched]
        lines += [f"  unexpected  {name}" for name in self.unexpected]
        lines += [f"  not loaded  {name}" for name in self.not_loaded]
        return "\n".join(lines)


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A state dict from .safetensors, or from a plain torch file read with weights_only=True (no pickle code).

    A file holding {"state_dict": {...}} or {"model": {...}} (a common checkpoint wrapper) is unwrapped.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: ImageNet state dict not found")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path), device="cpu")
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # any reader failure means the user's file does not fit
        raise ConfigError(f"{path}: cannot read an ImageNet state dict ({type(e).__name__}: {e})") from e
    if isinstance(state, dict):
        for wrapper in ("state_dict", "model"):
            if isinstance(state.get(wrapper), dict):
                state = state[wrapper]
                break
    if not isinstance(state, dict) or not state or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise ConfigError(f"{path}: not a state dict (expected a mapping of parameter names to tensors)")
    return state


def dropped_reason(name: str) -> str | None:
    for pattern, why in DROPPED_BY_DESIGN:
        if pattern.search(name):
            return why
    return None


def load_imagenet_backbone(backbone: nn.Module, state: dict[str, torch.Tensor]) -> ImagenetInitReport:
    """Copy the tensors of a timm-layout state dict into the backbone's parameters and buffers, in place."""
    report = ImagenetInitReport()
    targets = backbone.state_dict()
    matched: set[str] = set()
    updates: dict[str, torch.Tensor] = {}
    for name in sorted(state):
        why = dropped_reason(name)
        if why is not None:
            report.dropped.append((name, why))
            continue
        if name not in targets:
            report.unexpected.append(name)
            continue
        source, target = state[name], targets[name]
        if tuple(source.shape) != tuple(target.shape):
            report.mismatched.append((name, tuple(source.shape), tuple(target.shape)))
            continue
        updates[name] = source.to(dtype=target.dtype)
        matched.add(name)
    with torch.no_grad():
        for name, value in updates.items():
            targets[name].copy_(value)
    report.loaded = sorted(matched)
    report.not_loaded = sorted(set(targets) - matched)
    return report


def init_backbone_from_imagenet(backbone: nn.Module, path: str | Path) -> ImagenetInitReport:
    """Read the state dict at `path` and load it into the backbone; ConfigError if nothing of it fits."""
    report = load_imagenet_backbone(backbone, read_state_dict(path))
    if not report.loaded:
        raise ConfigError(
            f"{path}: no tensor of this state dict fits the backbone (is it timm's tf_efficientnet_* layout "
            f"of the right variant?)\n{ImagenetInitReport.summary(report, path)}"
        )
    return report
