"""A model to ship must load and run on the CPU and be at most 20 MB (issue 6): prints its size, parameters and
input normalisation, exits 1 otherwise. With --log, also the loss of a run's log.jsonl, first 100 -> last 100.

    python experiments/check_model.py MODEL.safetensors [--log RUN/log.jsonl]

Used by experiments/train_default.sh before it installs a model and by experiments/gpu_fetch.sh on what a GPU
machine brought back.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from lptpipe.model.checkpoint import load_checkpoint

SHIPPED_LIMIT = 20 * 1024 * 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("--log", type=Path)
    args = parser.parse_args()
    size = args.model.stat().st_size
    model = load_checkpoint(args.model, device="cpu")
    with torch.no_grad():
        model(torch.zeros(1, 5, *model.config.input_size))
    print(f"{args.model}: {size / 1e6:.2f} MB, {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters, "
          f"runs on the CPU; normalisation {model.normalisation.to_dict()}")
    if args.log is not None and args.log.is_file():
        entries = [json.loads(line) for line in args.log.read_text().splitlines() if line.strip()]
        if entries:
            def mean(part: list[dict]) -> float:
                return sum(e["loss"] for e in part) / len(part)

            print(f"{len(entries)} iterations, {sum(e['time'] for e in entries) / 3600:.2f} h of step time, loss "
                  f"{mean(entries[:100]):.3f} (first 100) -> {mean(entries[-100:]):.3f} (last 100)")
    if size > SHIPPED_LIMIT:
        raise SystemExit(f"{args.model}: {size} bytes, over the 20 MB limit of the shipped model")


if __name__ == "__main__":
    main()
