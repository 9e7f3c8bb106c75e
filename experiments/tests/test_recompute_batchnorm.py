"""experiments/recompute_batchnorm.py: the BatchNorm statistics it recomputes are the exact mean over the batches,
and nothing else of the module changes."""

from __future__ import annotations

import sys
from pathlib import Path

# The experiment scripts are not a package: their folder goes on sys.path, as when one of them is run. (No
# conftest.py here: a second one would shadow tests/conftest.py, which the product tests import by name.)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
from recompute_batchnorm import recompute_batchnorm_statistics


def test_recomputed_batchnorm_statistics_are_the_exact_mean_over_the_batches() -> None:
    # What the script measured an average against: each batch's mean and unbiased variance, averaged with equal
    # weight, in place of the exponential running statistics.
    generator = torch.Generator().manual_seed(3)
    module = torch.nn.Sequential(torch.nn.Conv2d(2, 3, 1), torch.nn.BatchNorm2d(3, momentum=0.1), torch.nn.ReLU(),
                                 torch.nn.Conv2d(3, 2, 1), torch.nn.BatchNorm2d(2, momentum=0.3))
    batches = [torch.randn(4, 2, 5, 6, generator=generator) * (1 + i) + i for i in range(3)]
    weights_before = {k: v.clone() for k, v in module.named_parameters()}

    assert recompute_batchnorm_statistics(module, iter(batches)) == 12

    def by_batch(bn, x):
        return torch.nn.functional.batch_norm(x, None, None, bn.weight, bn.bias, training=True, eps=bn.eps)

    with torch.no_grad():
        first_out = [module[0](b) for b in batches]
        second_in = [module[3](module[2](by_batch(module[1], x))) for x in first_out]
    for bn, inputs in ((module[1], first_out), (module[4], second_in)):
        means = torch.stack([x.mean(dim=(0, 2, 3)) for x in inputs])
        variances = torch.stack([x.var(dim=(0, 2, 3), unbiased=True) for x in inputs])
        torch.testing.assert_close(bn.running_mean, means.mean(0), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(bn.running_var, variances.mean(0), rtol=1e-5, atol=1e-6)
        assert int(bn.num_batches_tracked) == 3
    assert (module[1].momentum, module[4].momentum) == (0.1, 0.3)
    assert not any(m.training for m in module.modules())
    for name, value in module.state_dict().items():
        if name in weights_before:
            assert torch.equal(value, weights_before[name]), name
