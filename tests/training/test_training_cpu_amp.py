"""`lptpipe train --amp bf16` on the CPU: the mixed-precision training path runs where there is no GPU (bf16
autocast; off unless asked), the run records it, and fp16, a GPU mode, is refused on the CPU."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from conftest import cli

from lptpipe.errors import ConfigError
from lptpipe.training.config import TrainingConfig, load_training_config
from lptpipe.training.loop import amp_dtype


def test_the_amp_is_off_on_the_cpu_unless_asked_for() -> None:
    protocol = load_training_config("efficientlpt-lite")
    assert protocol.amp == "bf16" and not protocol.amp_on_cpu
    assert amp_dtype(protocol, torch.device("cpu")) is None
    asked = TrainingConfig.from_dict({**protocol.to_dict(), "amp_on_cpu": True})
    assert amp_dtype(asked, torch.device("cpu")) is torch.bfloat16
    with pytest.raises(ConfigError, match=r"amp_on_cpu needs training\.amp = bf16"):
        TrainingConfig.from_dict({**protocol.to_dict(), "amp": "fp16", "amp_on_cpu": True})


def test_fp16_is_refused_on_the_cpu(mini_root: Path, tmp_path: Path) -> None:
    code, output = cli("train", "--out", tmp_path / "run", "--data", mini_root, "--version", "v1.0-mini", "--split",
                       "mini_train", "--iters", "1", "--amp", "fp16", "--device", "cpu", "--quiet")
    assert code == 2 and "--amp fp16 needs --device cuda" in output, output
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_two_bf16_iterations_of_efficientlpt_lite_on_the_cpu(mini_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    code, output = cli("train", "--out", out, "--data", mini_root, "--version", "v1.0-mini", "--split", "mini_train",
                       "--config", "efficientlpt-lite", "--iters", "2", "--batch-size", "1", "--amp", "bf16",
                       "--device", "cpu", "--threads", "2", "--set", "training.normalisation_samples=2", "--quiet")
    assert code == 0, output
    entries = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [e["iteration"] for e in entries] == [0, 1]
    assert all(math.isfinite(e["loss"]) and e["loss"] > 0 for e in entries)
    assert all(0 <= e["data_wait"] <= e["time"] for e in entries)  # the step log says how long it waited for data
    assert json.loads((out / "run.json").read_text())["training"]["amp_on_cpu"] is True
