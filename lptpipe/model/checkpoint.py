"""EfficientLPT checkpoints: the weights as safetensors, the config and normalisation as JSON in its metadata.

Nothing is ever unpickled: safetensors holds raw tensors and a JSON header, and a file that is not one (a torch
pickle, say) is refused before any of it is interpreted. A checkpoint is self-describing: load_checkpoint builds
the network from the stored config and normalisation and then fills in the weights, checking that every tensor
is there with the right shape.

Metadata keys: "format" (FORMAT), "format_version" (FORMAT_VERSION), "config" (ModelConfig.to_dict as JSON),
"normalisation" (Normalisation.to_dict as JSON), plus whatever string pairs the caller adds (the trainer's
iteration, data, ...).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from lptpipe.atomic import atomic_write
from lptpipe.config_files import dotted_items
from lptpipe.errors import ConfigError
from lptpipe.model.config import ModelConfig
from lptpipe.model.efficientlpt import EfficientLPT, build_efficientlpt
from lptpipe.model.normalisation import Normalisation

FORMAT = "lptpipe-efficientlpt"
FORMAT_VERSION = "1"
RESERVED_KEYS = ("format", "format_version", "config", "normalisation")
_LISTED = 8  # names shown per kind of mismatch; the rest are counted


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
    if not path.is_file():
        raise ConfigError(f"{path}: checkpoint file not found")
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


def _check_tensors(path: Path, model: EfficientLPT) -> None:
    expected = {name: tuple(t.shape) for name, t in model.state_dict().items()}
    with safe_open(str(path), framework="pt") as f:
        stored = {name: tuple(f.get_slice(name).get_shape()) for name in f.keys()}
    missing = sorted(set(expected) - set(stored))
    unexpected = sorted(set(stored) - set(expected))
    misshaped = sorted(n for n in set(expected) & set(stored) if expected[n] != stored[n])
    problems = []
    if missing:
        problems.append(f"{len(missing)} tensor(s) missing: {_listing(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected tensor(s): {_listing(unexpected)}")
    if misshaped:
        shapes = [f"{n} {list(stored[n])} (model {list(expected[n])})" for n in misshaped]
        problems.append(f"{len(misshaped)} tensor(s) of the wrong shape: {_listing(shapes)}")
    if problems:
        raise ConfigError(f"{path}: the weights do not fit the network its config describes ({model.config.name}): "
                          + "; ".join(problems))


def load_checkpoint(
    path: str | Path,
    *,
    device: str | torch.device = "cpu",
    expected_config: ModelConfig | None = None,
    retune: bool = False,
) -> EfficientLPT:
    """The network a checkpoint describes, with its weights, on `device`, in eval mode.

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
    _check_tensors(path, model)
    try:
        tensors = load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError) as e:
        raise ConfigError(f"{path}: unreadable tensors ({e})") from None
    wrong_kind = sorted(
        name for name, t in model.state_dict().items() if t.is_floating_point() != tensors[name].is_floating_point()
    )
    if wrong_kind:
        raise ConfigError(f"{path}: tensor(s) with a float / integer type where the network has the other: "
                          f"{_listing(wrong_kind)}")
    model.load_state_dict(tensors, strict=True)
    return model.to(device).eval()
