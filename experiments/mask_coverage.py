"""How much of its box an instance's mask target covers, by input size and training.mask_gap.

A range image leaves rows without a point inside every object (between the beams), so an instance's labelled
pixels form a comb; the mask targets fill runs of up to mask_gap void pixels between two of its pixels
(lptpipe.model.targets.fill_mask_gaps). The comb widens with the input size, and a gap left open is a comb the
mask head must learn to draw. This prints, per input size and gap, the median share of an instance's tight box
that its target covers (instances whose box holds at least 16 pixels), over a seeded sample of a split's triplets
built as training builds them (heldout_loss.py's sample, no augmentation):

    python experiments/mask_coverage.py --data D [--version v1.0-trainval] [--split val] [--triplets 12]
        [--size 64x1024:1,3 --size 128x2048:1,3,5 --size 256x4096:1,3,7]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from heldout_loss import sampled_dataset

from lptpipe.model.preprocess import resize_panoptic
from lptpipe.model.targets import build_target

DEFAULT_SIZES = ("64x1024:1,3", "128x2048:1,3,5", "256x4096:1,3,7")


def parse_size(text: str) -> tuple[tuple[int, int], list[int]]:
    """'128x2048:1,3' -> ((128, 2048), [1, 3])."""
    try:
        size, gaps = text.split(":")
        height, width = (int(v) for v in size.split("x"))
        return (height, width), [int(g) for g in gaps.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size {text!r}: expected HxW:GAP[,GAP...], e.g. 128x2048:1,3") from None


def box_coverage(semantic: np.ndarray, instance: np.ndarray, mask_gap: int, min_box: int = 16) -> np.ndarray:
    """Per instance whose box holds >= min_box pixels: mask pixels / box pixels of its training target."""
    target = build_target(semantic, instance, mask_gap=mask_gap)
    boxes = target.boxes.numpy()
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    covered = target.masks.reshape(target.num_instances, -1).sum(dim=1).numpy()
    big = area >= min_box
    return covered[big] / area[big]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument("--split", default="val")
    parser.add_argument("--triplets", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=parse_size, action="append", help="HxW:GAP[,GAP...] (repeatable)")
    args = parser.parse_args()
    sizes = args.size or [parse_size(s) for s in DEFAULT_SIZES]

    # The native triplets of heldout_loss.py's sample; the dataset's own input size is not used.
    dataset, total = sampled_dataset(args.data, args.version, args.split, args.triplets, args.seed, sizes[0][0])
    panoptics = [dataset.triplet(i)[1] for i in range(len(dataset))]
    print(f"{args.data} {args.split}: {len(dataset)} of {total} triplets (seed {args.seed})")
    for size, gaps in sizes:
        resized = [resize_panoptic(p, size) for p in panoptics]
        for gap in gaps:
            shares = np.concatenate([box_coverage(s, i, gap) for s, i in resized])
            print(f"{size[0]} x {size[1]}, mask_gap {gap}: median box coverage {np.median(shares):.3f} "
                  f"({shares.shape[0]} instances)")


if __name__ == "__main__":
    main()
