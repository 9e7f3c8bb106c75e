"""The network backend of the infer stage: an EfficientLPT checkpoint labels each triplet's range image.

Per batch: prepare_image (normalise, resize to the network input) -> the network in eval mode without gradients
-> PanopticPrediction at the input size -> nearest resize back to the native size of each image. Pixels that hold
no point are set to void there (the network labels every pixel, but only pixels with a point mean anything, and
KNN back-projection never reads the others), instances left without pixels by the resize or that masking are
dropped, and the survivors are renumbered 1..K in their order (best fusion score first).

Deterministic on the CPU: the same checkpoint and inputs give the same panoptic images. bf16 autocast is offered
on CUDA only.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

import lptpipe
from lptpipe.data.dataset import label_space_named
from lptpipe.device import parse_torch_device, usable_device
from lptpipe.errors import ConfigError
from lptpipe.inference.backend import TripletInput
from lptpipe.label_space import LabelSpace
from lptpipe.model.checkpoint import check_checkpoint, load_checkpoint, read_checkpoint_config, read_checkpoint_metadata
from lptpipe.model.efficientlpt import EfficientLPT, PanopticPrediction
from lptpipe.model.flip_inference import flip_range_image
from lptpipe.model.mask_redraw import input_ranges
from lptpipe.model.preprocess import panoptic_to_native, prepare_image
from lptpipe.panoptic_image import PanopticImage
from lptpipe.paths import path_kind

# The PanopticFusion constants a run may replace: they hold no weights, so no retraining is needed.
FUSION_SETTINGS = ("score_thresh", "overlap_thresh", "mask_thresh", "min_stuff_area")
RANGE_GATE_SETTINGS = ("range_gate", "range_gate_fill_width")

DEFAULT_CHECKPOINT = Path(lptpipe.__file__).resolve().parent / "assets" / "efficientlpt-lite.safetensors"


def resolve_checkpoint(path: str | Path | None) -> Path:
    """The checkpoint to use: `path`, or the shipped efficientlpt-lite model when None; ConfigError if missing."""
    if path is None:
        if not DEFAULT_CHECKPOINT.is_file():
            raise ConfigError(
                f"{DEFAULT_CHECKPOINT}: the shipped efficientlpt-lite checkpoint is not installed; pass "
                "--checkpoint with a model you trained (lptpipe train)"
            )
        return DEFAULT_CHECKPOINT
    resolved = Path(path).expanduser()
    kind = path_kind(resolved)
    if kind == "folder":
        raise ConfigError(f"{resolved}: is a folder, not a model checkpoint file (--checkpoint takes a .safetensors "
                          "file; a training run's is <run>/model.safetensors)")
    if kind == "missing":
        raise ConfigError(f"{resolved}: model checkpoint not found (--checkpoint)")
    if kind != "file":  # never opened: a FIFO would block the command until something writes into it
        raise ConfigError(f"{resolved}: is a {kind}, not a model checkpoint file (--checkpoint takes a .safetensors "
                          "file)")
    return resolved.resolve()


def check_checkpoint_option(path: str | Path | None, params: Mapping[str, Mapping[str, Any]]) -> Path | None:
    """check_checkpoint_fits for a command line's --checkpoint, which is refused (ConfigError) where the run's
    backend reads no checkpoint: a --checkpoint that silently does nothing would let a user believe their model
    made the labels."""
    backend = params["infer"]["backend"]
    if path is not None and backend != "model":
        raise ConfigError(f"--checkpoint {path}: infer.backend is {backend!r}, which reads no checkpoint; drop "
                          "--checkpoint, or run with --backend model")
    return check_checkpoint_fits(path, params)


def check_checkpoint_fits(path: str | Path | None, params: Mapping[str, Mapping[str, Any]]) -> Path | None:
    """For the model backend, the checkpoint resolve_checkpoint gives, checked whole (lptpipe.model.checkpoint.
    check_checkpoint: every tensor's name, shape and dtype, every value finite) and checked to come from a training
    that projected scans as the run's [project] parameters do (ConfigError otherwise): a network fed range images
    of another size or field of view labels them without complaint, and badly. None for the oracle, which reads no
    checkpoint."""
    if params["infer"]["backend"] != "model":
        return None
    checkpoint = resolve_checkpoint(path)
    check_checkpoint(checkpoint)
    metadata = read_checkpoint_metadata(checkpoint)
    trained, run = {}, {}
    for key, section, names in (("projection", "project", None), ("data", "accumulate", ("num_scans",))):
        try:
            recorded = json.loads(metadata.get(key) or "{}")
        except json.JSONDecodeError:
            recorded = {}
        if not isinstance(recorded, dict):  # a record of a checkpoint not made by lptpipe train: nothing to hold to
            recorded = {}
        # Checkpoints from before a field was recorded (num_scans) are not held to it.
        for name in names or recorded:
            if name in recorded and name in params[section]:
                trained[f"{section}.{name}"] = recorded[name]
                run[f"{section}.{name}"] = params[section][name]
    differ = [key for key in sorted(trained) if trained[key] != run[key]]
    if differ:
        shown = "; ".join(f"{key} {trained[key]!r} in training, {run[key]!r} here" for key in differ)
        sets = " ".join(f"--set {key}={trained[key]}" for key in differ)
        raise ConfigError(f"{checkpoint}: the network was trained on range images this run's projection does not "
                          f"make ({shown}): run with {sets}, or with a checkpoint trained on these")
    return checkpoint


def check_label_space(checkpoint: str | Path | None, label_space: LabelSpace, location: str | Path) -> None:
    """ConfigError unless the network of `checkpoint` (None: the shipped one) labels the dataset's label space: a
    nuScenes network run on SemanticKITTI would write its class ids as KITTI's."""
    path = resolve_checkpoint(checkpoint)
    config, _ = read_checkpoint_config(path)
    if config.label_space != label_space.name:
        shipped = " (the shipped model)" if checkpoint is None else ""
        raise ConfigError(
            f"{location}: its labels are in the {label_space.name} label space ({label_space.num_classes - 1} "
            f"classes), and the network of {path}{shipped} labels the {config.label_space} classes; give "
            f"--checkpoint of a network trained on this dataset (lptpipe train --data ... --config "
            f"efficientlpt-lite-kitti for SemanticKITTI), or run with --backend oracle"
        )


def parse_device(device: str, autocast: bool) -> torch.device:
    """infer.device parsed; ConfigError for an unknown device, or autocast on the CPU. Whether this machine
    has the device is check_device's question (a run made on a GPU still resumes its CPU stages elsewhere)."""
    parsed = parse_torch_device(device, "infer.device must be 'cpu' or 'cuda'")
    if autocast and parsed.type != "cuda":
        raise ConfigError(
            "infer.autocast = true needs infer.device = cuda: bf16 autocast runs on the GPU only (on the CPU it "
            "would be slower and change the results); set infer.autocast = false for CPU runs"
        )
    return parsed


def check_device(device: str, autocast: bool) -> torch.device:
    """parse_device, and a ConfigError where this machine has no such device (lptpipe.device.usable_device)."""
    return usable_device(parse_device(device, autocast), f"infer.device {device!r}")


def prediction_to_native(prediction: PanopticPrediction, image: np.ndarray,
                         label_space: LabelSpace | None = None) -> PanopticImage:
    """The network's prediction (input size) as a PanopticImage at the native size of `image` (5, H, W), in the
    network's label space (None: nuScenes')."""
    panoptic = panoptic_to_native(
        prediction.semantic.cpu().numpy(),
        prediction.instance.cpu().numpy(),
        prediction.instance_class.cpu().numpy(),
        prediction.instance_score.float().cpu().numpy(),
        occupied=image[0] >= 0,
    )
    panoptic.validate(label_space)
    return panoptic


class ModelBackend:
    """InferenceBackend running an EfficientLPT network (lptpipe.inference.backend.InferenceBackend)."""

    name = "model"

    def __init__(
        self,
        model: EfficientLPT,
        checkpoint: Path,
        device: str | torch.device = "cpu",
        autocast: bool = False,
        flip_test: bool = False,
    ) -> None:
        self.device = check_device(str(device), autocast)
        self.model = model.to(self.device).eval()
        self.checkpoint = Path(checkpoint)
        self.autocast = bool(autocast)
        self.flip_test = bool(flip_test)  # also run the flipped scans (lptpipe.model.flip_inference)
        self.label_space = label_space_named(model.config.label_space)

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path | None,
        *,
        device: str = "cpu",
        autocast: bool = False,
        fusion: Mapping[str, float] | None = None,
        range_gate: Mapping[str, float] | None = None,
        flip_test: bool = False,
    ) -> ModelBackend:
        """fusion: panoptic fusion constants that replace the checkpoint's for this run (InferParams.fusion_overrides);
        range_gate: PanopticFusion's range_gate and range_gate_fill_width (metres; range_gate 0, the default: the
        network's own masks); flip_test: also label the flipped scans (lptpipe.model.flip_inference)."""
        checkpoint = resolve_checkpoint(path)
        target = check_device(device, autocast)  # before loading, so a bad setting fails fast
        model = load_checkpoint(checkpoint, device=target)
        for name, value in (fusion or {}).items():
            if name not in FUSION_SETTINGS:
                raise ValueError(f"unknown fusion setting {name!r}; known: {', '.join(FUSION_SETTINGS)}")
            setattr(model.fusion, name, float(value))
        for name, value in (range_gate or {}).items():
            if name not in RANGE_GATE_SETTINGS:
                raise ValueError(f"unknown range gate setting {name!r}")
            setattr(model.fusion, name, float(value))
        return cls(model, checkpoint, target, autocast, flip_test)

    def needs_ground_truth(self) -> bool:
        return False

    def raw_inputs(self) -> list[Path]:
        return [self.checkpoint]

    def infer(self, batch: Sequence[TripletInput]) -> list[PanopticImage]:
        if not batch:
            return []
        model = self.model
        images = torch.stack(
            [prepare_image(item.image, model.normalisation, model.input_size) for item in batch]
        ).to(self.device)
        ranges = flipped = None
        if model.fusion.range_gate > 0:
            ranges = torch.stack([input_ranges(item.image, model.input_size) for item in batch]).to(self.device)
        if self.flip_test:
            flipped = torch.stack(
                [prepare_image(flip_range_image(item.image), model.normalisation, model.input_size) for item in batch]
            ).to(self.device)
        precision = torch.autocast("cuda", dtype=torch.bfloat16) if self.autocast else contextlib.nullcontext()
        with torch.inference_mode(), precision:
            predictions = model(images, ranges=ranges, flipped=flipped)
        return [prediction_to_native(p, item.image, self.label_space)
                for p, item in zip(predictions, batch, strict=True)]
