"""Distributed training: steps per second of 1 and N processes, and how long each step waits for its data.

On the CPU (the default): efficientlpt-lite on a synthetic mini set, the same global batch trained by one process and
by `lptpipe train --nproc N` (gloo), each for --iters iterations; the figures come from the runs' log.jsonl (the
first iteration, which pays for start-up, left out), and the ratio is N processes against one.

With --device cuda: efficientlpt-b5 at 256 x 4096 in this process, peak GPU memory and steps per second of
micro-batches of 1 and 2, fp32 and bf16 (one GPU; a micro-batch is what each GPU of a run holds).

    python benchmarks/bench_distributed.py [--nproc 2] [--iters 6] [--workers 1]
    python benchmarks/bench_distributed.py --device cuda --iters 10
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _run(args: list[str], env: dict[str, str]) -> float:
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "lptpipe", *args], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"lptpipe {' '.join(args)} failed:\n{done.stderr[-3000:]}")
    return time.perf_counter() - start


def _steady(log: Path) -> tuple[float, float]:
    """(steps per second, mean data wait in s) over the logged iterations after the first."""
    entries = [json.loads(line) for line in log.read_text().splitlines()][1:]
    return 1.0 / statistics.mean(e["time"] for e in entries), statistics.mean(e["data_wait"] for e in entries)


def bench_cpu(nproc: int, iters: int, workers: int, batch: int) -> None:
    from lptpipe.data.synth import make_dataset

    with tempfile.TemporaryDirectory() as tmp:
        root = make_dataset(Path(tmp) / "nuscenes", version="v1.0-mini", seed=0, keyframes=8, traffic="normal")
        common = ["train", "--data", str(root), "--version", "v1.0-mini", "--split", "mini_train", "--config",
                  "efficientlpt-lite", "--iters", str(iters), "--batch-size", str(batch), "--checkpoint-every",
                  str(iters), "--device", "cpu", "--workers", str(workers), "--set",
                  "training.normalisation_samples=2", "--quiet"]
        env = {**os.environ, "GLOO_SOCKET_IFNAME": "lo"}
        rows = []
        for processes in (1, nproc):
            out = Path(tmp) / f"run-{processes}"
            extra = [] if processes == 1 else ["--nproc", str(processes)]
            wall = _run([*common, "--out", str(out), *extra], env)
            rate, wait = _steady(out / "log.jsonl")
            rows.append((processes, rate, wait, wall))
        print(f"efficientlpt-lite 64 x 1024, batch {batch}, {iters} iterations, --workers {workers}, "
              f"{os.cpu_count()} CPU(s)")
        print(f"{'processes':>9} {'steps/s':>8} {'data wait s/step':>17} {'wall s':>7}")
        for processes, rate, wait, wall in rows:
            print(f"{processes:>9} {rate:>8.3f} {wait:>17.3f} {wall:>7.1f}")
        print(f"ratio {nproc} processes / 1: {rows[1][1] / rows[0][1]:.2f} x the steps per second")


def bench_cuda(iters: int) -> None:
    import dataclasses

    import torch

    from lptpipe.data.synth import make_dataset
    from lptpipe.training.loop import run_training
    from lptpipe.training.resolve import TrainOptions, resolve

    with tempfile.TemporaryDirectory() as tmp:
        root = make_dataset(Path(tmp) / "nuscenes", version="v1.0-mini", seed=0, keyframes=8, traffic="normal")
        print(f"efficientlpt-b5 256 x 4096 on {torch.cuda.get_device_name()}, {iters} iterations")
        print(f"{'micro-batch':>11} {'amp':>5} {'steps/s':>8} {'peak GiB':>9}")
        for micro in (1, 2):
            for amp in ("none", "bf16"):
                options = TrainOptions(
                    out=Path(tmp) / f"b5-{micro}-{amp}", data=root, version="v1.0-mini", split="mini_train",
                    config="efficientlpt-b5", iters=iters, batch_size=micro, device="cuda", checkpoint_every=iters,
                    overrides=("training.normalisation_samples=2", f"training.amp={amp}"), progress=False,
                )
                setup, _ = resolve(options, echo=lambda _m: None)
                torch.cuda.reset_peak_memory_stats()
                outcome = run_training(dataclasses.replace(setup), resume=False)
                rate = 1.0 / statistics.mean(e["time"] for e in outcome.entries[1:])
                peak = torch.cuda.max_memory_allocated() / 2**30
                print(f"{micro:>11} {amp:>5} {rate:>8.3f} {peak:>9.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--nproc", type=int, default=2)
    parser.add_argument("--iters", type=int, default=6)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=2)
    args = parser.parse_args()
    if args.device == "cuda":
        bench_cuda(args.iters)
    else:
        bench_cpu(args.nproc, args.iters, args.workers, args.batch_size)


if __name__ == "__main__":
    main()
