"""Every size and constant of an EfficientLPT network, as one frozen value.

manifests/models/<name>.toml holds the named configurations (the paper's "efficientlpt-b5" and the CPU-sized
"efficientlpt-lite"); a checkpoint stores the config it was trained with as JSON (ModelConfig.to_dict). The
defaults of the section classes are the paper's constants (docs/method.md), so code can
build a variant by replacing a few fields; a TOML file or a checkpoint must spell out every field, and unknown
or missing fields are errors, so nothing is filled in silently.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lptpipe.config_files import config_dir, load_toml
from lptpipe.errors import ConfigError

MODELS_FOLDER = "models"
# The label spaces a network can be built for (lptpipe/label_space.py), and the one a config without the field has.
LABEL_SPACES = ("nuscenes", "semantic-kitti")
DEFAULT_LABEL_SPACE = "nuscenes"
FEATURE_STRIDES = (4, 8, 16, 32)  # the backbone's four feature levels; the anchors and RoI levels follow them
PAPER_STAGE_STDS = ((0.1, 0.1, 0.2, 0.2), (0.05, 0.05, 0.1, 0.1), (0.033, 0.033, 0.067, 0.067))


def _fail(section: str, message: str) -> typing.NoReturn:
    raise ConfigError(f"model config [{section}]: {message}")


def _positive(section: str, **values: float) -> None:
    for name, value in values.items():
        if not value > 0:
            _fail(section, f"{name} must be positive, got {value}")


def _fraction(section: str, low_open: bool = False, **values: float) -> None:
    for name, value in values.items():
        if not (0.0 < value <= 1.0 if low_open else 0.0 <= value <= 1.0):
            _fail(section, f"{name} must be in {'(0, 1]' if low_open else '[0, 1]'}, got {value}")


@dataclass(frozen=True)
class BackboneConfig:
    """EfficientNet compound scaling of the main backbone, and whether the PCM sits in front of its stem."""

    width_multiplier: float = 1.6
    depth_multiplier: float = 2.2
    proximity: bool = True

    def __post_init__(self) -> None:
        _positive("backbone", width_multiplier=self.width_multiplier, depth_multiplier=self.depth_multiplier)


@dataclass(frozen=True)
class SemanticHeadConfig:
    """DPC / LSFE / MC width (the stride-4 feature has 4 x channels), range guidance and the OHEM loss."""

    channels: int = 128
    range_guided: bool = True
    ohem_fraction: float = 0.25
    loss_weight: float = 1.0

    def __post_init__(self) -> None:
        _positive("semantic_head", channels=self.channels, loss_weight=self.loss_weight)
        _fraction("semantic_head", low_open=True, ohem_fraction=self.ohem_fraction)


@dataclass(frozen=True)
class AnchorConfig:
    """Anchors per level: side = stride * scale, ratio = height / width."""

    strides: tuple[int, ...] = FEATURE_STRIDES
    scales: tuple[float, ...] = (8.0,)
    ratios: tuple[float, ...] = (0.5, 1.0, 2.0)

    def __post_init__(self) -> None:
        if tuple(self.strides) != FEATURE_STRIDES:
            _fail("anchors", f"strides must be the feature strides {list(FEATURE_STRIDES)}, got {list(self.strides)}")
        if not self.scales or not self.ratios:
            _fail("anchors", "needs at least one scale and one ratio")
        _positive("anchors", **{f"scales[{i}]": s for i, s in enumerate(self.scales)})
        _positive("anchors", **{f"ratios[{i}]": r for i, r in enumerate(self.ratios)})


@dataclass(frozen=True)
class RPNConfig:
    """Region proposal network: head width, assignment, sampling and proposal selection."""

    feat_channels: int = 256
    pre_nms_top_n_train: int = 2000
    post_nms_top_n_train: int = 2000
    pre_nms_top_n_test: int = 1000
    post_nms_top_n_test: int = 1000
    nms_thresh: float = 0.7
    min_size: float = 0.0
    batch_size_per_image: int = 256
    positive_fraction: float = 0.5
    pos_iou_thresh: float = 0.7
    neg_iou_thresh: float = 0.3
    min_pos_iou: float = 0.3
    smooth_l1_beta: float = 1.0 / 9.0

    def __post_init__(self) -> None:
        _positive(
            "rpn",
            feat_channels=self.feat_channels,
            pre_nms_top_n_train=self.pre_nms_top_n_train,
            post_nms_top_n_train=self.post_nms_top_n_train,
            pre_nms_top_n_test=self.pre_nms_top_n_test,
            post_nms_top_n_test=self.post_nms_top_n_test,
            batch_size_per_image=self.batch_size_per_image,
            smooth_l1_beta=self.smooth_l1_beta,
        )
        _fraction(
            "rpn",
            nms_thresh=self.nms_thresh,
            positive_fraction=self.positive_fraction,
            pos_iou_thresh=self.pos_iou_thresh,
            neg_iou_thresh=self.neg_iou_thresh,
            min_pos_iou=self.min_pos_iou,
        )
        if self.neg_iou_thresh > self.pos_iou_thresh:
            _fail("rpn", f"neg_iou_thresh {self.neg_iou_thresh} is above pos_iou_thresh {self.pos_iou_thresh}")
        if self.min_size < 0:
            _fail("rpn", f"min_size must be >= 0, got {self.min_size}")


@dataclass(frozen=True)
class RoIConfig:
    """RoIAlign of the box (7) and mask (14) features and the RoI -> FPN level mapping."""

    box_size: int = 7
    mask_size: int = 14
    sampling_ratio: int = 0
    finest_scale: float = 56.0

    def __post_init__(self) -> None:
        _positive("roi", box_size=self.box_size, mask_size=self.mask_size, finest_scale=self.finest_scale)
        if self.sampling_ratio < 0:
            _fail("roi", f"sampling_ratio must be >= 0 (0 = adaptive), got {self.sampling_ratio}")


@dataclass(frozen=True)
class HTCConfig:
    """Hybrid Task Cascade: head widths, one IoU threshold / delta std / loss weight per stage, sampling, test."""

    fc_channels: int = 1024
    mask_channels: int = 256
    num_mask_convs: int = 4
    stage_iou_thresholds: tuple[float, ...] = (0.5, 0.6, 0.7)
    stage_stds: tuple[tuple[float, ...], ...] = PAPER_STAGE_STDS
    stage_loss_weights: tuple[float, ...] = (1.0, 0.5, 0.25)
    rois_per_image: int = 512
    positive_fraction: float = 0.25
    semantic_feedback: bool = True
    score_thresh: float = 0.0
    nms_thresh: float = 0.5
    detections_per_image: int = 100

    def __post_init__(self) -> None:
        _positive(
            "htc",
            fc_channels=self.fc_channels,
            mask_channels=self.mask_channels,
            num_mask_convs=self.num_mask_convs,
            rois_per_image=self.rois_per_image,
            detections_per_image=self.detections_per_image,
        )
        stages = len(self.stage_iou_thresholds)
        if stages == 0 or len(self.stage_stds) != stages or len(self.stage_loss_weights) != stages:
            _fail(
                "htc",
                f"stage_iou_thresholds, stage_stds and stage_loss_weights need one entry per stage, got "
                f"{len(self.stage_iou_thresholds)}, {len(self.stage_stds)}, {len(self.stage_loss_weights)}",
            )
        for i, stds in enumerate(self.stage_stds):
            if len(stds) != 4 or any(not s > 0 for s in stds):
                _fail("htc", f"stage_stds[{i}] must be 4 positive numbers (dx, dy, dw, dh), got {list(stds)}")
        _fraction("htc", **{f"stage_iou_thresholds[{i}]": t for i, t in enumerate(self.stage_iou_thresholds)})
        if any(w < 0 for w in self.stage_loss_weights):
            _fail("htc", f"stage_loss_weights must be >= 0, got {list(self.stage_loss_weights)}")
        _fraction("htc", positive_fraction=self.positive_fraction, nms_thresh=self.nms_thresh,
                  score_thresh=self.score_thresh)

    @property
    def num_stages(self) -> int:
        return len(self.stage_iou_thresholds)


@dataclass(frozen=True)
class FusionConfig:
    """Panoptic fusion: score, overlap and mask thresholds; min_stuff_area is given for the reference size."""

    score_thresh: float = 0.0
    overlap_thresh: float = 0.1
    min_stuff_area: float = 4096.0
    reference_height: int = 256
    reference_width: int = 4096
    mask_thresh: float = 0.5
    confine_to_box: bool = False

    def __post_init__(self) -> None:
        _fraction("fusion", score_thresh=self.score_thresh, overlap_thresh=self.overlap_thresh,
                  mask_thresh=self.mask_thresh)
        _positive("fusion", reference_height=self.reference_height, reference_width=self.reference_width)
        if self.min_stuff_area < 0:
            _fail("fusion", f"min_stuff_area must be >= 0, got {self.min_stuff_area}")


_SECTIONS: dict[str, type] = {
    "backbone": BackboneConfig,
    "semantic_head": SemanticHeadConfig,
    "anchors": AnchorConfig,
    "rpn": RPNConfig,
    "roi": RoIConfig,
    "htc": HTCConfig,
    "fusion": FusionConfig,
}


@dataclass(frozen=True)
class ModelConfig:
    """Every size of the network. input_height x input_width is the network input: the native range image is
    resized to it (lptpipe.model.preprocess). label_space names the classes it labels (lptpipe/label_space.py):
    nuScenes' 16 challenge classes (10 things) or SemanticKITTI's 19 learning classes (8 things)."""

    name: str
    input_height: int
    input_width: int
    fpn_channels: int = 256
    label_space: str = DEFAULT_LABEL_SPACE
    backbone: BackboneConfig = BackboneConfig()
    semantic_head: SemanticHeadConfig = SemanticHeadConfig()
    anchors: AnchorConfig = AnchorConfig()
    rpn: RPNConfig = RPNConfig()
    roi: RoIConfig = RoIConfig()
    htc: HTCConfig = HTCConfig()
    fusion: FusionConfig = FusionConfig()

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            _fail("model", f"name must be a non-empty string, got {self.name!r}")
        # The stride-32 level must have at least one cell; sizes need not be multiples of 32 ('same' padding).
        if self.input_height < 32 or self.input_width < 32:
            _fail("model", f"input size must be at least 32 x 32, got {self.input_height} x {self.input_width}")
        _positive("model", fpn_channels=self.fpn_channels)
        if self.label_space not in LABEL_SPACES:
            _fail("model", f"label_space must be one of {', '.join(LABEL_SPACES)}, got {self.label_space!r}")

    @property
    def input_size(self) -> tuple[int, int]:
        return (self.input_height, self.input_width)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON / TOML types (lists for tuples), sections as nested dicts. label_space only where it is not
        nuScenes': so the configs, checkpoints and training runs made before it existed read as they were."""
        data = _plain(dataclasses.asdict(self))
        if data["label_space"] == DEFAULT_LABEL_SPACE:
            del data["label_space"]
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ModelConfig:
        """The inverse of to_dict. Every field must be present but label_space (nuScenes' where absent), none may
        be unknown; ConfigError otherwise."""
        if isinstance(data, Mapping) and "label_space" not in data:
            data = {**data, "label_space": DEFAULT_LABEL_SPACE}
        return _build(cls, data, "model")


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _convert(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"model config {where}: expected a list, got {value!r}")
        inner = typing.get_args(annotation)[0]
        return tuple(_convert(v, inner, f"{where}[{i}]") for i, v in enumerate(value))
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"model config {where}: expected true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"model config {where}: expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(f"model config {where}: expected a finite number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"model config {where}: expected a string, got {value!r}")
        return value
    if dataclasses.is_dataclass(annotation):
        return _build(annotation, value, where)
    raise TypeError(f"unsupported config annotation {annotation!r}")  # a programming error, not user input


def _build(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"model config [{where}]: expected a table of fields, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    missing = [n for n in names if n not in data]
    if unknown:
        raise ConfigError(f"model config [{where}]: unknown field(s) {', '.join(unknown)}; known: {', '.join(names)}")
    if missing:
        raise ConfigError(f"model config [{where}]: missing field(s) {', '.join(missing)}")
    values = {}
    for name in names:
        label = name if where == "model" else f"{where}.{name}"
        values[name] = _convert(data[name], hints[name], label)
    return cls(**values)


def model_config_names() -> list[str]:
    """The named configurations in manifests/models/."""
    return sorted(p.stem for p in (config_dir() / MODELS_FOLDER).glob("*.toml"))


def load_model_config(name_or_path: str | Path) -> ModelConfig:
    """A named config ("efficientlpt-b5", "efficientlpt-lite") or a .toml file; ConfigError naming the file."""
    text = str(name_or_path)
    if text.endswith(".toml") or "/" in text or "\\" in text:
        path = Path(text)
        if not path.is_file():
            raise ConfigError(f"{path}: model config file not found")
    else:
        path = config_dir() / MODELS_FOLDER / f"{text}.toml"
        if not path.is_file():
            raise ConfigError(
                f"unknown model config {text!r}; the named ones are {', '.join(model_config_names())} "
                "(or give a path to a .toml file)"
            )
    data = load_toml(path)
    try:
        return ModelConfig.from_dict(data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
