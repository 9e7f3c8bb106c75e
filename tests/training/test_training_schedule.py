"""The learning-rate schedule and the training protocols of manifests/training.toml."""

from __future__ import annotations

import itertools

import pytest

from lptpipe.errors import ConfigError
from lptpipe.training.config import TrainingConfig, load_training_config
from lptpipe.training.schedule import LearningRateSchedule, learning_rate


def test_paper_protocol_is_the_b5_default():
    config = load_training_config("efficientlpt-b5")
    assert config.iterations == 50_000
    assert config.batch_size == 16
    assert config.lr == 0.01
    assert config.momentum == 0.9
    assert config.weight_decay == 1e-4
    assert config.grad_clip_norm == 35.0
    assert config.warmup_iters == 200
    assert config.warmup_factor == pytest.approx(1 / 3, abs=1e-15)
    assert config.lr_steps == (32_000, 44_000)
    assert config.lr_gamma == 0.1
    assert config.amp == "bf16"


@pytest.mark.parametrize(
    ("iteration", "expected"),
    [
        (0, 0.01 / 3),  # warm-up starts at lr / 3
        (100, 0.01 * 2 / 3),  # halfway up the linear ramp
        (199, 0.01 * (1 / 3 + 2 / 3 * 199 / 200)),
        (200, 0.01),
        (31_999, 0.01),
        (32_000, 0.001),
        (43_999, 0.001),
        (44_000, 0.0001),
        (49_999, 0.0001),
    ],
)
def test_paper_schedule_values(iteration, expected):
    schedule = load_training_config("efficientlpt-b5").schedule()
    assert schedule.lr(iteration) == pytest.approx(expected, rel=1e-12)
    assert learning_rate(schedule, iteration) == schedule.lr(iteration)


def test_lite_protocol_scales_the_schedule_in_proportion():
    b5 = load_training_config("efficientlpt-b5")
    lite = load_training_config("efficientlpt-lite")
    assert lite.iterations < b5.iterations
    # The steps sit at the same fractions of the run as the paper's (64 % and 88 %).
    assert [s / lite.iterations for s in lite.lr_steps] == pytest.approx([0.64, 0.88], abs=0.005)
    schedule = lite.schedule()
    assert schedule.lr(0) == pytest.approx(lite.lr * lite.warmup_factor)
    assert schedule.lr(lite.warmup_iters) == lite.lr
    assert schedule.lr(lite.lr_steps[0]) == pytest.approx(lite.lr * 0.1)
    assert schedule.lr(lite.iterations - 1) == pytest.approx(lite.lr * 0.01)


def test_warmup_is_monotonic_and_continuous():
    schedule = LearningRateSchedule(base_lr=0.02, warmup_iters=10, warmup_factor=0.25, steps=(50,), gamma=0.5)
    values = [schedule.lr(i) for i in range(12)]
    assert values[0] == pytest.approx(0.005)
    assert all(b > a for a, b in itertools.pairwise(values[:11]))
    assert values[10] == values[11] == 0.02
    assert schedule.lr(49) == 0.02 and schedule.lr(50) == 0.01


def test_no_warmup_and_bad_schedules():
    assert LearningRateSchedule(0.1, 0, 1.0, (), 0.1).lr(0) == 0.1
    with pytest.raises(ConfigError, match="ascending"):
        LearningRateSchedule(0.1, 0, 1.0, (30, 20), 0.1)
    with pytest.raises(ConfigError, match="lr must be positive"):
        LearningRateSchedule(0.0, 0, 1.0, (), 0.1)
    with pytest.raises(ValueError, match="iteration"):
        LearningRateSchedule(0.1, 0, 1.0, (), 0.1).lr(-1)


def test_training_config_errors():
    good = load_training_config("efficientlpt-b5").to_dict()
    with pytest.raises(ConfigError, match="unknown training parameter"):
        TrainingConfig.from_dict({**good, "epochs": 3})
    with pytest.raises(ConfigError, match="missing training parameter"):
        TrainingConfig.from_dict({k: v for k, v in good.items() if k != "lr"})
    with pytest.raises(ConfigError, match="amp"):
        TrainingConfig.from_dict({**good, "amp": "fp8"})
    with pytest.raises(ConfigError, match="batch_size"):
        TrainingConfig.from_dict({**good, "batch_size": 0})
    with pytest.raises(ConfigError, match="no training protocol for model config 'nope'"):
        load_training_config("nope")
    assert TrainingConfig.from_dict(good) == load_training_config("efficientlpt-b5")
