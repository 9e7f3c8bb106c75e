"""A checkpoint's BatchNorm running statistics recomputed on training triplets (SWA's "bn update", Izmailov et al.
2018), written to a new checkpoint, for comparing with the statistics `lptpipe average` gives a mean of weights
(the members' mean).

The network runs over a seeded sample of unaugmented triplets (heldout_loss.py's, from the train split
by default) in evaluation mode, except that every BatchNorm normalises by its batch and accumulates the exact mean
of the batches' statistics (momentum None). Only the running means and variances change; the checkpoint's
metadata is kept. Score the result with heldout_loss.py and `lptpipe run --checkpoint OUT`.

    python experiments/recompute_batchnorm.py --data D [--version v1.0-trainval] [--split train] [--triplets 200]
        [--batch-size 4] [--seed 0] [--threads 1] CHECKPOINT OUT
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable
from pathlib import Path

import torch
from heldout_loss import sample_batches, sampled_triplets
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm

from lptpipe.model.checkpoint import RESERVED_KEYS, load_checkpoint, read_checkpoint_metadata, save_checkpoint


def batchnorm_layers(module: nn.Module) -> list[_BatchNorm]:
    return [m for m in module.modules() if isinstance(m, _BatchNorm)]


def recompute_batchnorm_statistics(module: nn.Module, batches: Iterable[torch.Tensor]) -> int:
    """Replace the running statistics of every BatchNorm in `module` by their mean over the batches it is run on;
    the number of images seen. The module is left in evaluation mode with its layers' momenta as they were."""
    layers = batchnorm_layers(module)
    if not layers:
        raise ValueError("the module has no BatchNorm layers")
    momenta = [layer.momentum for layer in layers]
    module.eval()
    for layer in layers:
        layer.reset_running_stats()
        layer.momentum = None
        layer.train()
    seen = 0
    try:
        with torch.no_grad():
            for images in batches:
                module(images)
                seen += images.shape[0]
    finally:
        for layer, momentum in zip(layers, momenta, strict=True):
            layer.momentum = momentum
        module.eval()
    return seen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument("--split", default="train")
    parser.add_argument("--triplets", type=int, default=200)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.out.resolve() == args.checkpoint.resolve():
        raise SystemExit(f"{args.out}: is the checkpoint read; write the result to another file")
    torch.set_num_threads(args.threads)

    model = load_checkpoint(args.checkpoint)
    # Every BatchNorm of EfficientLPT lies in its dense part (backbone, range encoder, FPN); the heads after it
    # have none, so the dense pass alone sees them all.
    if len(batchnorm_layers(model)) != len(batchnorm_layers(model.dense)):
        raise SystemExit(f"{args.checkpoint}: BatchNorm layers outside the dense part; this script runs only that")
    dataset, total = sampled_triplets(args.data, args.version, args.split, args.triplets, args.seed, model)
    images = (batch[0] for batch in sample_batches(dataset, args.batch_size))
    seen = recompute_batchnorm_statistics(model.dense, images)
    metadata = {k: v for k, v in read_checkpoint_metadata(args.checkpoint).items() if k not in RESERVED_KEYS}
    save_checkpoint(args.out, model, metadata=metadata)
    print(f"{args.out}: {args.checkpoint}'s weights, BatchNorm statistics from {seen} of the {total} triplets of "
          f"{args.data} {args.split} (seed {args.seed}), batch {args.batch_size}")


if __name__ == "__main__":
    main()
