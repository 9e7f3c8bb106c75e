"""The local pool against Ray at the same parallelism: one split, the oracle and the shipped lite model.

Each configuration runs `lptpipe run --split SPLIT --jobs N` into a fresh work dir, once with the local pool and
once with `--executor ray` (a Ray started by the command, on this machine); the wall times, their ratio and Ray's
overhead per scene are printed. The stage files of the two runs are compared byte for byte.

    python benchmarks/bench_executors.py [--jobs 2] [--keyframes 20] [--split mini_val|mini_train]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _run(args: list[str]) -> float:
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "lptpipe", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"lptpipe {' '.join(args)} failed:\n{done.stderr[-3000:]}")
    return time.perf_counter() - start


def _digests(work: Path) -> dict[str, str]:
    files = sorted(work.rglob("*.parquet"))
    return {str(p.relative_to(work)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--keyframes", type=int, default=20)
    parser.add_argument("--split", choices=("mini_val", "mini_train"), default="mini_val",
                        help="mini_val: 2 scenes; mini_train: 8 (Ray's start spread over more scenes)")
    args = parser.parse_args()
    from lptpipe.data.synth import make_dataset

    with tempfile.TemporaryDirectory() as tmp:
        root = make_dataset(Path(tmp) / "nuscenes", version="v1.0-mini", seed=0, keyframes=args.keyframes,
                            traffic="normal")
        from lptpipe.config_files import official_splits

        scenes = len(official_splits()[args.split])
        print(f"{args.split} ({scenes} scenes of {args.keyframes} keyframes), --jobs {args.jobs}, "
              f"{os.cpu_count()} CPU(s)")
        print(f"{'backend':>8} {'local s':>8} {'ray s':>7} {'ratio':>6} {'overhead s/scene':>17} {'same bytes':>10}")
        for backend in ("oracle", "model"):
            walls, digests = {}, {}
            for executor in ("local", "ray"):
                work = Path(tmp) / f"{backend}-{executor}"
                walls[executor] = _run(["run", "--data", str(root), "--version", "v1.0-mini", "--split", args.split,
                                        "--work", str(work), "--backend", backend, "--jobs", str(args.jobs),
                                        "--executor", executor, "--quiet"])
                digests[executor] = _digests(work)
            ratio = walls["ray"] / walls["local"]
            overhead = (walls["ray"] - walls["local"]) / scenes
            print(f"{backend:>8} {walls['local']:>8.1f} {walls['ray']:>7.1f} {ratio:>6.2f} {overhead:>17.2f} "
                  f"{digests['local'] == digests['ray']!s:>10}")


if __name__ == "__main__":
    main()
