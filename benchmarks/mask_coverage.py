"""How much of its box an instance's mask target covers, by input size and training.mask_gap.

A range image leaves rows without a point inside every object (between the beams), so an instance's labelled
pixels form a comb; the mask targets fill runs of up to mask_gap void pixels between two of its pixels
(lptpipe.model.targets.fill_mask_gaps). The comb widens with the input size, and a gap left open is a comb the
mask head must learn to draw. This prints, per input size and gap, the median share of an instance's tight box
that its target covers (instances whose box holds at least 16 pixels), over a seeded sample of a split's triplets
built as training builds them (the [project] and [accumulate] stage defaults, no augmentation):

    python benchmarks/mask_coverage.py --data D [--version v1.0-trainval] [--split val] [--triplets 12]
        [--size 64x1024:1,3 --size 128x2048:1,3,5 --size 256x4096:1,3,7]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.geometry.projection import ProjectionParams
from lptpipe.model.preprocess import resize_panoptic
from lptpipe.model.sample import triplet_sample
from lptpipe.model.targets import build_target
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.training.data import split_samples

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

    defaults = load_stage_defaults()
    projection = ProjectionParams.from_mapping(defaults["project"])
    reader = NuScenesReader(args.data, args.version)
    keys = split_samples(reader, args.split)
    chosen = np.random.default_rng(args.seed).choice(len(keys), min(args.triplets, len(keys)), replace=False)
    panoptics = [
        triplet_sample(reader.scene(keys[i].scene), keys[i].keyframe, projection,
                       num_scans=int(defaults["accumulate"]["num_scans"]))[1]
        for i in chosen
    ]
    print(f"{args.data} {args.split}: {len(chosen)} of {len(keys)} triplets (seed {args.seed})")
    for size, gaps in sizes:
        resized = [resize_panoptic(p, size) for p in panoptics]
        for gap in gaps:
            shares = np.concatenate([box_coverage(s, i, gap) for s, i in resized])
            print(f"{size[0]} x {size[1]}, mask_gap {gap}: median box coverage {np.median(shares):.3f} "
                  f"({shares.shape[0]} instances)")


if __name__ == "__main__":
    main()
