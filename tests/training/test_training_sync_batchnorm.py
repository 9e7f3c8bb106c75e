"""GroupBatchNorm: nn.BatchNorm2d alone, and over 2 gloo processes one batch norm over the concatenated batch."""

from __future__ import annotations

import socket
from datetime import timedelta
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from lptpipe.training.sync_batchnorm import (
    GroupBatchNorm,
    batchnorm_for_training,
    convert_for_distributed,
    convert_to_group_batchnorm,
)

WORLD_SIZE = 2


def _problem() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Input (4, 3, 5, 6), the loss's weights on the output, and the affine weight and bias (the same on all ranks)."""
    gen = torch.Generator().manual_seed(7)
    # Channels with a mean far from 0, where one-pass E[x²] - E[x]² variance would lose digits.
    x = torch.randn(4, 3, 5, 6, generator=gen) * 2.0 + torch.tensor([3.0, -1.0, 0.5]).view(1, 3, 1, 1)
    loss_weights = torch.randn(4, 3, 5, 6, generator=gen)
    weight = torch.rand(3, generator=gen) + 0.5
    bias = torch.randn(3, generator=gen)
    return x, loss_weights, weight, bias


def _set_affine(bn: nn.modules.batchnorm._BatchNorm, weight: torch.Tensor, bias: torch.Tensor) -> None:
    with torch.no_grad():
        bn.weight.copy_(weight)
        bn.bias.copy_(bias)


def _worker(rank: int, init_method: str, out_dir: str) -> None:
    """One rank: forward/backward of its half of the batch, results to out_dir/rank{rank}.pt."""
    torch.set_num_threads(1)
    # A timeout so that a broken collective fails the test rather than hanging it.
    dist.init_process_group(
        "gloo", init_method=init_method, rank=rank, world_size=WORLD_SIZE, timeout=timedelta(seconds=30)
    )
    try:
        x, loss_weights, weight, bias = _problem()
        half = slice(2 * rank, 2 * rank + 2)
        bn = GroupBatchNorm(3, momentum=0.1)
        _set_affine(bn, weight, bias)
        x_half = x[half].clone().requires_grad_()
        out = bn(x_half)
        (out * loss_weights[half]).sum().backward()
        affine_grads = torch.cat([bn.weight.grad, bn.bias.grad])
        dist.all_reduce(affine_grads)

        # bf16 input (as under autocast): statistics in fp32, output in bf16.
        out_bf16 = GroupBatchNorm(3)(x[half].bfloat16())
        torch.save(
            {
                "out": out.detach(),
                "input_grad": x_half.grad,
                "affine_grads": affine_grads,
                "running_mean": bn.running_mean,
                "running_var": bn.running_var,
                "num_batches_tracked": bn.num_batches_tracked,
                "out_bf16": out_bf16,
            },
            Path(out_dir) / f"rank{rank}.pt",
        )
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _loopback_interface() -> str:
    names = [name for _, name in socket.if_nameindex() if name.startswith("lo")]
    if not names:
        pytest.skip("no loopback network interface found")
    return names[0]


def test_equals_batchnorm2d_without_distributed() -> None:
    x, loss_weights, weight, bias = _problem()
    ours, theirs = GroupBatchNorm(3), nn.BatchNorm2d(3)
    for bn in (ours, theirs):
        _set_affine(bn, weight, bias)
    for step in range(2):
        inputs, outputs = [], []
        for bn in (ours, theirs):
            inputs.append((x + step).requires_grad_())
            outputs.append(bn(inputs[-1]))
            (outputs[-1] * loss_weights).sum().backward()
        assert torch.equal(outputs[0], outputs[1])
        assert torch.equal(inputs[0].grad, inputs[1].grad)
        assert torch.equal(ours.weight.grad, theirs.weight.grad)
        assert torch.equal(ours.bias.grad, theirs.bias.grad)
    for name in ("running_mean", "running_var", "num_batches_tracked"):
        assert torch.equal(getattr(ours, name), getattr(theirs, name)), name
    ours.eval()
    theirs.eval()
    assert torch.equal(ours(x), theirs(x))


def _small_net() -> nn.Module:
    return nn.Sequential(
        nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU(), nn.Sequential(nn.Conv2d(4, 5, 1), nn.BatchNorm2d(5))
    )


def test_convert_keeps_weights_and_buffers_and_replaces_every_batchnorm() -> None:
    torch.manual_seed(0)
    net = _small_net()
    with torch.no_grad():
        for bn in (net[1], net[3][1]):
            bn.weight.uniform_(0.5, 1.5)
            bn.bias.uniform_(-1.0, 1.0)
            bn.running_mean.uniform_(-1.0, 1.0)
            bn.running_var.uniform_(0.5, 2.0)
            bn.num_batches_tracked.fill_(3)
    net[1].bias.requires_grad_(False)
    net.eval()
    before = {name: tensor.clone() for name, tensor in net.state_dict().items()}

    converted = convert_to_group_batchnorm(net)
    assert [type(m) for m in converted.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)] == [
        GroupBatchNorm,
        GroupBatchNorm,
    ]
    assert not any(type(m) is nn.BatchNorm2d for m in converted.modules())
    after = converted.state_dict()
    assert list(after) == list(before)
    for name, tensor in before.items():
        assert torch.equal(after[name], tensor), name
    assert not converted[1].bias.requires_grad and converted[1].weight.requires_grad
    assert not any(m.training for m in converted.modules())
    x = torch.randn(2, 3, 6, 6)
    assert torch.equal(converted(x), net(x))


def test_convert_for_distributed_on_cpu_gives_group_batchnorm() -> None:
    converted = convert_for_distributed(_small_net(), torch.device("cpu"))
    assert isinstance(converted[1], GroupBatchNorm)
    assert isinstance(converted[3][1], GroupBatchNorm)


@pytest.mark.skipif(not dist.is_available() or not dist.is_gloo_available(), reason="needs torch.distributed gloo")
def test_two_gloo_processes_equal_one_batchnorm_over_the_whole_batch(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Inherited by the spawned workers: one thread each on a small machine, and gloo bound to the loopback
    # interface rather than to whatever address the hostname resolves to.
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("GLOO_SOCKET_IFNAME", _loopback_interface())
    init_method = f"tcp://127.0.0.1:{_free_port()}"
    mp.spawn(_worker, args=(init_method, str(tmp_path)), nprocs=WORLD_SIZE, start_method="spawn")
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(WORLD_SIZE)]

    x, loss_weights, weight, bias = _problem()
    reference = nn.BatchNorm2d(3, momentum=0.1)
    _set_affine(reference, weight, bias)
    x = x.requires_grad_()
    out = reference(x)
    (out * loss_weights).sum().backward()

    def max_diff(ours: torch.Tensor, theirs: torch.Tensor) -> float:
        assert ours.shape == theirs.shape
        return (ours - theirs).abs().max().item()

    assert max_diff(torch.cat([r["out"] for r in ranks]), out.detach()) < 1e-5
    # Equal only if the all-reduce's backward sums the gradients of the global statistics over the ranks.
    assert max_diff(torch.cat([r["input_grad"] for r in ranks]), x.grad) < 1e-5
    for r in ranks:
        assert max_diff(r["affine_grads"], torch.cat([reference.weight.grad, reference.bias.grad])) < 1e-5
        assert max_diff(r["running_mean"], reference.running_mean) < 1e-5
        assert max_diff(r["running_var"], reference.running_var) < 1e-5
        assert int(r["num_batches_tracked"]) == 1
    out_bf16 = torch.cat([r["out_bf16"] for r in ranks])
    assert out_bf16.dtype == torch.bfloat16
    plain = nn.functional.batch_norm(x.detach(), None, None, training=True)
    assert max_diff(out_bf16.float(), plain) < 0.05


def test_training_batch_norms_use_one_arithmetic_on_any_split_on_the_cpu() -> None:
    def network() -> nn.Module:
        torch.manual_seed(0)
        return nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU())

    cpu = torch.device("cpu")
    same = batchnorm_for_training(network(), cpu, distributed=False, same_on_any_split=True)
    layers = [m for m in same.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    assert len(layers) == 1 and isinstance(layers[0], GroupBatchNorm) and layers[0].alone_too
    legacy = batchnorm_for_training(network(), cpu, distributed=False, same_on_any_split=False)
    assert type(legacy[1]) is nn.BatchNorm2d  # the runs from before image-wise training keep torch's kernel
    assert isinstance(batchnorm_for_training(network(), cpu, distributed=True, same_on_any_split=False)[1],
                      GroupBatchNorm)
    # Alone, its own statistics are torch's to rounding, and its running statistics move the same way.
    x = torch.randn(4, 3, 6, 7, generator=torch.Generator().manual_seed(1)) * 3 + 1
    reference = network().train()
    assert torch.allclose(same.train()(x), reference(x), atol=1e-5)
    assert torch.allclose(same[1].running_var, reference[1].running_var, atol=1e-6)
