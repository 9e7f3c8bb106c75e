"""Seconds to make synthetic Panoptic nuScenes datasets, and what they contain.

    /work/venv/bin/python benchmarks/bench_synth.py [--seed 0] [--sweeps]

Runs, each in a fresh temporary folder and timed end to end (planning, ray casting, labels, files):
  fixture    v1.0-mini, 10 scenes x 5 keyframes (what tests/conftest.py's mini_root makes)
  scene-40   v1.0-mini, 1 scene x 40 keyframes, keyframes only (a real scene's length)
  sweeps-40  the same with the 9 sweeps between keyframes (391 scans), only with --sweeps
numba compilation is excluded: a one-keyframe warm-up dataset is made first (its time is printed too;
with a warm numba cache it is short). Wall-clock and CPU seconds are both given: on a shared machine
the CPU time is the steadier figure. Then, over the fixture dataset: points per scan, points per
thing instance (per annotation and at each object's best keyframe), and the class frequencies; the
first two also for the 40-keyframe scene.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
from machine import cpu_name

from lptpipe.data.synth import make_dataset
from lptpipe.taxonomy import load_taxonomy


def _timed(root: Path, **kwargs) -> tuple[float, float]:
    """Wall-clock and CPU seconds (the CPU time hardly changes when other processes share the cores)."""
    t0, c0 = time.perf_counter(), time.process_time()
    make_dataset(root, **kwargs)
    return time.perf_counter() - t0, time.process_time() - c0


def _stats(root: Path, title: str, tables: bool = True, version: str = "v1.0-mini") -> None:
    def table(name: str) -> list[dict]:
        return json.loads((root / version / f"{name}.json").read_text())

    taxonomy = load_taxonomy()
    points, classes = [], np.zeros(32, np.int64)
    for rec in table("lidarseg"):
        labels = np.fromfile(root / rec["filename"], dtype=np.uint8)
        points.append(labels.size)
        classes += np.bincount(labels, minlength=32)
    points = np.array(points)
    print(f"\n{title}")
    print(
        f"points per keyframe scan: mean {points.mean():.0f}, min {points.min()}, max {points.max()} "
        f"({points.size} scans; 32 x 1084 = 34,688 rays)"
    )

    category = {c["token"]: c["name"] for c in table("category")}
    cat_of = {i["token"]: category[i["category_token"]] for i in table("instance")}
    anns = table("sample_annotation")
    per_ann = np.array([a["num_lidar_pts"] for a in anns])
    peak: dict[str, int] = defaultdict(int)
    for a in anns:
        peak[a["instance_token"]] = max(peak[a["instance_token"]], a["num_lidar_pts"])
    per_obj = np.array(list(peak.values()))
    q = (5, 25, 50, 75, 95)
    print(f"annotations per keyframe: {len(anns) / points.size:.1f}; objects: {per_obj.size}")
    print(
        f"points per annotation  p{q}: {np.percentile(per_ann, q).round(0).astype(int).tolist()}, "
        f"> 15: {np.mean(per_ann > 15):.0%}, 0: {np.mean(per_ann == 0):.0%}"
    )
    print(
        f"points per object (best keyframe) p{q}: {np.percentile(per_obj, q).round(0).astype(int).tolist()}, "
        f"> 15: {np.mean(per_obj > 15):.0%}"
    )
    if not tables:
        return
    by_class: dict[str, list[int]] = defaultdict(list)
    for tok, n in peak.items():
        by_class[cat_of[tok]].append(n)
    print("\n| category | objects | median points (best keyframe) | > 15 points |")
    print("|---|---:|---:|---:|")
    for name in sorted(by_class, key=lambda n: -len(by_class[n])):
        v = np.array(by_class[name])
        print(f"| {name} | {v.size} | {np.median(v):.0f} | {np.mean(v > 15):.0%} |")

    challenge = Counter()
    for i, n in enumerate(classes):
        challenge[taxonomy.challenge_names[taxonomy.general_to_challenge[i]]] += int(n)
    total = classes.sum()
    print("\n| general class | share of points |")
    print("|---|---:|")
    for i in np.argsort(-classes):
        if classes[i]:
            print(f"| {taxonomy.general_names[i]} | {100 * classes[i] / total:.2f} % |")
    print("\n| challenge class | share of points |")
    print("|---|---:|")
    for name, n in challenge.most_common():
        print(f"| {name} | {100 * n / total:.2f} % |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sweeps", action="store_true", help="also time a 40-keyframe scene with sweeps")
    args = parser.parse_args()
    print(f"machine: {cpu_name()}, {os.cpu_count()} cores, numpy {np.__version__}; one process, one thread")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        warm, _ = _timed(tmp / "warmup", scenes=1, keyframes=1, seed=args.seed)
        print(f"warm-up (numba compile or cache load, 1 scene x 1 keyframe): {warm:.1f} s")
        rows = [
            ("fixture", "v1.0-mini, 10 scenes x 5 keyframes", dict(keyframes=5)),
            ("scene-40", "v1.0-mini, 1 scene x 40 keyframes", dict(scenes=1, keyframes=40)),
        ]
        if args.sweeps:
            rows.append(
                (
                    "sweeps-40",
                    "v1.0-mini, 1 scene x 40 keyframes + sweeps (391 scans)",
                    dict(scenes=1, keyframes=40, sweeps=True),
                )
            )
        print("\n| run | dataset | wall s | CPU s |")
        print("|---|---|---:|---:|")
        for name, what, kw in rows:
            wall, cpu = _timed(tmp / name, seed=args.seed, **kw)
            print(f"| {name} | {what} | {wall:.2f} | {cpu:.2f} |")
        _stats(tmp / "fixture", "fixture (10 x 5 keyframes)")
        _stats(tmp / "scene-40", "scene-40 (1 x 40 keyframes)", tables=False)


if __name__ == "__main__":
    main()
