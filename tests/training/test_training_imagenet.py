"""ImageNet initialisation: a synthetic state dict with the names and shapes of timm's tf_efficientnet_b5.

The test builds timm's layout from timm's own architecture definition (the EfficientNet-B0 block strings,
channel multiplier 1.6, depth multiplier 2.2, SE ratio 0.25 of the block input, round-half-up SE width),
independently of lptpipe.model.efficientnet, so a naming or shape slip on either side shows up.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from lptpipe.errors import ConfigError
from lptpipe.model.efficientnet import efficientnet_features
from lptpipe.training.imagenet import init_backbone_from_imagenet, load_imagenet_backbone, read_state_dict

# timm's _gen_efficientnet arch_def: (block, repeats, kernel, stride, expansion, channels), all with se0.25.
TIMM_ARCH = [
    ("ds", 1, 3, 1, 1, 16),
    ("ir", 2, 3, 2, 6, 24),
    ("ir", 2, 5, 2, 6, 40),
    ("ir", 3, 3, 2, 6, 80),
    ("ir", 3, 5, 1, 6, 112),
    ("ir", 4, 5, 2, 6, 192),
    ("ir", 1, 3, 1, 6, 320),
]
B5_WIDTH, B5_DEPTH = 1.6, 2.2


def timm_round_channels(channels: float, multiplier: float = B5_WIDTH, divisor: int = 8) -> int:
    value = channels * multiplier
    rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
    return rounded + divisor if rounded < 0.9 * value else rounded


def bn_shapes(prefix: str, channels: int) -> dict[str, tuple[int, ...]]:
    shapes = {f"{prefix}.{n}": (channels,) for n in ("weight", "bias", "running_mean", "running_var")}
    shapes[f"{prefix}.num_batches_tracked"] = ()
    return shapes


def se_shapes(prefix: str, channels: int, reduced: int) -> dict[str, tuple[int, ...]]:
    return {
        f"{prefix}.se.conv_reduce.weight": (reduced, channels, 1, 1),
        f"{prefix}.se.conv_reduce.bias": (reduced,),
        f"{prefix}.se.conv_expand.weight": (channels, reduced, 1, 1),
        f"{prefix}.se.conv_expand.bias": (channels,),
    }


def timm_tf_efficientnet_b5_shapes() -> dict[str, tuple[int, ...]]:
    stem, head = timm_round_channels(32), timm_round_channels(1280)
    shapes: dict[str, tuple[int, ...]] = {"conv_stem.weight": (stem, 3, 3, 3), **bn_shapes("bn1", stem)}
    in_chs = stem
    for s, (block, repeats, kernel, _stride, expansion, channels) in enumerate(TIMM_ARCH):
        out_chs = timm_round_channels(channels)
        for b in range(math.ceil(repeats * B5_DEPTH)):
            p = f"blocks.{s}.{b}"
            if block == "ds":
                shapes[f"{p}.conv_dw.weight"] = (in_chs, 1, kernel, kernel)
                shapes.update(bn_shapes(f"{p}.bn1", in_chs))
                shapes.update(se_shapes(p, in_chs, round(in_chs * 0.25)))
                shapes[f"{p}.conv_pw.weight"] = (out_chs, in_chs, 1, 1)
                shapes.update(bn_shapes(f"{p}.bn2", out_chs))
            else:
                mid = timm_round_channels(in_chs * expansion, 1.0)
                shapes[f"{p}.conv_pw.weight"] = (mid, in_chs, 1, 1)
                shapes.update(bn_shapes(f"{p}.bn1", mid))
                shapes[f"{p}.conv_dw.weight"] = (mid, 1, kernel, kernel)
                shapes.update(bn_shapes(f"{p}.bn2", mid))
                shapes.update(se_shapes(p, mid, round(mid * 0.25 / expansion)))
                shapes[f"{p}.conv_pwl.weight"] = (out_chs, mid, 1, 1)
                shapes.update(bn_shapes(f"{p}.bn3", out_chs))
            in_chs = out_chs
    shapes["conv_head.weight"] = (head, in_chs, 1, 1)
    shapes.update(bn_shapes("bn2", head))
    shapes["classifier.weight"] = (1000, head)
    shapes["classifier.bias"] = (1000,)
    return shapes


def synthetic_state_dict(shapes: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    state = {}
    for name, shape in shapes.items():
        if name.endswith("num_batches_tracked"):
            state[name] = torch.tensor(12345, dtype=torch.int64)
        else:
            state[name] = torch.randn(shape, generator=generator)
    return state


@pytest.fixture(scope="module")
def timm_state() -> dict[str, torch.Tensor]:
    return synthetic_state_dict(timm_tf_efficientnet_b5_shapes())


@pytest.fixture(scope="module")
def saved_both_ways(tmp_path_factory, timm_state) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("imagenet")
    safetensors_path = folder / "tf_efficientnet_b5.safetensors"
    torch_path = folder / "tf_efficientnet_b5.pth"
    save_file(timm_state, str(safetensors_path))
    torch.save(timm_state, torch_path)
    return {"safetensors": safetensors_path, "torch": torch_path}


def b5_backbone() -> torch.nn.Module:
    return efficientnet_features("b5", in_channels=5, proximity_range_stats=(12.0, 9.0))


def test_layout_sizes_are_timms(timm_state):
    # Published tf_efficientnet_b5 facts: 30.39 M parameters, 39 blocks, stem 48, head 2048.
    params = sum(v.numel() for k, v in timm_state.items() if "running" not in k and "num_batches" not in k)
    assert params == 30_389_784
    assert len({k.rsplit(".", 2)[0] for k in timm_state if k.startswith("blocks.") and ".se." not in k}) == 39


@pytest.mark.parametrize("kind", ["safetensors", "torch"])
def test_every_dense_tensor_loads_and_the_rest_is_listed(kind, saved_both_ways, timm_state):
    backbone = b5_backbone()
    before = {k: v.clone() for k, v in backbone.state_dict().items()}
    report = init_backbone_from_imagenet(backbone, saved_both_ways[kind])
    after = backbone.state_dict()

    se = sorted(k for k in timm_state if ".se." in k)
    assert len(se) == 39 * 4
    assert sorted(name for name, _ in report.dropped) == sorted([*se, "classifier.bias", "classifier.weight",
                                                                  "conv_stem.weight"])
    assert report.mismatched == []
    assert report.unexpected == []
    assert report.not_loaded == ["conv_stem.weight", "pcm.range_mean", "pcm.range_std", "pcm.weight"]
    expected_loaded = sorted(set(timm_state) - {name for name, _ in report.dropped})
    assert report.loaded == expected_loaded
    for name in report.loaded:
        assert torch.equal(after[name], timm_state[name].to(after[name].dtype)), name
    for name in report.not_loaded:
        assert torch.equal(after[name], before[name]), name
    text = report.summary(saved_both_ways[kind])
    assert f"{len(expected_loaded)} backbone tensors loaded" in text
    assert "stem conv" in text and "not loaded  pcm.weight" in text


def test_mismatched_and_unexpected_tensors_are_listed(timm_state):
    state = dict(timm_state)
    state["blocks.3.2.conv_dw.weight"] = torch.zeros(7, 1, 3, 3)
    state["blocks.9.0.conv_pw.weight"] = torch.zeros(1)
    backbone = b5_backbone()
    before = backbone.state_dict()["blocks.3.2.conv_dw.weight"].clone()
    report = load_imagenet_backbone(backbone, state)
    ours = tuple(before.shape)
    assert report.mismatched == [("blocks.3.2.conv_dw.weight", (7, 1, 3, 3), ours)]
    assert report.unexpected == ["blocks.9.0.conv_pw.weight"]
    assert "blocks.3.2.conv_dw.weight" in report.not_loaded
    assert torch.equal(backbone.state_dict()["blocks.3.2.conv_dw.weight"], before)
    assert "mismatched  blocks.3.2.conv_dw.weight: state dict [7, 1, 3, 3]" in report.summary("x")


def test_any_shape_mismatch_is_refused_and_the_backbone_left_alone(tmp_path, timm_state, saved_both_ways):
    # One tensor of another shape among 500 that fit (a near variant, a hand-edited file): refused, not half-loaded.
    state = dict(timm_state)
    state["blocks.3.2.conv_dw.weight"] = torch.zeros(7, 1, 3, 3)
    path = tmp_path / "almost.safetensors"
    save_file(state, str(path))
    backbone = b5_backbone()
    before = {k: v.clone() for k, v in backbone.state_dict().items()}
    ours = list(before["blocks.3.2.conv_dw.weight"].shape)
    with pytest.raises(ConfigError, match=rf"almost\.safetensors: 1 tensor\(s\) of this ImageNet state dict have "
                                          rf"another shape .*: blocks\.3\.2\.conv_dw\.weight: state dict "
                                          rf"\[7, 1, 3, 3\] vs backbone \[{', '.join(map(str, ours))}\]$"):
        init_backbone_from_imagenet(backbone, path)
    assert all(torch.equal(v, before[k]) for k, v in backbone.state_dict().items())
    # The wrong variant: B5's tensors into a B4 backbone (narrower and shallower).
    saved_b5 = saved_both_ways["safetensors"]
    with pytest.raises(ConfigError, match=r"tf_efficientnet_b5\.safetensors: \d{3} tensor\(s\) .*another shape"
                                          r".*\(and \d+ more\)$"):
        init_backbone_from_imagenet(efficientnet_features("b4", 5, (12.0, 9.0)), saved_b5)


def test_the_pcm_is_never_overwritten(timm_state):
    # A dump of lptpipe's own backbone holds the PCM, whose range mean and std are the run's input normalisation.
    backbone = b5_backbone()
    pcm = {k: v.clone() for k, v in backbone.state_dict().items() if k.startswith("pcm.")}
    assert sorted(pcm) == ["pcm.range_mean", "pcm.range_std", "pcm.weight"]
    state = {**timm_state, **{k: v + 1 for k, v in pcm.items()}}
    report = load_imagenet_backbone(backbone, state)
    assert all(torch.equal(backbone.state_dict()[k], v) for k, v in pcm.items())
    assert {name for name, why in report.dropped if why.startswith("proximity")} == set(pcm)
    assert set(pcm) <= set(report.not_loaded) and not set(pcm) & set(report.loaded)


def test_integer_and_non_finite_tensors_are_refused_by_name(tmp_path, timm_state):
    state = dict(timm_state)
    state["bn2.running_var"] = torch.full_like(state["bn2.running_var"], float("inf"))
    state["conv_head.weight"] = state["conv_head.weight"].to(torch.int64)
    state["bn1.num_batches_tracked"] = torch.tensor(3.5)
    path = tmp_path / "unusable.safetensors"
    save_file(state, str(path))
    backbone = b5_backbone()
    before = backbone.state_dict()["bn2.running_var"].clone()
    with pytest.raises(ConfigError) as error:
        init_backbone_from_imagenet(backbone, path)
    message = str(error.value)
    assert message.startswith(f"{path}: 3 tensor(s) of this ImageNet state dict cannot initialise the backbone: ")
    assert "bn1.num_batches_tracked: torch.float32 tensor where the backbone has an integer one (torch.int64)" in (
        message
    )
    assert "bn2.running_var: holds 2048 NaN or inf values" in message
    assert "conv_head.weight: torch.int64 tensor where the backbone has a float one (torch.float32)" in message
    assert torch.equal(backbone.state_dict()["bn2.running_var"], before)


def test_a_pickle_of_objects_is_refused_without_advising_to_unpickle_it(tmp_path):
    path = tmp_path / "objects.pth"
    torch.save({"bn1.weight": torch.zeros(48), "extra": Path("x")}, path)
    with pytest.raises(ConfigError) as error:
        read_state_dict(path)
    message = str(error.value)
    assert message.startswith(f"{path}: torch.load(weights_only=True) refused it: it pickles a Python object (")
    assert "lptpipe never unpickles objects" in message
    assert "weights_only=False" not in message and "weights_only` set to `False" not in message
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(ConfigError, match=r"garbage\.pth: .*it is not a plain torch tensor file\. lptpipe never "
                                          r"unpickles objects") as error:
        read_state_dict(garbage)
    assert "weights_only=False" not in str(error.value)


def test_wrapped_state_dict_is_unwrapped(tmp_path, timm_state):
    path = tmp_path / "wrapped.pth"
    torch.save({"state_dict": {k: timm_state[k] for k in ("bn1.weight", "bn1.bias")}, "epoch": 3}, path)
    assert sorted(read_state_dict(path)) == ["bn1.bias", "bn1.weight"]


def test_bad_files_are_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        read_state_dict(tmp_path / "missing.safetensors")
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not a safetensors file")
    with pytest.raises(ConfigError, match="cannot read an ImageNet state dict"):
        read_state_dict(garbage)
    listing = tmp_path / "list.pth"
    torch.save([torch.zeros(1)], listing)
    with pytest.raises(ConfigError, match="not a state dict"):
        read_state_dict(listing)
    # A state dict of another network: nothing fits, which is an error, not a silent no-op.
    other = tmp_path / "resnet.safetensors"
    save_file({"layer1.0.conv1.weight": torch.zeros(64, 64, 3, 3)}, str(other))
    with pytest.raises(ConfigError, match="no tensor of this state dict fits"):
        init_backbone_from_imagenet(b5_backbone(), other)
