"""Milliseconds per triplet of lptpipe's projection and KNN back-projection against the plain references.

    /work/venv/bin/python benchmarks/bench_geometry.py [--repeats 25] [--seed 0] [--height 32] [--k 5] [--block 5]

The inputs are accumulated triplets at the stage defaults of manifests/stages.toml (--height and --k
override two of them): three procedural HDL-32E scans of a street (about 34k points each, 100k in all),
and keyframes 0-2 of a synthetic v1.0-mini scene (lptpipe.data.synth, made in a temporary folder,
merged by lptpipe.geometry.accumulate).
Compile time is excluded (one warm-up call each); ours and the reference alternate run by run (and, for
the projection, a second time in blocks of --block runs: a run that follows the other side's pays for
the memory that side freed, which glibc hands back to the kernel, as page faults, and for the caches it
evicted; in a stage, triplet follows triplet); every output is checked to be identical to the other
side's, and the table gives the median and the fastest of the warm runs in CPU time of this process
(time.process_time: user and system, page faults included), which other processes on a shared machine
disturb far less than wall time. Both sides run on one thread by default (lptpipe's kernels are serial;
--torch-threads changes the reference's, whose CPU time then adds up over its threads).
KNN is timed on two label images: the ground truth of each pixel's point, whose uniform segments let
lptpipe skip the neighbour search for most points, and the same with 30 % of the pixels relabelled at
random, where almost no window is uniform (close to lptpipe's worst case).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

# The references are the ones tests/geometry/test_geometry_projection.py and test_geometry_knn.py
# compare against.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "geometry"))

import numba
import numpy as np
import reference_geometry as ref
import torch
from machine import cpu_name

from lptpipe.config_files import load_config_file
from lptpipe.geometry.knn import knn_vote
from lptpipe.geometry.projection import ProjectionParams, project_pixels, project_points


def _timed(f: Callable[[], object]) -> tuple[object, float]:
    t0 = time.process_time_ns()
    out = f()
    return out, (time.process_time_ns() - t0) / 1e6


def _time_pair(ours: Callable[[], object], theirs: Callable[[], object], check: Callable[[object, object], None],
               repeats: int, block: int = 1) -> tuple[list[float], list[float]]:
    """CPU milliseconds of `repeats` warm runs of each, in alternating blocks of `block` runs (1: each run
    follows one of the other side, whose freed memory and cache traffic it inherits; more: most runs
    follow one of their own, as in a stage that projects triplet after triplet). Every run's output is
    checked against the other side's warm-up output (both are deterministic) and then dropped, so that no
    run holds memory a later one would have reused."""
    our_first, their_first = ours(), theirs()  # warm-up: numba compilation, caches
    check(our_first, their_first)
    ours_ms, theirs_ms = [], []
    while len(ours_ms) < repeats:
        runs = min(block, repeats - len(ours_ms))
        for _ in range(runs):
            out, ms = _timed(ours)
            check(out, their_first)
            ours_ms.append(ms)
        for _ in range(runs):
            out, ms = _timed(theirs)
            check(our_first, out)
            theirs_ms.append(ms)
        del out
    return ours_ms, theirs_ms


def _check_projection(ours, theirs) -> None:
    for name, value in theirs.items():
        if not hasattr(ours, name) and name == "pixel_point":
            continue  # the stage's path does not return the table: its kept flags are checked instead
        got = getattr(ours, name)
        if got.dtype != value.dtype or not np.array_equal(got, value):
            raise AssertionError(f"projection output {name} differs from the reference")


def _check_labels(ours, theirs) -> None:
    if ours.dtype != theirs.dtype or not np.array_equal(ours, theirs):
        raise AssertionError(f"KNN labels differ from the reference at {np.count_nonzero(ours != theirs)} points")


def _synthetic_input(seed: int) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """Keyframes 0-2 of the first scene of a one-scene synthetic v1.0-mini dataset, merged by accumulate."""
    from lptpipe.data.nuscenes import NuScenesReader
    from lptpipe.data.synth import make_dataset

    with tempfile.TemporaryDirectory(prefix="bench-geometry-") as tmp:
        os.environ.setdefault("LPTPIPE_CACHE", os.path.join(tmp, "cache"))
        root = make_dataset(Path(tmp) / "nuscenes", version="v1.0-mini", seed=seed, scenes=1, keyframes=3)
        reader = NuScenesReader(root, "v1.0-mini")
        name = reader.scene_names[0]
        points, valid, labels, _ = ref.synthetic_triplet(reader, name, keyframe=2)
    return f"synthetic {name}", points, valid, labels


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=25, help="warm runs of each (default 25)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the clouds (default 0)")
    parser.add_argument("--height", type=int, default=None, help="image rows instead of the [project] default")
    parser.add_argument("--k", type=int, default=None, help="KNN k instead of the [backproject] default")
    parser.add_argument("--block", type=int, default=5,
                        help="runs per block in the projection's second timing (default 5; see _time_pair)")
    parser.add_argument("--torch-threads", type=int, default=1,
                        help="threads of the torch reference (default 1, like lptpipe's serial numba kernels)")
    args = parser.parse_args()
    torch.set_num_threads(args.torch_threads)

    stages = load_config_file("stages.toml")
    project_section = dict(stages["project"])
    knn_params = dict(stages["backproject"])
    if args.height is not None:
        project_section["height"] = args.height
    if args.k is not None:
        knn_params["k"] = args.k
    params = ProjectionParams.from_mapping(project_section)
    procedural_points, procedural_labels = ref.procedural_triplet(args.seed)
    sources = [("procedural street", procedural_points, np.ones(procedural_points.shape[0], bool), procedural_labels)]
    sources.append(_synthetic_input(args.seed))

    print(f"machine: {cpu_name()}, {os.cpu_count()} cores; numpy {np.__version__}, numba {numba.__version__}, "
          f"torch {torch.__version__} ({torch.get_num_threads()} threads)")
    print(f"image {params.height} x {params.width}; KNN window {knn_params['window']}, k {knn_params['k']}, "
          f"cutoff {knn_params['cutoff']}, sigma {knn_params['sigma']}; {args.repeats} warm runs each, "
          "CPU time; all outputs identical")
    header = f"{'input':<26} {'step':<28} {'ours ms':>16} {'reference ms':>18} {'ratio':>7} {'(min)':>7}"
    print(header)
    print("-" * len(header))
    for source, points, valid, labels in sources:
        projection = project_points(points, valid, params)
        pixel_labels = np.where(projection.mask, labels[np.maximum(projection.pixel_point, 0)], 0).astype(np.int32)
        rng = np.random.default_rng(args.seed)
        noisy_labels = pixel_labels.copy()
        relabel = rng.random(noisy_labels.shape) < 0.3
        noisy_labels[relabel] = rng.integers(0, int(labels.max()) + 1, size=int(relabel.sum()))
        print(f"{source}: {points.shape[0]} points, {int(valid.sum())} valid, {int(projection.mask.sum())} pixels "
              f"filled, {int(labels.max()) + 1} panoptic ids")
        rows = []
        steps = (
            ("projection + image", project_points, ref.reference_project),
            ("projection (stage)", project_pixels, ref.reference_project_pixels),
        )
        for block, mode in ((1, "alt."), (args.block, f"x{args.block}")):
            for name, ours, theirs in steps:
                ours_ms, theirs_ms = _time_pair(
                    lambda points=points, valid=valid, ours=ours: ours(points, valid, params),
                    lambda points=points, valid=valid, theirs=theirs: theirs(
                        points, valid, params.height, params.width, params.fov_up_deg, params.fov_down_deg
                    ),
                    _check_projection,
                    args.repeats,
                    block,
                )
                rows.append((f"{name}, {mode}", ours_ms, theirs_ms))
        for name, label_img in (("KNN, true labels", pixel_labels), ("KNN, 30% relabelled", noisy_labels)):
            inputs = (projection.image[0], label_img, projection.rows, projection.cols, projection.ranges)
            ours_ms, theirs_ms = _time_pair(
                lambda inputs=inputs: knn_vote(*inputs, **knn_params),
                lambda inputs=inputs: ref.reference_knn_vote(*inputs, **knn_params),
                _check_labels,
                args.repeats,
            )
            rows.append((name, ours_ms, theirs_ms))
        for name, ours_ms, theirs_ms in rows:
            ours_median, theirs_median = statistics.median(ours_ms), statistics.median(theirs_ms)
            print(f"{source:<26} {name:<28} {ours_median:>7.2f} (min {min(ours_ms):5.2f}) {theirs_median:>8.2f} "
                  f"(min {min(theirs_ms):6.2f}) {theirs_median / ours_median:>6.1f}x "
                  f"{min(theirs_ms) / min(ours_ms):>6.1f}x")
    print("(median of the warm runs, fastest in brackets; ratio = reference median / ours median, and the same\n"
          " for the fastest runs, the least disturbed by other processes; alt.: ours and the reference alternate\n"
          f" run by run, x{args.block}: in blocks of {args.block} runs, most runs following one of their own)")


if __name__ == "__main__":
    main()
