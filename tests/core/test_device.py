"""The device check of training and inference: a device this machine lacks is named up front."""

from __future__ import annotations

import pytest
import torch

from lptpipe.device import usable_device
from lptpipe.errors import ConfigError
from lptpipe.inference.model_backend import check_device
from lptpipe.training.loop import resolve_device


def test_the_cpu_is_always_usable():
    assert usable_device(torch.device("cpu"), "--device cpu") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu") and check_device("cpu", False) == torch.device("cpu")


def test_a_machine_without_cuda_refuses_every_cuda_device(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for spec in ("cuda", "cuda:0", "cuda:3"):
        with pytest.raises(ConfigError, match=rf"--device {spec}: CUDA is not available on this machine"):
            resolve_device(spec)
        with pytest.raises(ConfigError, match=rf"infer.device '{spec}': CUDA is not available"):
            check_device(spec, False)


def test_a_gpu_index_past_the_last_names_the_devices_there_are(monkeypatch):
    # As a machine with two GPUs answers: torch itself would fail later, at the first tensor moved to cuda:7.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    for spec in ("cuda", "cuda:0", "cuda:1"):
        assert resolve_device(spec) == torch.device(spec) and check_device(spec, True) == torch.device(spec)
    with pytest.raises(ConfigError, match=r"--device cuda:7: this machine has 2 CUDA device\(s\), cuda:0 to cuda:1$"):
        resolve_device("cuda:7")
    with pytest.raises(ConfigError, match=r"infer.device 'cuda:2': this machine has 2 CUDA device\(s\)"):
        check_device("cuda:2", False)


@pytest.mark.parametrize("spec", ["tpu", "cuda:x", "gpu", ""])
def test_training_refuses_what_is_not_a_device(spec):
    with pytest.raises(ConfigError, match="--device must be cpu or cuda"):
        resolve_device(spec)
