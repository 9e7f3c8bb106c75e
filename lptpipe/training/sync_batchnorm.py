"""Batch norm synchronised over a torch.distributed process group, on any device (the CPU with gloo included).

torch's nn.SyncBatchNorm refuses CPU tensors. GroupBatchNorm computes the statistics of the global batch with
two small autograd-aware all-reduces per layer (count and sum, then the sum of squared deviations from the
global mean), so that its outputs and gradients are those of one batch norm over the ranks' concatenated batches.
Every rank of the group must run every such layer forward and backward the same number of times, or the
collectives hang (as with nn.SyncBatchNorm).
"""

from __future__ import annotations

import warnings

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.modules.batchnorm import _BatchNorm


def _all_reduce_sum(tensor: Tensor, group: dist.ProcessGroup | None) -> Tensor:
    """The sum over the group's ranks; its backward sums the gradients over the ranks too. No group: one rank."""
    if group is None:
        return tensor
    # Imported here: the module fails to import on torch builds without distributed support.
    import torch.distributed.nn.functional as dist_nn

    # Recent torch marks this function deprecated in favour of torch.distributed._functional_collectives, whose
    # autograd support is much younger than the torch 2.3 this project still supports.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*all_reduce is deprecated", category=FutureWarning)
        return dist_nn.all_reduce(tensor, op=dist.ReduceOp.SUM, group=group)


class GroupBatchNorm(_BatchNorm):
    """Batch norm whose training statistics are those of the whole batch of its process group (default: world).

    Outside training with torch.distributed initialised and more than one rank in the group, exactly
    nn.BatchNorm2d (or 1d/3d: any input of at least 2 dims, channels in dim 1).
    """

    def __init__(
        self,
        num_features: int,
        eps: float = 1e-5,
        momentum: float | None = 0.1,
        affine: bool = True,
        track_running_stats: bool = True,
        process_group: dist.ProcessGroup | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        alone_too: bool = False,
    ) -> None:
        super().__init__(num_features, eps, momentum, affine, track_running_stats, device=device, dtype=dtype)
        self.process_group = process_group
        # Its own statistics in training also without a group to share them with, so that one process and many
        # compute the same numbers: torch's kernel rounds otherwise, and training amplifies any difference.
        self.alone_too = alone_too

    def _check_input_dim(self, input: Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def _sync_group(self) -> dist.ProcessGroup | None:
        """The group to synchronise over now, or None where this forward is a plain batch norm's."""
        if not self.training or not dist.is_available() or not dist.is_initialized():
            return None
        group = self.process_group if self.process_group is not None else dist.group.WORLD
        # get_world_size is -1 on a rank outside the group: it normalises over its own batch.
        return group if dist.get_world_size(group) > 1 else None

    def forward(self, input: Tensor) -> Tensor:
        self._check_input_dim(input)
        group = self._sync_group()
        if group is None and not (self.training and self.alone_too):
            return super().forward(input)
        if input.shape[1] != self.num_features:
            raise ValueError(f"expected {self.num_features} channels in dim 1, got input of shape {tuple(input.shape)}")

        # Elementwise math in fp32 (bf16/fp16 inputs under autocast are upcast, fp64 kept), but the
        # per-channel reductions, the all-reduces and mean/var in float64: torch's CPU batch norm accumulates
        # in double too, and float64 sums of a large global batch barely depend on the ranks' summation order.
        compute = torch.float64 if input.dtype == torch.float64 else torch.float32
        x = input.to(compute)
        dims = [0, *range(2, x.dim())]
        shape = [1, -1] + [1] * (x.dim() - 2)

        local_count = torch.full((1,), x.numel() // x.shape[1], dtype=torch.float64, device=x.device)
        count_and_sum = _all_reduce_sum(torch.cat([local_count, x.sum(dims, dtype=torch.float64)]), group)
        count = count_and_sum[0].detach()  # not a function of x: no gradient to carry
        if count.item() <= 1:
            raise ValueError(f"expected more than 1 value per channel in the group's batch, got input {input.shape}")
        mean = count_and_sum[1:] / count

        # Two passes (deviations from the global mean) rather than E[x²] - E[x]², which cancels badly
        # where |mean| >> std.
        centred = x - mean.to(compute).view(shape)
        var = _all_reduce_sum(centred.square().sum(dims, dtype=torch.float64), group) / count
        out = centred * torch.rsqrt(var + self.eps).to(compute).view(shape)
        if self.weight is not None:
            out = out * self.weight.to(compute).view(shape)
        if self.bias is not None:
            out = out + self.bias.to(compute).view(shape)

        if self.track_running_stats and self.running_mean is not None and self.running_var is not None:
            self._update_running_stats(mean.detach(), var.detach() * (count / (count - 1)))
        return out.to(input.dtype)

    @torch.no_grad()
    def _update_running_stats(self, mean: Tensor, unbiased_var: Tensor) -> None:
        """nn.BatchNorm's update: exponential average by momentum, cumulative average where momentum is None."""
        assert self.running_mean is not None and self.running_var is not None
        factor = 0.0 if self.momentum is None else self.momentum
        if self.num_batches_tracked is not None:
            self.num_batches_tracked.add_(1)
            if self.momentum is None:
                factor = 1.0 / float(self.num_batches_tracked)
        self.running_mean.copy_((1.0 - factor) * self.running_mean.double() + factor * mean)
        self.running_var.copy_((1.0 - factor) * self.running_var.double() + factor * unbiased_var)


def convert_to_group_batchnorm(module: nn.Module, process_group: dist.ProcessGroup | None = None) -> nn.Module:
    """`module` with every batch norm (1d/2d/3d, nn.SyncBatchNorm too) replaced by a GroupBatchNorm; recursive.

    As nn.SyncBatchNorm.convert_sync_batchnorm, the new layers share the old ones' parameter and buffer
    tensors (so requires_grad, device and dtype carry over, and an optimiser made before stays valid).
    """
    converted = module
    if isinstance(module, _BatchNorm) and not isinstance(module, GroupBatchNorm):
        if isinstance(module, nn.modules.lazy.LazyModuleMixin) and module.has_uninitialized_params():
            raise ValueError(f"{type(module).__name__} has no shape yet: run a forward pass before converting it")
        converted = GroupBatchNorm(
            module.num_features,
            module.eps,
            module.momentum,
            module.affine,
            module.track_running_stats,
            process_group,
        )
        # Assigned rather than passed as bias=False: that keyword is newer than torch 2.3.
        converted.weight = module.weight
        converted.bias = module.bias
        converted.running_mean = module.running_mean
        converted.running_var = module.running_var
        converted.num_batches_tracked = module.num_batches_tracked
        converted.training = module.training
        if hasattr(module, "qconfig"):
            converted.qconfig = module.qconfig
    for name, child in module.named_children():
        converted.add_module(name, convert_to_group_batchnorm(child, process_group))
    return converted


def convert_for_distributed(module: nn.Module, device: torch.device) -> nn.Module:
    """`module` with synchronised batch norms for data-parallel training on `device`.

    nn.SyncBatchNorm (its fused kernels) on CUDA, GroupBatchNorm elsewhere (nn.SyncBatchNorm refuses CPU input).
    """
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    return convert_to_group_batchnorm(module)


def batchnorm_for_training(module: nn.Module, device: torch.device, distributed: bool, same_on_any_split: bool
                           ) -> nn.Module:
    """The batch norms a training run uses: synchronised where it is distributed; on the CPU, where the run is to
    give the same model however its batch is split (training.per_triplet), GroupBatchNorm on one process too, so
    that every split computes the statistics with the same arithmetic (measured: with torch's kernel on one
    process and GroupBatchNorm on two, a rounding-level difference flipped a sampled RoI within 3 iterations).
    CUDA's kernels are not deterministic to begin with: there one process keeps torch's batch norm."""
    if device.type != "cuda" and same_on_any_split:
        converted = convert_to_group_batchnorm(module)
        for layer in converted.modules():
            if isinstance(layer, GroupBatchNorm):
                layer.alone_too = True
        return converted
    if distributed:
        return convert_for_distributed(module, device)
    return module
