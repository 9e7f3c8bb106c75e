"""How many RPN positives each ground-truth thing gets under a model config's anchors and assignment.

The training targets are built exactly as training builds them (lptpipe.training.data.TripletDataset: the
pipeline's triplet, resize_panoptic to the input size, build_target's tight boxes), the anchors by the config's
AnchorGenerator on the feature grid of its input size, and the RPN's MaxIoUMatcher assigns them over all the
instances of an image at once, as in training. Per challenge class: the instances, their median box height and
width in input pixels, the median IoU of their best anchor, and for each positive threshold the mean number of
positive anchors per instance and the share of instances with none (nothing teaches the RPN to propose them).

    python experiments/anchor_coverage.py --data D [--version v1.0-mini] [--split mini_val]
        [--config efficientlpt-lite] [--pos-iou 0.7 0.5] [--every 4] [--min-pixels 0]
"""

from __future__ import annotations

import argparse
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.geometry.projection import ProjectionParams
from lptpipe.model.anchor_utils import AnchorGenerator
from lptpipe.model.box_ops import box_iou
from lptpipe.model.config import load_model_config
from lptpipe.model.matcher import MaxIoUMatcher
from lptpipe.model.preprocess import resize_panoptic
from lptpipe.model.targets import build_target
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.taxonomy import THING_CLASSES, load_taxonomy
from lptpipe.training.sample import triplet_sample


def positives_per_instance(iou: torch.Tensor, matcher: MaxIoUMatcher) -> np.ndarray:
    """(G,) the number of anchors the matcher makes positives of each of G ground truths (iou: (G, N))."""
    assigned = matcher(iou)
    return np.bincount(assigned[assigned >= 0].numpy(), minlength=iou.shape[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--version", default="v1.0-mini")
    parser.add_argument("--split", default="mini_val")
    parser.add_argument("--config", default="efficientlpt-lite", help="a model config name or .toml path")
    parser.add_argument("--pos-iou", type=float, nargs="+", default=None,
                        help="positive thresholds to compare (default: the config's and 0.5)")
    parser.add_argument("--every", type=int, default=4, help="every n-th keyframe of each scene")
    parser.add_argument("--min-pixels", type=int, default=0,
                        help="count only instances of at least this many mask pixels (all of them still compete "
                        "for the anchors, as in training)")
    args = parser.parse_args()
    config = load_model_config(args.config)
    rpn = config.rpn
    thresholds = args.pos_iou or sorted({rpn.pos_iou_thresh, 0.5}, reverse=True)
    matchers = {t: MaxIoUMatcher(t, min(rpn.neg_iou_thresh, t), min(rpn.min_pos_iou, t)) for t in thresholds}
    generator = AnchorGenerator(config.anchors.strides, config.anchors.scales, config.anchors.ratios)
    height, width = config.input_size
    anchors = torch.cat(generator.grid_anchors([(math.ceil(height / s), math.ceil(width / s))
                                                for s in config.anchors.strides]))
    reader = NuScenesReader(args.data, args.version)
    projection = ProjectionParams.from_mapping(load_stage_defaults()["project"])
    rows: dict[int, list[list[float]]] = defaultdict(list)
    images = 0
    for name in reader.split_scene_names(args.split):
        scene = reader.scene(name)
        for t in range(0, len(scene.keyframes), args.every):
            _, panoptic = triplet_sample(scene, t, projection)
            target = build_target(*resize_panoptic(panoptic, config.input_size))
            images += 1
            if target.boxes.shape[0] == 0:
                continue
            iou = box_iou(target.boxes, anchors)
            counts = [positives_per_instance(iou, matchers[t]) for t in thresholds]
            best = iou.max(dim=1).values.numpy()
            sizes = (target.boxes[:, 2:] - target.boxes[:, :2]).numpy()
            pixels = target.masks.flatten(1).sum(dim=1).numpy()
            for k, label in enumerate(target.labels.tolist()):
                if pixels[k] < args.min_pixels:
                    continue
                rows[THING_CLASSES[label]].append([sizes[k, 1], sizes[k, 0], best[k], *(c[k] for c in counts)])
    names = load_taxonomy().challenge_names
    print(f"{config.name} anchors {config.anchors.scales} x {config.anchors.ratios} at {config.input_size[0]} x "
          f"{config.input_size[1]}; RPN negative < {rpn.neg_iou_thresh}, low-quality from {rpn.min_pos_iou}; "
          f"{args.version} {args.split}, {images} triplets, instances of >= {args.min_pixels} px")
    header = f"{'class':<22}{'instances':>10}{'h x w':>9}{'best IoU':>9}"
    header += "".join(f"{f'pos {t}: mean':>14}{'none':>6}" for t in thresholds)
    print(header)

    def line(name: str, a: np.ndarray, size: str) -> str:
        positives = "".join(f"{a[:, 3 + i].mean():>14.1f}{(a[:, 3 + i] == 0).mean():>6.2f}"
                            for i in range(len(thresholds)))
        return f"{name:<22}{len(a):>10}{size:>9}{np.median(a[:, 2]):>9.2f}" + positives

    every = []
    for cls in sorted(rows):
        a = np.array(rows[cls], dtype=np.float64)
        every.append(a)
        print(line(names[cls], a, f"{np.median(a[:, 0]):.0f} x {np.median(a[:, 1]):.0f}"))
    if every:
        print(line("all", np.concatenate(every), ""))


if __name__ == "__main__":
    main()
