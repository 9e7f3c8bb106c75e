"""The learning-rate schedule: linear warm-up, then step decay (EfficientPS / EfficientLPT protocol).

EfficientLPT: base lr 0.01, warm-up over 200 iterations linearly from lr/3, lr x 0.1 at 32,000 and
44,000 iterations, 50,000 in total. The warm-up ramps the factor from `warmup_factor` at iteration 0
towards 1 at `warmup_iters` (mmcv's "linear" warm-up); step decays count from iteration 0, not from the
end of the warm-up.
"""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass

from lptpipe.errors import ConfigError


@dataclass(frozen=True)
class LearningRateSchedule:
    base_lr: float
    warmup_iters: int
    warmup_factor: float  # lr at iteration 0 = base_lr * warmup_factor
    steps: tuple[int, ...]  # iterations at which the lr is multiplied by `gamma`, ascending
    gamma: float

    def __post_init__(self) -> None:
        if not self.base_lr > 0:
            raise ConfigError(f"training.lr must be positive, got {self.base_lr}")
        if self.warmup_iters < 0:
            raise ConfigError(f"training.warmup_iters must be >= 0, got {self.warmup_iters}")
        if not 0 < self.warmup_factor <= 1:
            raise ConfigError(f"training.warmup_factor must be in (0, 1], got {self.warmup_factor}")
        if list(self.steps) != sorted(set(self.steps)) or any(s <= 0 for s in self.steps):
            raise ConfigError(f"training.lr_steps must be positive, distinct and ascending, got {list(self.steps)}")
        if not 0 < self.gamma <= 1:
            raise ConfigError(f"training.lr_gamma must be in (0, 1], got {self.gamma}")

    def lr(self, iteration: int) -> float:
        """The learning rate of the step with this 0-based index."""
        return learning_rate(self, iteration)


def learning_rate(schedule: LearningRateSchedule, iteration: int) -> float:
    """Learning rate of the 0-based step `iteration` (a pure function of the schedule)."""
    if iteration < 0:
        raise ValueError(f"iteration must be >= 0, got {iteration}")
    lr = schedule.base_lr * schedule.gamma ** bisect_right(schedule.steps, iteration)
    if iteration < schedule.warmup_iters:
        progress = iteration / schedule.warmup_iters
        lr *= schedule.warmup_factor + (1.0 - schedule.warmup_factor) * progress
    return lr
