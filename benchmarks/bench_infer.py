"""Seconds per triplet of the infer stage, by part, today's code against a baseline commit's, in the same run.

    python benchmarks/bench_infer.py [--keyframes 40] [--triplets N] [--baseline-ref REF | --no-baseline]
        [--batch-size 1] [--jobs-check] [--device cpu|cuda] [--b5]

CPU (the default): a synthetic v1.0-mini world (seed 0, --keyframes per scene) is made in a temporary folder and
accumulated and projected once (mini_val); then the infer stage of scene-0103 runs with the shipped
efficientlpt-lite and its recommended inference settings (the range gate and the fusion overlap of
benchmarks/RESULTS.md, given explicitly so that the baseline uses them too), once with this checkout's code and
once with the code of --baseline-ref (extracted with `git archive`, default the last commit before issue 35), each
in a fresh child process with the same torch threads. Per part: dense (backbone, FPN, semantic head), RPN,
cascade, fusion, and the rest of the stage (reading, preparing and writing, where the prefetch does not hide it);
the labels of the two are compared pixel for pixel. --jobs-check: `lptpipe run` of the two scenes with --jobs 1
and --jobs 2 (automatic threads), wall time of each.

efficientlpt-b5 (--device cuda; --b5 runs the same on the CPU, batch 1, fp32): 256 x 4096, randomly initialised
(its BatchNorm statistics set from the first triplet, as bench_model.py does, so that it proposes boxes), batch 1
and 4, fp32 and bf16 autocast: triplets per second and peak GPU memory, through the infer backend (preparation
and post-processing included).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import cpu_name

ROOT = Path(__file__).resolve().parent.parent
# The last commit before issue 35's changes to the detection path.
BASELINE_REF = "30b71f4"
SCENE = "scene-0103"
CHILD_FLAG = "--child"


def _import_tree(tree: Path | None) -> None:
    """Make `tree` (an extracted lptpipe checkout) the lptpipe this process imports, stages and manifests under
    their installed names; None keeps the installed one."""
    if tree is None:
        return
    import importlib

    sys.path.insert(0, str(tree))
    for module in [m for m in sys.modules if m.split(".")[0] in ("lptpipe", "lptpipe_stages", "lptpipe_manifests")]:
        del sys.modules[module]
    for installed, folder in (("lptpipe_manifests", "manifests"), ("lptpipe_stages", "stages")):
        spec = importlib.util.spec_from_file_location(installed, tree / folder / "__init__.py",
                                                      submodule_search_locations=[str(tree / folder)])
        module = importlib.util.module_from_spec(spec)
        sys.modules[installed] = module
        spec.loader.exec_module(module)


def _child_cpu(tree: Path | None, work: Path, data: Path, triplets: int, batch_size: int, threads: int) -> dict:
    _import_tree(tree)
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    import lptpipe
    import lptpipe_stages.infer as infer
    from lptpipe.model.dense import EfficientLPTDense
    from lptpipe.model.efficientlpt import EfficientLPT
    from lptpipe.model.htc import HybridTaskCascade
    from lptpipe.model.rpn import RegionProposalNetwork
    from lptpipe.pipeline.parquet_io import RowGroupReader, column_numpy
    from lptpipe.pipeline.stage import StageContext
    from lptpipe_stages.resources import PipelineResources

    parts = {"dense": 0.0, "rpn": 0.0, "cascade": 0.0, "fusion": 0.0}

    def timed(cls, name: str, part: str) -> None:
        original = getattr(cls, name)

        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                parts[part] += time.perf_counter() - start

        setattr(cls, name, wrapper)

    timed(EfficientLPTDense, "forward", "dense")
    timed(RegionProposalNetwork, "forward", "rpn")
    timed(HybridTaskCascade, "forward", "cascade")
    timed(EfficientLPT, "panoptic_prediction", "fusion")

    scene_dir = work / SCENE
    upstream = {name: scene_dir / f"{name}.parquet" for name in ("accumulate", "project")}
    # The shipped model's recommended inference settings, given explicitly so that both trees use them.
    params = {"backend": "model", "batch_size": batch_size, "range_gate": 0.5, "fusion_overlap_thresh": [0.3]}
    resources = PipelineResources(str(data), "v1.0-mini")
    results = {}
    for run in ("warm-up", "timed"):
        output = Path(tempfile.mkdtemp()) / "infer.parquet"
        ctx = StageContext(SCENE, scene_dir, params, upstream, (), output, resources, lambda items, **_: items)
        _limit_triplets(infer, triplets)
        for part in parts:
            parts[part] = 0.0
        start = time.perf_counter()
        infer.run(ctx)
        total = time.perf_counter() - start
        results[run] = (total, dict(parts), output)
    total, timed_parts, output = results["timed"]
    labels = []
    with RowGroupReader(output, infer.SCHEMA) as reader:
        for t in range(reader.num_row_groups):
            group = reader.read_row_group(t)
            labels.append(np.stack([column_numpy(group, "semantic").astype(np.int64),
                                    column_numpy(group, "instance").astype(np.int64)]))
    np.save(output.parent / "labels.npy", np.stack(labels))
    rest = total - sum(timed_parts.values())
    return {
        "code": "baseline" if tree is not None else "current",
        "lptpipe": str(Path(lptpipe.__file__).parent),
        "triplets": len(labels),
        "seconds_per_triplet": total / len(labels),
        "parts_ms": {**{k: 1000 * v / len(labels) for k, v in timed_parts.items()}, "io_and_rest": 1000 * rest
                     / len(labels)},
        "labels": str(output.parent / "labels.npy"),
        "threads": torch.get_num_threads(),
    }


def _limit_triplets(infer, triplets: int) -> None:
    """The stage's triplet reader cut to the first `triplets` (both trees' _triplets yield in order)."""
    original = getattr(infer, "_all_triplets", None) or infer._triplets
    infer._all_triplets = original

    def first(ctx, needs_gt):
        for item in original(ctx, needs_gt):
            if item.triplet >= triplets:
                return
            yield item

    infer._triplets = first


def _child_b5(device: str, batch_sizes: list[int], repeats: int, data: Path, work: Path) -> list[dict]:
    import torch

    import lptpipe_stages.infer as infer
    from lptpipe.inference.model_backend import ModelBackend
    from lptpipe.model.config import load_model_config
    from lptpipe.model.efficientlpt import build_efficientlpt
    from lptpipe.model.normalisation import normalisation_from_images
    from lptpipe.model.preprocess import prepare_image
    from lptpipe.pipeline.stage import StageContext
    from lptpipe_stages.resources import PipelineResources

    scene_dir = work / SCENE
    upstream = {name: scene_dir / f"{name}.parquet" for name in ("accumulate", "project")}
    resources = PipelineResources(str(data), "v1.0-mini")
    ctx = StageContext(SCENE, scene_dir, {}, upstream, (), scene_dir / "unused.parquet", resources,
                       lambda items, **_: items)
    items = [item for item, _ in zip(infer._triplets(ctx, False), range(max(batch_sizes) * 2), strict=False)]
    config = load_model_config("efficientlpt-b5")
    normalisation = normalisation_from_images([item.image for item in items])
    torch.manual_seed(0)
    model = build_efficientlpt(config, normalisation, generator=torch.Generator().manual_seed(0)).to(device)
    image = prepare_image(items[0].image, normalisation, config.input_size)[None].to(device)
    cuda = device == "cuda"

    def sync() -> None:
        if cuda:
            torch.cuda.synchronize()

    norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    for m in norms:
        m.momentum = 1.0
    with torch.no_grad():
        model.train().dense(image)
    model.eval()
    reports = []
    for bf16 in (False, True) if cuda else (False,):  # bf16 autocast is the GPU's (ModelBackend refuses it on the CPU)
        backend = ModelBackend(model, Path("random-b5"), device, autocast=bf16)
        for batch_size in batch_sizes:
            batch = items[:batch_size]
            backend.infer(batch)  # warm-up
            sync()
            if cuda:
                torch.cuda.reset_peak_memory_stats()
            start = time.perf_counter()
            for _ in range(repeats):
                backend.infer(batch)
            sync()
            seconds = time.perf_counter() - start
            reports.append({
                "config": "efficientlpt-b5", "input": f"{config.input_height} x {config.input_width}",
                "precision": "bf16 autocast" if bf16 else "fp32", "batch_size": batch_size,
                "triplets_per_second": repeats * batch_size / seconds,
                "device": device,
                "peak_memory_gb": torch.cuda.max_memory_allocated() / 2**30 if cuda else None,
            })
    return reports


def _lptpipe(*args: str) -> None:
    command = Path(sys.executable).parent / "lptpipe"  # the console script installed beside this interpreter
    subprocess.run([str(command), *args], check=True, stdout=subprocess.DEVNULL)


def _prepare(folder: Path, keyframes: int) -> tuple[Path, Path]:
    data, work = folder / "data", folder / "work"
    _lptpipe("synth", "--out", str(data), "--keyframes", str(keyframes), "--seed", "0", "--quiet")
    _lptpipe("run", "--data", str(data), "--version", "v1.0-mini", "--work", str(work), "--split", "mini_val",
             "--backend", "oracle", "--quiet")
    return data, work


def _baseline_tree(ref: str, folder: Path) -> Path | None:
    tree = folder / "baseline"
    tree.mkdir()
    try:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref], check=True, capture_output=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        print(f"no baseline: git archive {ref} failed ({e}); timing the current code only", file=sys.stderr)
        return None
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    return tree


def _run_child(arguments: dict) -> dict | list:
    output = subprocess.run([sys.executable, __file__, CHILD_FLAG, json.dumps(arguments)], capture_output=True,
                            text=True, cwd=str(Path(__file__).parent))
    if output.returncode != 0:
        raise SystemExit(f"the {arguments.get('mode')} child failed:\n{output.stderr[-4000:]}")
    return json.loads(output.stdout.strip().splitlines()[-1])


def _jobs_check(data: Path, folder: Path) -> dict:
    seconds = {}
    for jobs in (1, 2):
        work = folder / f"jobs{jobs}"
        start = time.perf_counter()
        _lptpipe("run", "--data", str(data), "--version", "v1.0-mini", "--work", str(work), "--split", "mini_val",
                 "--jobs", str(jobs), "--quiet")
        seconds[jobs] = time.perf_counter() - start
    return {"jobs_1_s": seconds[1], "jobs_2_s": seconds[2], "jobs_2_over_jobs_1": seconds[2] / seconds[1]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--keyframes", type=int, default=40, help="keyframes per synthetic scene")
    parser.add_argument("--triplets", type=int, default=None, help="time only the first N triplets")
    parser.add_argument("--baseline-ref", default=BASELINE_REF, help="git commit of the code to compare with")
    parser.add_argument("--no-baseline", action="store_true", help="time the current code only")
    parser.add_argument("--batch-size", type=int, default=1, help="infer.batch_size of the current code")
    parser.add_argument("--jobs-check", action="store_true", help="also time `lptpipe run` with --jobs 1 and 2")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--repeats", type=int, default=5, help="efficientlpt-b5: timed calls per setting")
    parser.add_argument("--b5", action="store_true", help="efficientlpt-b5 on --device cpu (batch 1, fp32): "
                        "the GPU measurement's code path, checked where there is no GPU")
    args = parser.parse_args()
    threads = len(os.sched_getaffinity(0))
    print(f"machine: {cpu_name()}, {threads} CPUs", flush=True)
    with tempfile.TemporaryDirectory() as temporary:
        folder = Path(temporary)
        b5 = args.device == "cuda" or args.b5
        keyframes = args.keyframes if not b5 else 8
        data, work = _prepare(folder, keyframes)
        if b5:
            batch_sizes = [1, 4] if args.device == "cuda" else [1]
            for report in _run_child({"mode": "b5", "device": args.device, "data": str(data), "work": str(work),
                                      "batch_sizes": batch_sizes, "repeats": args.repeats}):
                print(json.dumps(report))
            return
        triplets = args.triplets or keyframes
        common = {"mode": "cpu", "data": str(data), "work": str(work), "triplets": triplets, "threads": threads}
        current = _run_child({**common, "tree": None, "batch_size": args.batch_size})
        print(json.dumps(current))
        if not args.no_baseline:
            tree = _baseline_tree(args.baseline_ref, folder)
            if tree is not None:
                baseline = _run_child({**common, "tree": str(tree), "batch_size": 1})
                print(json.dumps(baseline))
                import numpy as np

                same = np.array_equal(np.load(current["labels"]), np.load(baseline["labels"]))
                ratio = baseline["seconds_per_triplet"] / current["seconds_per_triplet"]
                print(f"efficientlpt-lite, {triplets} triplets, {threads} threads: baseline {args.baseline_ref} "
                      f"{baseline['seconds_per_triplet']:.3f} s/triplet, current "
                      f"{current['seconds_per_triplet']:.3f} s/triplet: {ratio:.2f}x; labels identical: {same}")
                for part in current["parts_ms"]:
                    print(f"  {part:12s} baseline {baseline['parts_ms'][part]:7.1f} ms  current "
                          f"{current['parts_ms'][part]:7.1f} ms")
        if args.jobs_check:
            print(json.dumps(_jobs_check(data, folder)))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == CHILD_FLAG:
        arguments = json.loads(sys.argv[2])
        if arguments["mode"] == "b5":
            result = _child_b5(arguments["device"], arguments["batch_sizes"], arguments["repeats"],
                               Path(arguments["data"]), Path(arguments["work"]))
        else:
            tree = Path(arguments["tree"]) if arguments["tree"] else None
            result = _child_cpu(tree, Path(arguments["work"]), Path(arguments["data"]), arguments["triplets"],
                                arguments["batch_size"], arguments["threads"])
        print(json.dumps(result))
    else:
        main()
