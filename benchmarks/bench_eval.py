"""Evaluator speed: the official nuscenes-devkit scorer against lptpipe's, on the same submission.

A synthetic v1.0-mini dataset (mini_val scenes, 40 keyframes each) is generated into a temp dir,
and a tracking submission is made from its ground truth with seeded perturbations (class noise,
split / merged instances, ID switches, a lost track, a void keyframe). Both scorers score it as
task tracking, and two times are compared:

1. tables loaded -> metrics computed, in this process: NuScenesPanopticEval(...).evaluate() after
   NuScenes(...) against lptpipe.evaluation.evaluate(...) after NuScenesReader(...);
2. the whole process: `python -m nuscenes.eval.panoptic.evaluate ...` against `lptpipe eval ...`
   (which also validates the whole submission first), each as a subprocess.

The metrics of both are checked to agree to 1e-9 before anything is timed. Prints a table with both
ratios. Run: python benchmarks/bench_eval.py [--keyframes 40] [--repeat 3] [--split mini_val]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.data.synth import make_dataset
from lptpipe.evaluation import SubmissionFolder, evaluate
from lptpipe.taxonomy import load_taxonomy


def make_submission(reader: NuScenesReader, split: str, results: Path, seed: int) -> int:
    """A tracking submission from the ground truth, perturbed; returns the number of keyframes."""
    tax = load_taxonomy()
    rng = np.random.default_rng(seed)
    folder = results / "panoptic" / split
    folder.mkdir(parents=True)
    frames = 0
    for name in reader.split_scene_names(split):
        keyframes = reader.scene(name).keyframes
        void_frame = int(rng.integers(1, len(keyframes)))
        switched: dict[int, int] = {}
        for t, scan in enumerate(keyframes):
            pred = tax.general_label_to_challenge_label(scan.load_panoptic()).astype(np.int64)
            cls = pred // 1000
            for lab in np.unique(pred[(cls >= 1) & (cls <= 10)]):
                lab = int(lab)
                if lab not in switched:
                    switched[lab] = int(rng.integers(1, 4 * len(keyframes)))  # most never switch
                idx = np.flatnonzero(pred == lab)
                if t >= switched[lab]:
                    pred[idx] = lab + 500
                if lab % 5 == 0:  # split off a share under a fresh id
                    pred[idx[: idx.shape[0] // 3]] = lab + 300
            noise = rng.random(pred.shape[0]) < 0.03
            pred[noise] = rng.integers(11, 17, size=int(noise.sum())) * 1000
            if t == void_frame:
                pred[:] = 0
            np.savez_compressed(folder / f"{scan.token}_panoptic.npz", data=pred.astype(np.uint16))
            frames += 1
    (results / split).mkdir(parents=True)
    meta = {"task": "tracking", "use_camera": False, "use_lidar": True, "use_radar": False,
            "use_map": False, "use_external": False}
    (results / split / "submission.json").write_text(json.dumps({"meta": meta}))
    return frames


def _max_difference(ours: dict, theirs: dict) -> float:
    worst = 0.0
    for k, b in theirs.items():
        a = ours[k]
        if isinstance(b, dict):
            worst = max(worst, _max_difference(a, b))
        elif not (math.isnan(a) and math.isnan(b)):
            worst = max(worst, abs(a - b))
    return worst


def in_process(dataroot: Path, version: str, split: str, results: Path, out: Path, repeat: int) -> tuple[float, float]:
    from nuscenes.eval.panoptic.evaluate import NuScenesPanopticEval
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    reader = NuScenesReader(dataroot, version)
    devkit_times, ours_times = [], []
    for i in range(repeat):
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            NuScenesPanopticEval(nusc, results_folder=str(results), eval_set=split, task="tracking",
                                 min_inst_points=15, out_dir=str(out / f"devkit{i}")).evaluate()
        devkit_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ours = evaluate(reader, split, SubmissionFolder(results, split), task="tracking", min_inst_points=15)
        ours_times.append(time.perf_counter() - t0)
    theirs = json.loads((out / "devkit0" / "tracking-result.json").read_text())
    diff = _max_difference(json.loads(json.dumps(ours)), theirs)
    if diff > 1e-9:
        sys.exit(f"the two scorers disagree by {diff}; not timing")
    print(f"metrics agree: largest difference {diff:.3g} over every number of tracking-result.json")
    return float(np.median(devkit_times)), float(np.median(ours_times))


def whole_process(dataroot: Path, version: str, split: str, results: Path, out: Path, repeat: int,
                  env: dict[str, str]) -> tuple[float, float]:
    devkit = [sys.executable, "-m", "nuscenes.eval.panoptic.evaluate", "--result_path", str(results),
              "--eval_set", split, "--task", "tracking", "--dataroot", str(dataroot), "--version", version,
              "--min_inst_points", "15", "--out_dir", str(out / "devkit-cli")]
    lptpipe = shutil.which("lptpipe", path=str(Path(sys.executable).parent)) or "lptpipe"
    ours = [lptpipe, "eval", "--data", str(dataroot), "--version", version, "--split", split,
            "--results", str(results), "--out", str(out / "lptpipe-cli" / "metrics.json"), "--no-progress"]

    def timed(cmd: list[str]) -> float:
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        return time.perf_counter() - t0

    timed(ours)  # builds lptpipe's table index cache once, as any first use on a machine does
    devkit_times, ours_times = [], []
    for _ in range(repeat):
        devkit_times.append(timed(devkit))
        ours_times.append(timed(ours))
    return float(np.median(devkit_times)), float(np.median(ours_times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", default="mini_val", choices=["mini_val", "mini_train"])
    parser.add_argument("--keyframes", type=int, default=40)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", type=Path, default=None, help="Build in this folder and keep it.")
    args = parser.parse_args()

    base = args.keep or Path(tempfile.mkdtemp(prefix="bench_eval_"))
    env = dict(os.environ, LPTPIPE_CACHE=str(base / "cache"))
    os.environ["LPTPIPE_CACHE"] = env["LPTPIPE_CACHE"]
    try:
        t0 = time.perf_counter()
        # All ten mini scenes: the scene count of make_dataset takes them in name order, and mini_val's
        # scene-0916 is the seventh.
        dataroot = Path(make_dataset(base / "data", version="v1.0-mini", seed=args.seed, keyframes=args.keyframes))
        reader = NuScenesReader(dataroot, "v1.0-mini")
        frames = make_submission(reader, args.split, base / "results", args.seed)
        points = np.mean([s.load_panoptic().shape[0] for n in reader.split_scene_names(args.split)
                          for s in reader.scene(n).keyframes[:3]])
        print(f"dataset and submission ready in {time.perf_counter() - t0:.0f} s: {args.split}, {frames} keyframes, "
              f"~{points:.0f} points per keyframe")

        d1, o1 = in_process(dataroot, "v1.0-mini", args.split, base / "results", base / "out", args.repeat)
        d2, o2 = whole_process(dataroot, "v1.0-mini", args.split, base / "results", base / "out", args.repeat, env)
        print()
        print(f"task tracking, {frames} keyframes, median of {args.repeat} runs, {os.cpu_count()} CPU cores")
        print(f"{'':38}{'devkit':>10}{'lptpipe':>10}{'ratio':>8}")
        print(f"{'tables loaded -> metrics computed (s)':38}{d1:10.2f}{o1:10.2f}{d1 / o1:7.1f}x")
        print(f"{'  per keyframe (ms)':38}{1000 * d1 / frames:10.1f}{1000 * o1 / frames:10.1f}")
        print(f"{'whole process (s)':38}{d2:10.2f}{o2:10.2f}{d2 / o2:7.1f}x")
    finally:
        if args.keep is None:
            shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
