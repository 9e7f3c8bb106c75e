"""Where a checkpoint loses thing instances: proposal, detection, class, score, the fusion's overlap filter, its mask.

Each keyframe's triplet is built as training builds it (lptpipe.training.sample.triplet_sample, the [project]
defaults), the ground truth shrunk to the network's input size as its training targets are, and the network's
detections and fusion are read apart (the dense part, the RPN and the cascade run one by one as
EfficientLPT.detect runs them, then EfficientLPT.fusion_result); thing_recall_counts.py beside this script
says what each column counts.

    python experiments/thing_recall.py --data D [--version v1.0-mini] [--split mini_val] [--checkpoint C]
        [--every 4] [--min-pixels 8] [--range-gate 0.5 [--fill-width 1.5]] [--flip-test] [--json out.json]

With --flip-test the detections and semantic logits are those of the flip test (infer.flip_test); the
proposals counted are the image's own.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from thing_recall_counts import COUNTS, ThingRecall

from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.geometry.projection import ProjectionParams
from lptpipe.inference.model_backend import resolve_checkpoint
from lptpipe.model.checkpoint import load_checkpoint
from lptpipe.model.flip_inference import flip_range_image
from lptpipe.model.mask_redraw import input_ranges
from lptpipe.model.preprocess import prepare_image, resize_panoptic
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.taxonomy import load_taxonomy
from lptpipe.training.sample import triplet_sample


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--version", default="v1.0-mini")
    parser.add_argument("--split", default="mini_val")
    parser.add_argument("--checkpoint", default=None, help="default: the shipped model")
    parser.add_argument("--every", type=int, default=1, help="every n-th keyframe of each scene")
    parser.add_argument("--min-pixels", type=int, default=8, help="instances smaller at the input size are skipped")
    parser.add_argument("--range-gate", type=float, default=0.0,
                        help="the fusion's range gate in metres, as infer.range_gate (0: off)")
    parser.add_argument("--fill-width", type=float, default=1.5, help="as infer.range_gate_fill_width")
    parser.add_argument("--flip-test", action="store_true", help="the mirror test, as infer.flip_test")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    checkpoint = resolve_checkpoint(args.checkpoint)
    model = load_checkpoint(checkpoint, device="cpu").eval()
    model.fusion.range_gate = args.range_gate
    model.fusion.range_gate_fill_width = args.fill_width
    reader = NuScenesReader(args.data, args.version)
    projection = ProjectionParams.from_mapping(load_stage_defaults()["project"])
    recall = ThingRecall(min_pixels=args.min_pixels, mask_thresh=model.fusion.mask_thresh,
                         range_gate=args.range_gate, fill_width=args.fill_width)
    triplets = 0
    for name in reader.split_scene_names(args.split):
        scene = reader.scene(name)
        for t in range(0, len(scene.keyframes), args.every):
            image, panoptic = triplet_sample(scene, t, projection)
            semantic, instance = resize_panoptic(panoptic, model.input_size)
            batch = prepare_image(image, model.normalisation, model.input_size)[None]
            with torch.no_grad():
                # EfficientLPT.detect's steps, taken one by one to keep the RPN's proposals for counting.
                dense = model.dense(batch)
                proposals, _ = model.rpn(dense.pyramid, tuple(batch.shape[-2:]))
                semantic_logits = dense.semantic_logits
                detection = model.roi_heads(dense.pyramid, proposals, dense.semantic_feature, model.input_size)[0]
                if args.flip_test:
                    # The image's own pass is the one above (its proposals are counted); only the flipped view's is new.
                    flipped = prepare_image(flip_range_image(image), model.normalisation, model.input_size)[None]
                    semantic_logits, (detection,) = model.merge_flipped_views(
                        semantic_logits, [detection], *model.detect(flipped)
                    )
                ranges = input_ranges(image, model.input_size) if args.range_gate > 0 else None
                fused = model.fusion_result(semantic_logits[0], detection, ranges)
            recall.add(semantic, instance, proposals[0], detection, fused, ranges)
            triplets += 1
    result = recall.compute()
    names = load_taxonomy().challenge_names
    print(f"{checkpoint.name} on {args.version} {args.split}: {triplets} triplets, input "
          f"{model.input_size[0]} x {model.input_size[1]}, instances of >= {args.min_pixels} px"
          + (f", range gate {args.range_gate} m (fill below {args.fill_width} m)" if args.range_gate > 0 else "")
          + (", mirror test" if args.flip_test else ""))
    print(f"{'class':<22}" + "".join(f"{c:>11}" for c in COUNTS) + f"{'mask_iou':>10}")
    total = dict.fromkeys(COUNTS, 0)
    for cls, row in result.items():
        for c in COUNTS:
            total[c] += row[c]
        iou = "-" if math.isnan(row["mask_iou"]) else f"{row['mask_iou']:.2f}"
        print(f"{names[cls]:<22}" + "".join(f"{row[c]:>11}" for c in COUNTS) + f"{iou:>10}")
    every_iou = [iou for ious in recall.mask_ious.values() for iou in ious]
    all_iou = f"{np.median(every_iou):.2f}" if every_iou else "-"
    print(f"{'all':<22}" + "".join(f"{total[c]:>11}" for c in COUNTS) + f"{all_iou:>10}")
    for cls, row in result.items():
        if row["mistaken_for"]:
            given = ", ".join(f"{names[c]} {n}" for c, n in row["mistaken_for"].items())
            print(f"{names[cls]} located only as: {given}")
    if args.json is not None:
        classes = {
            names[c]: {**row, "mistaken_for": {names[k]: n for k, n in row["mistaken_for"].items()}}
            for c, row in result.items()
        }
        record = {"checkpoint": str(checkpoint), "triplets": triplets, "range_gate": args.range_gate,
                  "fill_width": args.fill_width, "classes": classes}
        args.json.write_text(json.dumps(record, indent=2, allow_nan=True) + "\n")


if __name__ == "__main__":
    main()
