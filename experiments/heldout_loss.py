"""The training loss of checkpoints on held-out triplets, with BatchNorm's running statistics as inference uses them.

Ranks checkpoints of one training (cycles, sibling runs, their averages: `lptpipe average`) on more data than the
pipeline's score of a mini_val split can: every checkpoint sees the same seeded sample of triplets, built as
training builds them (lptpipe.training.data.TripletDataset, the [project] and [accumulate] defaults), in the same
batches and with the same RoI sampling draws. The network is in training mode, so the losses are the training
losses, except that every BatchNorm layer is in eval mode: a model's running statistics, which an average also
averages, are part of what it is measured on. The loss a run logs while training (batch statistics, augmented
samples) is not comparable with these figures.

    python experiments/heldout_loss.py --data D --version v1.0-trainval [--split val] [--triplets 120]
        [--batch-size 4] [--seed 0] [--threads 1] CHECKPOINT [CHECKPOINT ...]
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.geometry.projection import ProjectionParams
from lptpipe.model.checkpoint import load_checkpoint
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.training.config import load_training_config
from lptpipe.training.data import TripletDataset, collate, split_samples


def sampled_triplets(
    data: Path, version: str, split: str, count: int, seed: int, model, mask_gap: int | None = None
) -> tuple[TripletDataset, int]:
    """A seeded sample of at most `count` triplets of a split, built as training builds them (the [project] and
    [accumulate] stage defaults), prepared for model's input size and normalisation, not augmented, with the mask
    targets of mask_gap (None: the training table of the model's config); and how many triplets the split holds."""
    if mask_gap is None:
        mask_gap = load_training_config(model.config.name).mask_gap
    return sampled_dataset(data, version, split, count, seed, model.config.input_size, model.normalisation, mask_gap)


def sampled_dataset(
    data: Path, version: str, split: str, count: int, seed: int, input_size, normalisation=None, mask_gap: int = 1
) -> tuple[TripletDataset, int]:
    """sampled_triplets for any input size: the same seeded choice of triplets (normalisation None: targets and
    native triplets only)."""
    defaults = load_stage_defaults()
    projection = ProjectionParams.from_mapping(defaults["project"])
    reader = NuScenesReader(data, version)
    keys = split_samples(reader, split)
    chosen = np.random.default_rng(seed).choice(len(keys), min(count, len(keys)), replace=False)
    dataset = TripletDataset(reader, [keys[i] for i in chosen], projection, int(defaults["accumulate"]["num_scans"]),
                             tuple(input_size), normalisation, mask_gap=mask_gap)
    return dataset, len(keys)


def sample_batches(dataset: TripletDataset, batch_size: int) -> Iterator[tuple[torch.Tensor, list]]:
    """(images, targets) of the dataset's samples in order, batch_size at a time (the last batch may be smaller)."""
    for start in range(0, len(dataset), batch_size):
        yield collate([dataset[i] for i in range(start, min(len(dataset), start + batch_size))])


def heldout_losses(model: torch.nn.Module, batches: list, seed: int) -> dict[str, float]:
    """Mean of each loss term over the batches, BatchNorm in eval mode, RoI sampling seeded."""
    model.train()
    for module in model.modules():
        if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
            module.eval()
    sums: dict[str, float] = {}
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        torch.manual_seed(seed)
        for images, targets in batches:
            for name, value in model(images, targets).items():
                sums[name] = sums.get(name, 0.0) + float(value)
    return {name: total / len(batches) for name, total in sums.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", type=Path, nargs="+")
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument("--split", default="val")
    parser.add_argument("--triplets", type=int, default=120)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--mask-gap", type=int, default=None,
                        help="training.mask_gap of the targets (default: the config's training table)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    first = load_checkpoint(args.checkpoints[0])
    dataset, total = sampled_triplets(args.data, args.version, args.split, args.triplets, args.seed, first,
                                      args.mask_gap)
    batches = list(sample_batches(dataset, args.batch_size))
    print(f"{args.data} {args.split}: {len(dataset)} of {total} triplets (seed {args.seed}), batch {args.batch_size}")
    for index, path in enumerate(args.checkpoints):
        model = first if index == 0 else load_checkpoint(path)
        if model.normalisation != first.normalisation or model.config.input_size != first.config.input_size:
            raise SystemExit(f"{path}: another input normalisation or size than {args.checkpoints[0]}'s; the "
                             "triplets are prepared for that one")
        losses = heldout_losses(model, batches, args.seed)
        terms = "  ".join(f"{name.removeprefix('loss_')} {value:.3f}" for name, value in losses.items())
        print(f"{path}: total {sum(losses.values()):.4f}  {terms}", flush=True)


if __name__ == "__main__":
    main()
