"""2-way FPN, range-aware fusion, semantic head and the composed dense network (lite and B5)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
import torch
from torch import nn

from lptpipe.model.dense import DenseOutput, EfficientLPTDense, efficientlpt_dense
from lptpipe.model.efficientnet import EfficientNetFeatures, range_encoder
from lptpipe.model.fpn import TwoWayFPN
from lptpipe.model.range_aware_fpn import RangeAwareFPN, RangeAwareGate
from lptpipe.model.semantic_head import SemanticHead
from lptpipe.model.semantic_loss import semantic_ohem_loss

B5_FPN_IN = (40, 64, 176, 2048)
REN_CH = (8, 8, 16, 128)


def count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def seeded(*shape: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def lite(num_classes: int = 16) -> EfficientLPTDense:
    torch.manual_seed(0)
    return efficientlpt_dense(
        12.0, 10.0, num_classes, width_multiplier=0.5, depth_multiplier=0.5, fpn_channels=64, head_channels=32
    )


def pyramid_inputs(channels: tuple[int, ...], height: int, width: int, seed: int = 0) -> list[torch.Tensor]:
    strides = (4, 8, 16, 32)
    return [
        seeded(2, c, height // s, width // s, seed=seed + i)
        for i, (c, s) in enumerate(zip(channels, strides, strict=True))
    ]


def test_two_way_fpn_count_and_init() -> None:
    fpn = TwoWayFPN(B5_FPN_IN, 256)
    assert count(fpn) == 3_557_376  # the paper: ~3.56 M (docs/method.md, "Parameter counts")
    assert abs(count(fpn) - 3.56e6) / 3.56e6 < 0.01
    for conv in (m for m in fpn.modules() if isinstance(m, nn.Conv2d)):
        fan_in = conv.in_channels * conv.kernel_size[0] * conv.kernel_size[1]
        fan_out = conv.out_channels * conv.kernel_size[0] * conv.kernel_size[1]
        assert conv.bias is None
        assert conv.weight.abs().max() <= math.sqrt(6.0 / (fan_in + fan_out))


def test_two_way_fpn_wiring() -> None:
    # Top-down adds the 2x nearest-upsampled coarser sum, bottom-up the stride-2 subsampled finer sum.
    fpn = TwoWayFPN((3, 4, 5, 6), 8).eval()
    c = pyramid_inputs((3, 4, 5, 6), 64, 128)
    with torch.no_grad():
        out = fpn(c)
        top = [fpn.lateral_top_down[i](c[i]) for i in range(4)]
        bottom = [fpn.lateral_bottom_up[i](c[i]) for i in range(4)]
        for i in (2, 1, 0):
            top[i] = top[i] + top[i + 1].repeat_interleave(2, dim=2).repeat_interleave(2, dim=3)
        for i in (1, 2, 3):
            bottom[i] = bottom[i] + bottom[i - 1][..., ::2, ::2]
        for i in range(4):
            torch.testing.assert_close(out[i], fpn.output[i](top[i] + bottom[i]))
    assert [o.shape[1:] for o in out] == [(8, 16, 32), (8, 8, 16), (8, 4, 8), (8, 2, 4)]


def test_range_gate_blends_fused_and_pyramid_features() -> None:
    gate = RangeAwareGate(6, 3).eval()
    p, r = seeded(1, 6, 4, 5, seed=1), seeded(1, 3, 4, 5, seed=2)
    with torch.no_grad():
        fused = gate.range_conv(torch.cat((p, r), dim=1))
        w = torch.sigmoid(gate.gate_conv(fused))
        torch.testing.assert_close(gate(p, r), w * fused + (1 - w) * p)
        gate.gate_conv.weight.zero_()
        gate.gate_conv.bias.fill_(40.0)
        torch.testing.assert_close(gate(p, r), fused)
        gate.gate_conv.bias.fill_(-40.0)
        torch.testing.assert_close(gate(p, r), p)
    with pytest.raises(ValueError, match="differ in size"):
        gate(p, seeded(1, 3, 2, 2))


def test_range_aware_fpn_count_and_shapes() -> None:
    neck = RangeAwareFPN(B5_FPN_IN, REN_CH, 256)
    # 2-way FPN + per level: conv unit (256 + ren) -> 256 and gate conv 256 -> 256 with bias.
    assert count(neck) == 3_557_376 + sum((256 + c) * 256 + 512 + 256 * 256 + 256 for c in REN_CH) == 4_125_696
    small = RangeAwareFPN((3, 4, 5, 6), (2, 2, 3, 7), 8).eval()
    with torch.no_grad():
        out = small(pyramid_inputs((3, 4, 5, 6), 64, 128), pyramid_inputs((2, 2, 3, 7), 64, 128, seed=9))
    assert [o.shape[1:] for o in out] == [(8, 16, 32), (8, 8, 16), (8, 4, 8), (8, 2, 4)]


def test_semantic_head_counts() -> None:
    eps_style = SemanticHead(19, range_guided=False)
    assert count(eps_style) == 1_206_547  # the paper: EPS-style head, 19 classes, ~1.2 M
    assert abs(count(eps_style) - 1.2e6) / 1.2e6 < 0.01
    lps = SemanticHead(16)
    assert count(lps) == 1_394_464
    assert lps.dpc32.project.conv.in_channels == 6 * 256  # the merge branch joins the concat
    assert lps.dpc16.project.conv.in_channels == 5 * 256
    assert lps.lsfe8.convs[0].depthwise.conv.in_channels == 128  # after the 1x1 reduction
    assert lps.lsfe4.convs[0].depthwise.conv.in_channels == 256
    assert lps.offset32.in_channels == 128 and lps.offset8.in_channels == 8
    assert lps.dpc32.branches[3].depthwise.conv.dilation == (18, 15)


def test_semantic_head_shapes_and_range_guidance() -> None:
    head = SemanticHead(5, in_channels=16, head_channels=8, range_channels=(3, 7)).eval()
    features = pyramid_inputs((16, 16, 16, 16), 64, 256)
    ren = pyramid_inputs((2, 3, 4, 7), 64, 256, seed=20)
    with torch.no_grad():
        logits, feature = head(features, ren, (64, 256))
        assert logits.shape == (2, 5, 64, 256)
        assert feature.shape == (2, 32, 16, 64)
        # The REN maps steer the dilations: other REN features, other output.
        other_logits, _ = head(features, pyramid_inputs((2, 3, 4, 7), 64, 256, seed=40), (64, 256))
        assert not torch.allclose(logits, other_logits)
        plain = SemanticHead(5, in_channels=16, head_channels=8, range_guided=False).eval()
        torch.testing.assert_close(plain(features, None, (64, 256))[0], plain(features, ren, (64, 256))[0])
    with pytest.raises(ValueError, match="REN"):
        head(features, None, (64, 256))


def test_lite_dense_shapes_at_every_level() -> None:
    model = lite().eval()
    with torch.no_grad():
        out = model(seeded(2, 5, 64, 1024))
    assert isinstance(out, DenseOutput)
    assert {k: tuple(v.shape) for k, v in out.pyramid.items()} == {
        "p4": (2, 64, 16, 256),
        "p8": (2, 64, 8, 128),
        "p16": (2, 64, 4, 64),
        "p32": (2, 64, 2, 32),
    }
    assert {k: tuple(v.shape) for k, v in out.range_features.items()} == {
        "r4": (2, 8, 16, 256),
        "r8": (2, 8, 8, 128),
        "r16": (2, 16, 4, 64),
        "r32": (2, 128, 2, 32),
    }
    assert out.semantic_logits.shape == (2, 16, 64, 1024)
    assert out.semantic_feature.shape == (2, model.semantic_feature_channels, 16, 256)
    assert model.semantic_feature_channels == 128


def test_lite_dense_accepts_sizes_that_are_not_multiples_of_32() -> None:
    model = lite().eval()
    with torch.no_grad():
        out = model(seeded(1, 5, 40, 200))
    assert out.pyramid["p32"].shape[-2:] == (2, 7)
    assert out.range_features["r32"].shape[-2:] == (2, 7)
    assert out.semantic_logits.shape == (1, 16, 40, 200)


def test_every_parameter_gets_a_gradient_from_the_semantic_loss() -> None:
    model = lite().train()
    image = seeded(2, 5, 64, 256, seed=3)
    labels = torch.randint(0, 16, (2, 64, 256), generator=torch.Generator().manual_seed(4))
    labels[:, :8] = 255
    loss = semantic_ohem_loss(model(image).semantic_logits, labels)
    loss.backward()
    assert torch.isfinite(loss)
    missing = [name for name, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert missing == []
    assert sum(1 for _ in model.parameters()) > 200


def test_eval_forward_is_deterministic() -> None:
    model = lite().eval()
    image = seeded(1, 5, 64, 512, seed=5)
    with torch.no_grad():
        first, second = model(image), model(image)
    assert torch.equal(first.semantic_logits, second.semantic_logits)
    assert all(torch.equal(first.pyramid[k], second.pyramid[k]) for k in first.pyramid)


def test_composition_checks_channels() -> None:
    backbone = EfficientNetFeatures(0.5, 0.5, 5)
    ren = range_encoder()
    head = SemanticHead(16, in_channels=64, head_channels=32)
    with pytest.raises(ValueError, match="neck expects"):
        EfficientLPTDense(backbone, ren, RangeAwareFPN(B5_FPN_IN, REN_CH, 64), head)
    neck = RangeAwareFPN(backbone.out_channels, REN_CH, 64)
    with pytest.raises(ValueError, match="semantic head expects"):
        EfficientLPTDense(backbone, ren, neck, SemanticHead(16, in_channels=32))
    model = EfficientLPTDense(backbone, ren, neck, head)
    with pytest.raises(ValueError, match=r"\(B, 5, H, W\)"):
        model(torch.zeros(1, 4, 64, 64))


B5_FORWARD_SCRIPT = """
import json, resource, time
import torch
from lptpipe.model.dense import efficientlpt_dense
torch.manual_seed(0)
model = efficientlpt_dense(12.0, 12.0, 16).eval()
image = torch.randn(1, 5, 256, 4096, generator=torch.Generator().manual_seed(6))
start = time.perf_counter()
with torch.no_grad():
    out = model(image)
seconds = time.perf_counter() - start
shapes = {k: list(v.shape) for k, v in {**out.pyramid, **out.range_features}.items()}
shapes["logits"] = list(out.semantic_logits.shape)
shapes["feature"] = list(out.semantic_feature.shape)
print(json.dumps({
    "seconds": seconds,
    "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
    "backbone_parameters": sum(p.numel() for p in model.backbone.parameters()),
    "finite": bool(torch.isfinite(out.semantic_logits).all()),
    "shapes": shapes,
}))
"""


@pytest.mark.slow
def test_b5_forward_at_256_by_4096() -> None:
    # A fresh interpreter, so the peak memory is this forward's and not that of earlier tests.
    run = subprocess.run([sys.executable, "-c", B5_FORWARD_SCRIPT], capture_output=True, text=True, check=True)
    report = json.loads(run.stdout.strip().splitlines()[-1])
    print(f"B5 dense forward 1x5x256x4096: {report['seconds']:.1f} s, peak RSS {report['peak_gb']:.2f} GB")
    assert report["backbone_parameters"] == 23_170_512
    assert report["finite"]
    assert report["shapes"] == {
        "p4": [1, 256, 64, 1024],
        "p8": [1, 256, 32, 512],
        "p16": [1, 256, 16, 256],
        "p32": [1, 256, 8, 128],
        "r4": [1, 8, 64, 1024],
        "r8": [1, 8, 32, 512],
        "r16": [1, 16, 16, 256],
        "r32": [1, 128, 8, 128],
        "logits": [1, 16, 256, 4096],
        "feature": [1, 512, 64, 1024],
    }
    assert report["peak_gb"] < 4.0  # measured ~1.1 GB; the brief's ceiling is 8 GB
