"""Initialising the backbone from an ImageNet EfficientNet state dict in timm's `tf_efficientnet_*` layout.

The backbone (lptpipe.model.efficientnet.EfficientNetFeatures) names its parameters as timm does, so the
dense part maps by name. Dropped on purpose, as in EfficientLPS: squeeze-and-excitation (the modified
backbone has none), the classifier (no pooling or classifier here) and the stem conv (timm's takes 3 RGB
channels; ours takes the PCM's output or the 5 range-image channels, so it is re-initialised), and the
PCM (lptpipe's own module, not ImageNet's: its range mean and std are the run's input normalisation).
A missing tensor or an unexpected one is listed. A tensor of the right name that cannot be loaded (a
shape that differs: another variant or layout; an integer tensor where the backbone has a float one; NaN
or inf values) is refused by init_backbone_from_imagenet: a run half-initialised from the wrong file would
train on without a sign.
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Mapping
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
    (re.compile(r"^pcm\."), "proximity convolution module (not ImageNet's; its normalisation is the run's own)"),
)
LISTED = 5  # refused tensors named in an error; the rest are counted


@dataclass
class ImagenetInitReport:
    """What an ImageNet state dict did to the backbone."""

    loaded: list[str] = field(default_factory=list)  # backbone names copied from the state dict
    dropped: list[tuple[str, str]] = field(default_factory=list)  # (source name, why) dropped by design
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)  # name, src, ours
    unexpected: list[str] = field(default_factory=list)  # source names the backbone has no place for
    not_loaded: list[str] = field(default_factory=list)  # backbone names left at their initialisation
    bad_values: list[tuple[str, str]] = field(default_factory=list)  # (name, why): wrong dtype kind, NaN / inf

    def summary(self, source: str | Path) -> str:
        """A readable account: counts, then every tensor that did not load and why."""
        lines = [
            f"ImageNet init from {source}: {len(self.loaded)} backbone tensors loaded, "
            f"{len(self.dropped)} dropped by design, {len(self.mismatched)} shape mismatches, "
            f"{len(self.bad_values)} with unusable values, "
            f"{len(self.unexpected)} unexpected, {len(self.not_loaded)} backbone tensors not loaded"
        ]
        lines += [f"  dropped     {name}: {why}" for name, why in self.dropped if not why.startswith("squeeze")]
        se = sum(1 for _, why in self.dropped if why.startswith("squeeze"))
        if se:
            lines.append(f"  dropped     {se} squeeze-and-excitation tensors (blocks.*.*.se.*)")
        lines += [f"  mismatched  {name}: state dict {list(a)} vs backbone {list(b)}" for name, a, b in self.mismatched]
        lines += [f"  unusable    {name}: {why}" for name, why in self.bad_values]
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
    except pickle.UnpicklingError as e:
        raise ConfigError(_refused_pickle(path, e)) from None
    except Exception as e:  # any reader failure means the user's file does not fit
        if "weights_only" in str(e):
            raise ConfigError(_refused_pickle(path, e)) from None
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


def _refused_pickle(path: Path, error: Exception) -> str:
    # torch's own message advises weights_only=False, i.e. running the file's code: never an option here.
    found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", str(error))
    what = f"it pickles a Python object ({found.group(1)})" if found else "it is not a plain torch tensor file"
    return (
        f"{path}: torch.load(weights_only=True) refused it: {what}. lptpipe never unpickles objects; save the "
        f"state dict's tensors as .safetensors (safetensors.torch.save_file) or as a plain dict of tensors"
    )


def dropped_reason(name: str) -> str | None:
    for pattern, why in DROPPED_BY_DESIGN:
        if pattern.search(name):
            return why
    return None


def _value_problem(source: torch.Tensor, target: torch.Tensor) -> str | None:
    """Why `source` cannot stand in for `target` although its shape fits, or None."""
    if source.is_floating_point() != target.is_floating_point():
        kind = "a float" if target.is_floating_point() else "an integer"
        return f"{source.dtype} tensor where the backbone has {kind} one ({target.dtype})"
    if source.is_floating_point() and not bool(torch.isfinite(source).all()):
        return f"holds {int((~torch.isfinite(source)).sum())} NaN or inf values"
    return None


def plan_imagenet_init(
    targets: Mapping[str, torch.Tensor], state: Mapping[str, torch.Tensor]
) -> tuple[ImagenetInitReport, dict[str, torch.Tensor]]:
    """What loading `state` into a backbone whose state dict is `targets` does: the report and the tensors to copy.

    Only the targets' names, shapes and dtypes are read, so they may live on the meta device.
    """
    report = ImagenetInitReport()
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
        problem = _value_problem(source, target)
        if problem is not None:
            report.bad_values.append((name, problem))
            continue
        updates[name] = source.to(dtype=target.dtype)
    report.loaded = sorted(updates)
    report.not_loaded = sorted(set(targets) - set(updates))
    return report, updates


def load_imagenet_backbone(backbone: nn.Module, state: dict[str, torch.Tensor]) -> ImagenetInitReport:
    """Copy the tensors of a timm-layout state dict that fit into the backbone's parameters and buffers, in place;
    the report lists the rest (init_backbone_from_imagenet refuses a state dict with unfit tensors instead)."""
    targets = backbone.state_dict()
    report, updates = plan_imagenet_init(targets, state)
    with torch.no_grad():
        for name, value in updates.items():
            targets[name].copy_(value)
    return report


def refuse_unfit(report: ImagenetInitReport, path: str | Path) -> None:
    """ConfigError, naming the file and the first tensors, if any tensor of the state dict does not fit."""
    if report.mismatched:
        listed = "; ".join(f"{name}: state dict {list(a)} vs backbone {list(b)}"
                           for name, a, b in report.mismatched[:LISTED])
        more = f" (and {len(report.mismatched) - LISTED} more)" if len(report.mismatched) > LISTED else ""
        raise ConfigError(
            f"{path}: {len(report.mismatched)} tensor(s) of this ImageNet state dict have another shape than the "
            f"backbone's (is it timm's tf_efficientnet_* layout of the config's variant?): {listed}{more}"
        )
    if report.bad_values:
        listed = "; ".join(f"{name}: {why}" for name, why in report.bad_values[:LISTED])
        more = f" (and {len(report.bad_values) - LISTED} more)" if len(report.bad_values) > LISTED else ""
        raise ConfigError(f"{path}: {len(report.bad_values)} tensor(s) of this ImageNet state dict cannot "
                          f"initialise the backbone: {listed}{more}")
    if not report.loaded:
        raise ConfigError(
            f"{path}: no tensor of this state dict fits the backbone (is it timm's tf_efficientnet_* layout "
            f"of the right variant?)\n{report.summary(path)}"
        )


def check_imagenet_init(targets: Mapping[str, torch.Tensor], path: str | Path) -> ImagenetInitReport:
    """Read the state dict at `path` and check that it fits a backbone whose state dict is `targets`; no copy."""
    report, _ = plan_imagenet_init(targets, read_state_dict(path))
    refuse_unfit(report, path)
    return report


def init_backbone_from_imagenet(backbone: nn.Module, path: str | Path) -> ImagenetInitReport:
    """Read the state dict at `path` and load it into the backbone; ConfigError (and the backbone untouched) if
    a tensor does not fit or none does."""
    targets = backbone.state_dict()
    report, updates = plan_imagenet_init(targets, read_state_dict(path))
    refuse_unfit(report, path)
    with torch.no_grad():
        for name, value in updates.items():
            targets[name].copy_(value)
    return report
