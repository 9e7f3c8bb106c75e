"""EfficientLPT checkpoints: round trip, metadata, and a clear error for every file that does not fit; nothing is
ever unpickled."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pickle
import re
import stat
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from lptpipe.errors import ConfigError
from lptpipe.model.checkpoint import (
    FORMAT,
    check_checkpoint,
    expected_tensors,
    load_checkpoint,
    read_checkpoint_config,
    read_checkpoint_metadata,
    save_checkpoint,
)
from lptpipe.model.config import load_model_config
from lptpipe.model.efficientlpt import EfficientLPT, build_efficientlpt
from lptpipe.model.normalisation import Normalisation

NORMALISATION = Normalisation((12.3, 22.6, 1.3, -4.1, -0.7), (12.4, 21.0, 10.0, 13.5, 1.7))


@pytest.fixture(scope="module")
def model() -> EfficientLPT:
    torch.manual_seed(0)
    net = build_efficientlpt(load_model_config("efficientlpt-lite"), NORMALISATION)
    # Non-default BatchNorm statistics, so the round trip is seen to carry buffers too.
    net.train()
    with torch.no_grad():
        net.dense(torch.randn(2, 5, 64, 256, generator=torch.Generator().manual_seed(1)))
    return net.eval()


@pytest.fixture(scope="module")
def saved(model, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "lite.safetensors"
    save_checkpoint(path, model, metadata={"iteration": "1200", "data": "synthetic mini"})
    return path


def stored(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    with safe_open(str(path), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()


def test_round_trip_gives_identical_weights_and_outputs(model, saved) -> None:
    loaded = load_checkpoint(saved)
    assert not loaded.training
    assert loaded.config == model.config and loaded.normalisation == model.normalisation
    original, restored = model.state_dict(), loaded.state_dict()
    assert original.keys() == restored.keys()
    assert all(torch.equal(original[k], restored[k]) for k in original)
    assert float(loaded.dense.backbone.pcm.range_mean) == pytest.approx(NORMALISATION.range_mean)
    image = torch.randn(1, 5, 64, 1024, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        a, b = model(image)[0], loaded(image)[0]
    for field in ("semantic", "instance", "instance_class", "instance_score"):
        assert torch.equal(getattr(a, field), getattr(b, field))


def test_metadata_holds_config_normalisation_and_the_callers_keys(model, saved) -> None:
    metadata = read_checkpoint_metadata(saved)
    assert metadata["format"] == FORMAT and metadata["format_version"] == "1"
    assert metadata["iteration"] == "1200" and metadata["data"] == "synthetic mini"
    assert json.loads(metadata["config"]) == model.config.to_dict()
    assert json.loads(metadata["normalisation"]) == NORMALISATION.to_dict()
    assert read_checkpoint_config(saved) == (model.config, NORMALISATION)
    # Written like any other file (safetensors alone would make it 0600) and atomically (no temp left).
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(saved.stat().st_mode) == 0o666 & ~umask
    assert [p.name for p in saved.parent.iterdir()] == [saved.name]
    with pytest.raises(ValueError, match="reserved"):
        save_checkpoint(saved.parent / "x.safetensors", model, metadata={"config": "{}"})
    with pytest.raises(ValueError, match="strings to strings"):
        save_checkpoint(saved.parent / "x.safetensors", model, metadata={"iteration": 3})


def test_loading_leaves_the_callers_rng_alone(saved) -> None:
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    load_checkpoint(saved)
    assert torch.equal(torch.rand(3), expected)


def test_missing_and_foreign_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"absent.safetensors: checkpoint file not found"):
        load_checkpoint(tmp_path / "absent.safetensors")
    for reader in (load_checkpoint, check_checkpoint, read_checkpoint_metadata):
        with pytest.raises(ConfigError, match=rf"^{tmp_path}: is a folder, not a checkpoint file$"):
            reader(tmp_path)
        with pytest.raises(ConfigError, match=r"^/dev/null: is a device file, not a checkpoint file$"):
            reader("/dev/null")
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00\x01 definitely not a checkpoint")
    with pytest.raises(ConfigError, match=r"garbage.safetensors: not a safetensors file"):
        load_checkpoint(garbage)
    plain = tmp_path / "plain.safetensors"
    save_file({"w": torch.zeros(2)}, str(plain))
    with pytest.raises(ConfigError, match=r"plain\.safetensors: a safetensors file but not an lptpipe"):
        read_checkpoint_metadata(plain)


class _Tripwire:
    """Unpickling this writes a file: the test shows that no checkpoint reader ever unpickles."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "unpickled"))


def test_a_pickle_is_refused_without_being_unpickled(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    for name, writer in (
        ("torch.pt", lambda p: torch.save({"weights": _Tripwire(marker)}, p)),
        ("raw.safetensors", lambda p: p.write_bytes(pickle.dumps(_Tripwire(marker)))),
    ):
        path = tmp_path / name
        writer(path)
        assert not marker.exists()
        for reader in (load_checkpoint, read_checkpoint_metadata, read_checkpoint_config):
            with pytest.raises(ConfigError, match="not a safetensors file"):
                reader(path)
        assert not marker.exists()


def test_missing_unexpected_misshaped_mistyped_and_nonfinite_tensors_are_named(saved, tmp_path: Path) -> None:
    """load_checkpoint and check_checkpoint (which builds no weights) refuse the same files with the same line."""
    tensors, metadata = stored(saved)
    names = sorted(tensors)
    name = "roi_heads.box_heads.0.fc1.weight"
    fc1 = tensors[name]
    nan, inf = fc1.clone(), fc1.clone()
    nan.view(-1)[:3] = float("nan")
    inf.view(-1)[5] = float("inf")
    inf.view(-1)[7] = float("-inf")
    inf.view(-1)[9] = float("nan")
    cases = {
        "missing": ({k: v for k, v in tensors.items() if k not in names[:2]},
                    f"missing 2 tensors that the configuration 'efficientlpt-lite' has: {names[0]}, {names[1]}"),
        "extra": (dict(tensors, **{"head.surprise": torch.zeros(3)}),
                  "1 unexpected tensor, which the configuration 'efficientlpt-lite' does not have: head.surprise"),
        "shape": (dict(tensors, **{name: torch.zeros(7, 7)}),
                  f"tensor '{name}' has shape (7, 7), the configuration 'efficientlpt-lite' gives "
                  f"({fc1.shape[0]}, {fc1.shape[1]})"),
        "kind": (dict(tensors, **{name: fc1.to(torch.int32)}),
                 f"tensor '{name}' is int32, the configuration 'efficientlpt-lite' gives float32"),
        "half": (dict(tensors, **{name: fc1.to(torch.float16)}),
                 f"tensor '{name}' is float16, the configuration 'efficientlpt-lite' gives float32"),
        "nan": (dict(tensors, **{name: nan}), f"tensor '{name}' holds NaN (3 values)"),
        "inf": (dict(tensors, **{name: inf}), f"tensor '{name}' holds NaN (1 value) and inf (2 values)"),
    }
    for case, (content, message) in cases.items():
        path = tmp_path / f"{case}.safetensors"
        save_file(content, str(path), metadata=metadata)
        for reader in (load_checkpoint, check_checkpoint):
            with pytest.raises(ConfigError) as caught:
                reader(path)
            assert str(caught.value) == f"{path}: {message}", (case, reader.__name__)
    assert check_checkpoint(saved) == read_checkpoint_config(saved)


def test_the_full_check_lists_the_first_problems_and_counts_the_rest(saved, tmp_path: Path) -> None:
    tensors, metadata = stored(saved)
    floats = sorted(k for k, v in tensors.items() if v.is_floating_point())
    broken = dict(tensors, **{k: torch.full_like(tensors[k], float("nan")) for k in floats[:10]})
    path = tmp_path / "nan10.safetensors"
    save_file(broken, str(path), metadata=metadata)
    with pytest.raises(ConfigError) as caught:
        check_checkpoint(path)
    message = str(caught.value)
    assert "\n" not in message and message.endswith("; and 2 more tensors with NaN or inf"), message
    assert f"tensor '{floats[7]}' holds NaN ({tensors[floats[7]].numel()} values)" in message
    assert floats[8] not in message


def _peak_rss_mb() -> int:
    return int(re.search(r"VmHWM:\s+(\d+)", Path("/proc/self/status").read_text()).group(1)) // 1024


def test_the_expected_tensors_come_from_a_network_on_the_meta_device() -> None:
    """The shapes and dtypes check_checkpoint holds a file to are those of the real network; B5's come without
    allocating its 79 M parameters (300 MB and more) and, where no one has yet, without importing torch._dynamo
    (seconds on every command)."""
    import sys

    config = load_model_config("efficientlpt-lite")
    with torch.random.fork_rng(devices=[]):
        real = build_efficientlpt(config, NORMALISATION).state_dict()
    assert expected_tensors(config, NORMALISATION) == {k: (tuple(t.shape), t.dtype) for k, t in real.items()}
    dynamo_before = "torch._dynamo" in sys.modules
    try:
        Path("/proc/self/clear_refs").write_text("5")  # resets the peak resident size (VmHWM) to the current one
    except OSError:
        pytest.skip("this kernel does not let a process reset its peak memory")
    before = _peak_rss_mb()
    shapes = expected_tensors(load_model_config("efficientlpt-b5"), NORMALISATION)
    assert sum(math.prod(shape) for shape, _ in shapes.values()) > 75_000_000
    assert _peak_rss_mb() - before < 100
    assert dynamo_before or "torch._dynamo" not in sys.modules


def test_other_or_broken_configs(model, saved, tmp_path: Path) -> None:
    tensors, metadata = stored(saved)
    # The lite weights under the B5 config: every tensor of the wrong size or missing (check_checkpoint: B5 is built
    # on the meta device, its weights never allocated).
    b5 = dict(metadata, config=json.dumps(load_model_config("efficientlpt-b5").to_dict()))
    path = tmp_path / "b5.safetensors"
    save_file(tensors, str(path), metadata=b5)
    with pytest.raises(ConfigError) as caught:
        check_checkpoint(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: missing ") and "that the configuration 'efficientlpt-b5' has: " in message
    assert re.search(r"; tensor '[^']+' has shape \([0-9, ]+\), the configuration 'efficientlpt-b5' gives", message)
    assert re.search(r"; and \d+ more tensors of another shape or dtype$", message) and "\n" not in message
    # A config this lptpipe does not know.
    config = model.config.to_dict()
    config["htc"]["cascade_depth"] = 4
    path = tmp_path / "newer.safetensors"
    save_file(tensors, str(path), metadata=dict(metadata, config=json.dumps(config)))
    with pytest.raises(ConfigError, match=r"newer.safetensors: .*\[htc\]: unknown field\(s\) cascade_depth"):
        load_checkpoint(path)
    path = tmp_path / "json.safetensors"
    save_file(tensors, str(path), metadata=dict(metadata, normalisation="{mean"))
    with pytest.raises(ConfigError, match="'normalisation' is not valid JSON"):
        load_checkpoint(path)
    path = tmp_path / "version.safetensors"
    save_file(tensors, str(path), metadata=dict(metadata, format_version="9"))
    with pytest.raises(ConfigError, match="format version '9'"):
        load_checkpoint(path)
    # The caller expects another config than the checkpoint holds.
    other = dataclasses.replace(model.config, fpn_channels=96)
    with pytest.raises(ConfigError, match=r"differs from the expected 'efficientlpt-lite': fpn_channels: 64 vs 96"):
        load_checkpoint(saved, expected_config=other)
    assert load_checkpoint(saved, expected_config=model.config).config == model.config
    # retune=True: an assignment threshold may differ (the network is built with the expected one and keeps every
    # weight); a width may not.
    retuned = dataclasses.replace(model.config, rpn=dataclasses.replace(model.config.rpn, pos_iou_thresh=0.5))
    with pytest.raises(ConfigError, match=r"rpn.pos_iou_thresh: 0.7 vs 0.5"):
        load_checkpoint(saved, expected_config=retuned)
    loaded = load_checkpoint(saved, expected_config=retuned, retune=True)
    assert loaded.config == retuned and loaded.rpn.matcher.pos_thresh == 0.5
    original = dict(load_checkpoint(saved).state_dict())
    for name, value in loaded.state_dict().items():
        assert torch.equal(value, original[name]), name
    with pytest.raises(ConfigError, match=r"fpn_channels: 64 vs 96"):
        load_checkpoint(saved, expected_config=dataclasses.replace(retuned, fpn_channels=96), retune=True)


def _undotted(items: dict) -> dict:
    tree: dict = {}
    for key, value in items.items():
        *parents, leaf = key.split(".")
        node = tree
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree


def _other_values(value):
    """Candidate values unlike `value`, of its type, nearest first (the first the config accepts is used)."""
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [value + 1, value * 2, max(1, value - 1)]
    if isinstance(value, float):
        return [value * 0.9, value + 0.05, value * 1.1, value - 0.05, 0.5, 0.1]
    if isinstance(value, list):
        return [[x * 0.9 if isinstance(x, float) else x for x in value]]
    return []


def test_every_retunable_field_exists_and_leaves_every_tensor_as_it_is() -> None:
    """RETUNABLE_FIELDS is kept by hand: a name that no longer exists, or a field in it that changes a tensor's name
    or shape (so that --init-from or retune=True would load weights that do not fit), fails here."""
    from lptpipe.config_files import dotted_items
    from lptpipe.model.checkpoint import RETUNABLE_FIELDS
    from lptpipe.model.config import ModelConfig

    config = load_model_config("efficientlpt-lite")
    items = dotted_items(config.to_dict())
    assert sorted(RETUNABLE_FIELDS - set(items)) == []
    with torch.random.fork_rng(devices=[]):
        base = {k: tuple(t.shape) for k, t in build_efficientlpt(config, NORMALISATION).state_dict().items()}
    for field in sorted(RETUNABLE_FIELDS):
        changed = None
        for candidate in _other_values(items[field]):
            if candidate == items[field]:
                continue
            try:
                changed = ModelConfig.from_dict(_undotted({**items, field: candidate}))
                break
            except ConfigError:
                continue
        assert changed is not None and changed != config, f"no valid other value found for {field}"
        with torch.random.fork_rng(devices=[]):
            net = build_efficientlpt(changed, NORMALISATION)
        assert {k: tuple(t.shape) for k, t in net.state_dict().items()} == base, field
