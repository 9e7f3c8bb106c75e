"""EfficientLPT checkpoints: the weights as safetensors, the config and normalisation as JSON in its metadata.

Nothing is ever unpickled: safetensors holds raw tensors and a JSON header, and a file that is not one (a torch
pickle, say) is refused before any of it is interpreted. A checkpoint is self-describing: load_checkpoint builds
the network from the stored config and normalisation and then fills in the weights, checking that every tensor
is there with the right shape and dtype and holds no NaN or inf. check_checkpoint makes the same checks without
building the weights (the expected tensors come from a network built on the meta device, the stored ones from the
file's header, and the values are read one tensor at a time), for commands that check before any work starts.

Metadata keys: "format" (FORMAT), "format_version" (FORMAT_VERSION), "config" (ModelConfig.to_dict as JSON),
"normalisation" (Normalisation.to_dict as JSON), plus whatever string pairs the caller adds (the trainer's
iteration, data, ...), and "recommended_settings" / "recommended_settings_chosen_on": the test-time settings the
network is best run with and where they were chosen (write_recommended_settings, read_recommended_settings).
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch.overrides import TorchFunctionMode

from lptpipe.atomic import atomic_write
from lptpipe.config_files import dotted_items, load_config_file
from lptpipe.errors import ConfigError
from lptpipe.model.config import ModelConfig
from lptpipe.model.efficientlpt import EfficientLPT, build_efficientlpt
from lptpipe.model.normalisation import Normalisation
from lptpipe.overrides import apply_overrides, split_override
from lptpipe.paths import path_kind

FORMAT = "lptpipe-efficientlpt"
FORMAT_VERSION = "1"
RESERVED_KEYS = ("format", "format_version", "config", "normalisation")
_LISTED = 8  # names shown per kind of mismatch; the rest are counted
# safetensors' header dtypes (those torch has) as torch dtypes; another is named as the header names it.
_HEADER_DTYPES = {
    "F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
    "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
    "BOOL": torch.bool,
}
# What a tensor must be: its shape and dtype (a torch dtype, or the header's name of one torch lacks).
TensorSpec = tuple[tuple[int, ...], torch.dtype | str]


def save_checkpoint(path: str | Path, model: EfficientLPT, *, metadata: Mapping[str, str] | None = None) -> None:
    """Write model's weights and buffers, its config and normalisation to path (atomically: temp file + rename).

    metadata: extra string pairs; the reserved keys (RESERVED_KEYS) may not be among them.
    """
    path = Path(path)
    extra = dict(metadata or {})
    clash = sorted(set(extra) & set(RESERVED_KEYS))
    if clash:
        raise ValueError(f"checkpoint metadata keys {clash} are reserved")
    bad = [k for k, v in extra.items() if not isinstance(k, str) or not isinstance(v, str)]
    if bad:
        raise ValueError(f"checkpoint metadata must map strings to strings; not so for {bad}")
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": json.dumps(model.config.to_dict(), sort_keys=True),
        "normalisation": json.dumps(model.normalisation.to_dict(), sort_keys=True),
        **extra,
    }
    tensors = {name: t.detach().to("cpu").contiguous() for name, t in model.state_dict().items()}
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(temporary: Path) -> None:
        save_file(tensors, str(temporary), metadata=header)
        # safetensors creates the file 0600; give it the permissions any other file written here would get.
        os.chmod(temporary, 0o666 & ~_umask())

    atomic_write(path, write, tmp=path.with_name(f".{path.name}.{os.getpid()}.tmp"))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _open_metadata(path: Path) -> dict[str, str]:
    kind = path_kind(path)
    if kind == "missing":
        raise ConfigError(f"{path}: checkpoint file not found")
    if kind != "file":  # a FIFO is never opened: reading one would wait for a writer forever
        raise ConfigError(f"{path}: is a {kind}, not a checkpoint file")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata()
    except (SafetensorError, OSError, ValueError) as e:
        raise ConfigError(f"{path}: not a safetensors file ({e}); lptpipe checkpoints are .safetensors") from None
    if not metadata or metadata.get("format") != FORMAT:
        raise ConfigError(
            f"{path}: a safetensors file but not an lptpipe EfficientLPT checkpoint (its metadata has no "
            f"format = {FORMAT!r}); save one with lptpipe.model.checkpoint.save_checkpoint"
        )
    if metadata.get("format_version") != FORMAT_VERSION:
        raise ConfigError(f"{path}: checkpoint format version {metadata.get('format_version')!r}, this lptpipe "
                          f"reads version {FORMAT_VERSION}")
    return dict(metadata)


def read_checkpoint_metadata(path: str | Path) -> dict[str, str]:
    """All metadata of a checkpoint (config and normalisation as JSON strings among them), tensors unread."""
    return _open_metadata(Path(path))


def read_checkpoint_config(path: str | Path) -> tuple[ModelConfig, Normalisation]:
    """The config and normalisation a checkpoint stores, tensors unread."""
    path = Path(path)
    metadata = _open_metadata(path)
    parsed = {}
    for key in ("config", "normalisation"):
        if key not in metadata:
            raise ConfigError(f"{path}: checkpoint metadata has no {key!r}")
        try:
            parsed[key] = json.loads(metadata[key])
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path}: checkpoint metadata {key!r} is not valid JSON ({e})") from None
    try:
        return ModelConfig.from_dict(parsed["config"]), Normalisation.from_dict(parsed["normalisation"])
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


# Fields that choose the input size, training targets, samples and losses or test-time selection, not what a weight
# computes: a run started --init-from a checkpoint may change them (e.g. refit the RPN's anchor assignment to the
# objects' sizes) and keep every weight. Widths, anchors, RoI levels and the cascade's delta scales are not among
# them. The input size is: every tensor is a convolution, a norm or a per-RoI layer, so the same weights run at any
# size, and a run that changes it fine-tunes them to objects that cover other pixel counts (anchors stay in pixels).
RETUNABLE_FIELDS = frozenset(
    {"input_height", "input_width"}
    | {f"semantic_head.{k}" for k in ("ohem_fraction", "loss_weight")}
    | {
        f"rpn.{k}"
        for k in (
            "pre_nms_top_n_train", "post_nms_top_n_train", "pre_nms_top_n_test", "post_nms_top_n_test",
            "nms_thresh", "min_size", "batch_size_per_image", "positive_fraction", "pos_iou_thresh",
            "neg_iou_thresh", "min_pos_iou", "smooth_l1_beta",
        )
    }
    | {
        f"htc.{k}"
        for k in (
            "stage_iou_thresholds", "stage_loss_weights", "rois_per_image", "positive_fraction", "score_thresh",
            "nms_thresh", "detections_per_image",
        )
    }
    | {
        f"fusion.{k}"
        for k in (
            "score_thresh", "overlap_thresh", "min_stuff_area", "reference_height", "reference_width",
            "mask_thresh", "confine_to_box",
        )
    }
)


def config_differences(a: ModelConfig, b: ModelConfig) -> list[str]:
    """'field: a vs b' for every field (dotted) where two configs differ."""
    fa, fb = dotted_items(a.to_dict()), dotted_items(b.to_dict())
    return [f"{k}: {fa.get(k)!r} vs {fb.get(k)!r}" for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)]


def weight_differences(a: ModelConfig, b: ModelConfig) -> list[str]:
    """config_differences outside RETUNABLE_FIELDS: those that make a's weights mean something else in b."""
    return [d for d in config_differences(a, b) if d.split(":", 1)[0] not in RETUNABLE_FIELDS]


def _listing(names: list[str]) -> str:
    shown = ", ".join(names[:_LISTED])
    return shown + (f" and {len(names) - _LISTED} more" if len(names) > _LISTED else "")


def _shape(shape: tuple[int, ...]) -> str:
    return "(" + ", ".join(str(n) for n in shape) + ")"


def _dtype(dtype: torch.dtype | str) -> str:
    return str(dtype).removeprefix("torch.")


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


class _SkipFillsOnMeta(TorchFunctionMode):
    """In-place initialisers do nothing to meta tensors: they change no shape or dtype, and running them there goes
    through torch's Python reference kernels, whose first use imports torch._dynamo (seconds, on every command)."""

    FILLS = frozenset({
        "normal_", "uniform_", "trunc_normal_", "kaiming_uniform_", "kaiming_normal_", "xavier_uniform_",
        "xavier_normal_", "constant_", "zeros_", "ones_", "fill_", "zero_", "copy_",
    })

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        target = args[0] if args else kwargs.get("tensor")
        if getattr(func, "__name__", "") in self.FILLS and isinstance(target, torch.Tensor) and target.is_meta:
            return target
        return func(*args, **kwargs)


def expected_tensors(config: ModelConfig, normalisation: Normalisation) -> dict[str, TensorSpec]:
    """Name -> (shape, dtype) of every tensor of the network `config` describes, from a network built on the meta
    device: no weight is allocated (B5's 79 M parameters take well under a second)."""
    with torch.random.fork_rng(devices=[]), torch.device("meta"), _SkipFillsOnMeta():
        model = build_efficientlpt(config, normalisation)
    return {name: (tuple(t.shape), t.dtype) for name, t in model.state_dict().items()}


def stored_tensors(path: str | Path) -> dict[str, TensorSpec]:
    """Name -> (shape, dtype) of every tensor of a safetensors file, from its header (no tensor is read)."""
    with safe_open(str(path), framework="pt") as f:
        slices = {name: f.get_slice(name) for name in f.keys()}
        return {
            name: (tuple(s.get_shape()), _HEADER_DTYPES.get(s.get_dtype(), s.get_dtype())) for name, s in slices.items()
        }


def fit_problems(config_name: str, expected: Mapping[str, TensorSpec], stored: Mapping[str, TensorSpec]) -> list[str]:
    """What keeps the stored tensors from filling the expected ones, one phrase per kind of problem (empty: they
    fit): missing and unexpected names, then each tensor of another shape or dtype."""
    given = f"the configuration {config_name!r}"
    missing = sorted(set(expected) - set(stored))
    unexpected = sorted(set(stored) - set(expected))
    problems = []
    if missing:
        problems.append(f"missing {_count(len(missing), 'tensor')} that {given} has: {_listing(missing)}")
    if unexpected:
        problems.append(f"{_count(len(unexpected), 'unexpected tensor')}, which {given} does not have: "
                        f"{_listing(unexpected)}")
    mismatched = []
    for name in sorted(set(expected) & set(stored)):
        (shape, dtype), (stored_shape, stored_dtype) = expected[name], stored[name]
        if stored_shape != shape:
            mismatched.append(f"tensor {name!r} has shape {_shape(stored_shape)}, {given} gives {_shape(shape)}")
        elif stored_dtype != dtype:
            mismatched.append(f"tensor {name!r} is {_dtype(stored_dtype)}, {given} gives {_dtype(dtype)}")
    problems += mismatched[:_LISTED]
    if len(mismatched) > _LISTED:
        problems.append(f"and {_count(len(mismatched) - _LISTED, 'more tensor')} of another shape or dtype")
    return problems


def nonfinite_problem(name: str, tensor: torch.Tensor) -> str | None:
    """"tensor 'x' holds NaN (3 values)" (and / or inf) where a floating tensor holds any; None otherwise."""
    if not tensor.is_floating_point():
        return None
    # numpy's isfinite, several times faster here than torch's per-tensor ops; numpy has no bfloat16.
    values = (tensor.float() if tensor.dtype == torch.bfloat16 else tensor).numpy()
    if np.isfinite(values).all():
        return None
    nan, inf = int(np.isnan(values).sum()), int(np.isinf(values).sum())
    held = [f"{kind} ({_count(n, 'value')})" for kind, n in (("NaN", nan), ("inf", inf)) if n]
    return f"tensor {name!r} holds " + " and ".join(held)


def _raise_nonfinite(path: Path, problems: list[str]) -> None:
    if problems:
        more = len(problems) - _LISTED
        shown = problems[:_LISTED] + ([f"and {_count(more, 'more tensor')} with NaN or inf"] if more > 0 else [])
        raise ConfigError(f"{path}: " + "; ".join(shown))


def check_checkpoint(path: str | Path) -> tuple[ModelConfig, Normalisation]:
    """The config and normalisation of a checkpoint, checked as load_checkpoint checks it, without building its
    weights: every tensor's name, shape and dtype against the network its config describes, and every value
    finite (read one tensor at a time, so memory holds one tensor). ConfigError naming the file and the problem."""
    path = Path(path)
    config, normalisation = read_checkpoint_config(path)
    try:
        stored = stored_tensors(path)
    except (SafetensorError, OSError, ValueError) as e:
        raise ConfigError(f"{path}: unreadable tensors ({e})") from None
    problems = fit_problems(config.name, expected_tensors(config, normalisation), stored)
    if problems:
        raise ConfigError(f"{path}: " + "; ".join(problems))
    nonfinite = []
    try:
        with safe_open(str(path), framework="pt") as f:
            for name in sorted(f.keys()):
                problem = nonfinite_problem(name, f.get_tensor(name))
                if problem:
                    nonfinite.append(problem)
    except (SafetensorError, OSError, ValueError) as e:
        raise ConfigError(f"{path}: unreadable tensors ({e})") from None
    _raise_nonfinite(path, nonfinite)
    return config, normalisation


def load_checkpoint(
    path: str | Path,
    *,
    device: str | torch.device = "cpu",
    expected_config: ModelConfig | None = None,
    retune: bool = False,
) -> EfficientLPT:
    """The network a checkpoint describes, with its weights, on `device`, in eval mode.

    Every tensor must have the name, shape and dtype the network has, and hold no NaN or inf (ConfigError naming it).
    expected_config: when given, the stored config must equal it (ConfigError listing the differing fields).
    retune: the stored config may also differ from expected_config in RETUNABLE_FIELDS; the network is then built
    with expected_config and the checkpoint's weights.
    The caller's torch RNG state is left as it was (building the network draws random initial weights).
    """
    path = Path(path)
    config, normalisation = read_checkpoint_config(path)
    if expected_config is not None and config != expected_config:
        differences = (weight_differences if retune else config_differences)(config, expected_config)
        if differences:
            raise ConfigError(f"{path}: the checkpoint's config {config.name!r} differs from the expected "
                              f"{expected_config.name!r}: " + "; ".join(differences))
        config = expected_config
    with torch.random.fork_rng(devices=[]):
        model = build_efficientlpt(config, normalisation)
    expected = {name: (tuple(t.shape), t.dtype) for name, t in model.state_dict().items()}
    try:
        problems = fit_problems(config.name, expected, stored_tensors(path))
        if problems:
            raise ConfigError(f"{path}: " + "; ".join(problems))
        tensors = load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError) as e:
        raise ConfigError(f"{path}: unreadable tensors ({e})") from None
    _raise_nonfinite(path, [p for name in sorted(tensors) if (p := nonfinite_problem(name, tensors[name]))])
    model.load_state_dict(tensors, strict=True)
    return model.to(device).eval()


# Recommended settings -------------------------------------------------------------------------------------------------

RECOMMENDED_KEY = "recommended_settings"  # JSON list of --set strings ("section.key=value")
RECOMMENDED_CHOSEN_ON_KEY = "recommended_settings_chosen_on"  # where they were chosen, in a few words
# What a checkpoint may not recommend, and why: `lptpipe run` applies a recommendation unasked. The vote is
# lptpipe.workdir.FUTURE_DATA_PARAMS' (a layer this one cannot import; tests/commands/test_commands_recommended.py
# holds the two together).
NOT_RECOMMENDABLE = {
    "stitch.later_view_vote": "the later-view vote reads later scans (future data, which the challenge forbids), so "
                              "only a user's own --set may turn it on",
    "infer.backend": "recommended settings apply to the model backend only, so they cannot choose it",
}


@dataclass(frozen=True)
class RecommendedSettings:
    """The test-time settings a checkpoint recommends for its network (--set strings, applied in order before the
    user's own), and where they were chosen."""

    settings: tuple[str, ...]
    chosen_on: str


def check_recommended_settings(settings: Sequence[str], defaults: Mapping[str, Mapping[str, Any]] | None = None
                               ) -> None:
    """ConfigError unless every entry is a --set string that apply_overrides takes against `defaults` (None: the
    installed manifests/stages.toml) and names no NOT_RECOMMENDABLE parameter."""
    stage_defaults = defaults if defaults is not None else load_config_file("stages.toml")
    for text in settings:
        if not isinstance(text, str):
            raise ConfigError(f"recommended setting {text!r} is not a \"section.key=value\" string")
        try:
            section, keys, _ = split_override(text)
            apply_overrides(stage_defaults, [text])
        except ConfigError as e:
            raise ConfigError(f"recommended setting {text!r} is not one this lptpipe takes ({e})") from None
        reason = NOT_RECOMMENDABLE.get(".".join([section, *keys]))
        if reason:
            raise ConfigError(f"recommends {text!r}, which a checkpoint may not: {reason}")


def read_recommended_settings(path: str | Path, defaults: Mapping[str, Mapping[str, Any]] | None = None
                              ) -> RecommendedSettings | None:
    """The settings a checkpoint recommends, checked (check_recommended_settings); None where it recommends none,
    as every model `lptpipe train` makes. ConfigError naming the file otherwise."""
    path = Path(path)
    metadata = _open_metadata(path)
    raw = metadata.get(RECOMMENDED_KEY)
    if raw is None:
        return None
    try:
        settings = json.loads(raw)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: checkpoint metadata {RECOMMENDED_KEY!r} is not valid JSON ({e})") from None
    if not isinstance(settings, list) or not all(isinstance(s, str) for s in settings):
        raise ConfigError(f"{path}: checkpoint metadata {RECOMMENDED_KEY!r} must be a JSON list of "
                          f"\"section.key=value\" strings, got {raw[:200]!r}")
    try:
        check_recommended_settings(settings, defaults)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    if not settings:
        return None
    return RecommendedSettings(tuple(settings), metadata.get(RECOMMENDED_CHOSEN_ON_KEY, ""))


def write_recommended_settings(
    source: str | Path,
    target: str | Path,
    settings: Sequence[str],
    chosen_on: str,
    defaults: Mapping[str, Mapping[str, Any]] | None = None,
) -> None:
    """Write `target`: the checkpoint `source` recommending `settings` (checked: check_recommended_settings),
    chosen on `chosen_on`; no settings: recommending none. Atomic; source and target may be one file.

    The tensors and the other metadata stay as they are, byte for byte: the safetensors header is rewritten
    (keys sorted) and the data after it copied. So the same source and settings give the same bytes, which
    safetensors' own writer does not promise (it orders the metadata at random), and the shipped model's
    recorded sha256 survives a second stamp.
    """
    source, target = Path(source), Path(target)
    _open_metadata(source)  # an lptpipe checkpoint, of this format version
    settings = list(settings)
    check_recommended_settings(settings, defaults)
    if settings and not chosen_on.strip():
        raise ConfigError("recommended settings need a chosen_on: where they were chosen (which worlds)")
    with open(source, "rb") as f:
        (size,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(size))
        data = f.read()
    metadata = {k: v for k, v in header.pop("__metadata__", {}).items()
                if k not in (RECOMMENDED_KEY, RECOMMENDED_CHOSEN_ON_KEY)}
    if settings:
        metadata[RECOMMENDED_KEY] = json.dumps(settings)
        metadata[RECOMMENDED_CHOSEN_ON_KEY] = chosen_on
    text = json.dumps({"__metadata__": metadata, **header}, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the data starts 8-byte aligned, as safetensors writes it

    def write(temporary: Path) -> None:
        temporary.write_bytes(struct.pack("<Q", len(text)) + text + data)
        os.chmod(temporary, 0o666 & ~_umask())

    atomic_write(target, write, tmp=target.with_name(f".{target.name}.{os.getpid()}.tmp"))
