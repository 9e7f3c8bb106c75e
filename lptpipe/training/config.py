"""The training protocol of each model configuration: manifests/training.toml, one table per model config."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from lptpipe.config_files import load_config_file
from lptpipe.errors import ConfigError
from lptpipe.training.schedule import LearningRateSchedule

TRAINING_MANIFEST = "training.toml"
AMP_MODES = ("bf16", "fp16", "none")
AUGMENTATION_FIELDS = ("augment_yaw", "augment_mirror")


@dataclass(frozen=True)
class TrainingConfig:
    """Optimiser, schedule and bookkeeping of one training run (see manifests/training.toml for the values)."""

    iterations: int
    batch_size: int
    lr: float
    momentum: float
    weight_decay: float
    warmup_iters: int
    warmup_factor: float
    lr_steps: tuple[int, ...]
    lr_gamma: float
    grad_clip_norm: float
    amp: str  # on CUDA: "bf16" (autocast, no scaler), "fp16" (autocast + GradScaler) or "none"; CPU: amp_on_cpu
    checkpoint_every: int
    normalisation_samples: int
    seed: int
    # Not in the paper's protocol (the released EfficientLPS configures no augmentation), so off unless a
    # table or --set turns them on; runs from before these fields read them as off.
    augment_yaw: bool = False  # rotate each training triplet by a uniform random heading
    augment_mirror: bool = False  # mirror each training triplet left for right with probability 1/2
    # The widest run of void pixels inside an instance that its mask target covers (lptpipe.model.targets.
    # fill_mask_gaps): the gaps between beams widen with the input size. Runs from before the field filled 1.
    mask_gap: int = 1
    # The amp on the CPU too (bf16 autocast only: `lptpipe train --amp bf16 --device cpu`). Off unless asked: on a
    # CPU without bf16 units a step is about 20 times slower; it exists so that the mixed-precision path runs where
    # there is no GPU. Runs from before the field read it as off.
    amp_on_cpu: bool = False
    # Micro-batches each process runs before the optimiser step: the per-device micro-batch is batch_size /
    # (processes x accumulate). It trades memory for time; batch norm sees the micro-batch (of every process
    # together, synchronised), so it is part of what the run computes. Runs from before the field read 1.
    accumulate: int = 1
    # Train image by image (EfficientLPT.set_per_triplet): the losses, hard pixels, offset normalisation and the
    # anchor and RoI draws of each triplet are its own (the draws seeded by the seed and the triplet's stream
    # position), the batch's loss their mean, so the model does not depend on how the batch is split across
    # processes and micro-batches. The protocol tables turn it on; runs from before the field (the shipped model's
    # recipe among them) read it as off: a batch is one pool, and they train on one process.
    per_triplet: bool = False
    # Batch norm in evaluation mode: its running statistics are used and kept, its scale and shift still learn.
    # For micro-batches too small for batch statistics (e.g. fine-tuning --init-from with accumulate); not the
    # paper's. Runs from before the field read it as off.
    freeze_batchnorm: bool = False

    def __post_init__(self) -> None:
        positive = ("iterations", "batch_size", "checkpoint_every", "normalisation_samples", "accumulate")
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"training.{name} must be a positive integer, got {value!r}")
        if not 0 <= self.momentum < 1:
            raise ConfigError(f"training.momentum must be in [0, 1), got {self.momentum}")
        if self.weight_decay < 0:
            raise ConfigError(f"training.weight_decay must be >= 0, got {self.weight_decay}")
        if not self.grad_clip_norm > 0:
            raise ConfigError(f"training.grad_clip_norm must be positive, got {self.grad_clip_norm}")
        if self.amp not in AMP_MODES:
            raise ConfigError(f"training.amp must be one of {', '.join(AMP_MODES)}, got {self.amp!r}")
        for name in ("seed", "mask_gap"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ConfigError(f"training.{name} must be a non-negative integer, got {value!r}")
        for name in ("amp_on_cpu", "per_triplet", "freeze_batchnorm"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"training.{name} must be true or false, got {getattr(self, name)!r}")
        if self.amp_on_cpu and self.amp != "bf16":
            raise ConfigError(f"training.amp_on_cpu needs training.amp = bf16 (autocast on the CPU is bf16 only), "
                              f"got {self.amp!r}")
        for name in AUGMENTATION_FIELDS:
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"training.{name} must be true or false, got {getattr(self, name)!r}")
        self.schedule()  # validates the schedule fields

    def micro_batch(self, processes: int) -> int:
        """Triplets per process and micro-batch; ConfigError with the numbers where the batch does not split."""
        parts = processes * self.accumulate
        if self.batch_size % parts:
            raise ConfigError(
                f"a batch of {self.batch_size} triplets does not split into {processes} process(es) x "
                f"{self.accumulate} micro-batch(es) ({self.batch_size} / {parts} is not a whole number): choose "
                f"--batch-size, --nproc and --accumulate so that processes x accumulate divides the batch"
            )
        if (processes > 1 or self.accumulate > 1) and not self.per_triplet:
            raise ConfigError(
                "this run pools the triplets of a batch in its losses (training.per_triplet = false, as runs from "
                "before the option do), so its batch cannot be split over processes or micro-batches: train it "
                "on one process with accumulate 1, or start a run with training.per_triplet = true"
            )
        return self.batch_size // parts

    def schedule(self) -> LearningRateSchedule:
        return LearningRateSchedule(
            base_lr=self.lr,
            warmup_iters=self.warmup_iters,
            warmup_factor=self.warmup_factor,
            steps=self.lr_steps,
            gamma=self.lr_gamma,
        )

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["lr_steps"] = list(self.lr_steps)
        return d

    @classmethod
    def later_defaults(cls) -> dict[str, Any]:
        """The fields added after the first runs, with their defaults: what a record without them means."""
        return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "training config") -> TrainingConfig:
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(names))
        later = cls.later_defaults()
        missing = [n for n in names if n not in d and n not in later]
        if unknown:
            raise ConfigError(f"{source}: unknown training parameter(s) {', '.join(unknown)}")
        if missing:
            raise ConfigError(f"{source}: missing training parameter(s) {', '.join(missing)}")
        values = dict(d)
        try:
            values["lr_steps"] = tuple(int(s) for s in values["lr_steps"])
            for name in ("lr", "momentum", "weight_decay", "warmup_factor", "lr_gamma", "grad_clip_norm"):
                if isinstance(values[name], bool) or not isinstance(values[name], int | float):
                    raise ConfigError(f"{source}: training.{name} must be a number, got {values[name]!r}")
                values[name] = float(values[name])
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{source}: training.lr_steps must be a list of integers ({e})") from e
        return cls(**values)


def training_tables() -> dict[str, Any]:
    return load_config_file(TRAINING_MANIFEST)


def load_training_config(model_name: str) -> TrainingConfig:
    """The protocol of the model config named `model_name` (its table in manifests/training.toml).

    A model config given as a TOML path trains with the table of the name it declares; a name with no
    table is an error that lists the known ones.
    """
    tables = training_tables()
    if model_name not in tables or not isinstance(tables[model_name], dict):
        known = ", ".join(sorted(k for k, v in tables.items() if isinstance(v, dict)))
        raise ConfigError(
            f"manifests/{TRAINING_MANIFEST}: no training protocol for model config {model_name!r}; known: {known}"
        )
    return TrainingConfig.from_dict(tables[model_name], f"manifests/{TRAINING_MANIFEST} [{model_name}]")
