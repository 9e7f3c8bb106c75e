"""Forward milliseconds per triplet, training-step milliseconds, peak memory and FLOPs of the EfficientLPT network.

    /work/venv/bin/python benchmarks/bench_model.py [--configs efficientlpt-lite efficientlpt-b5]
        [--repeats 5] [--b5-repeats 1] [--threads N] [--device cpu|cuda]

Each configuration runs in a fresh child process (so the peak memory is its own): a randomly initialised network
(seed 0) in eval mode, its BatchNorm statistics set from one pass over the image (without that a random B5 gives
no proposals at all), on the range image of a real synthetic triplet (keyframe 2 of scene-0061 of a v1.0-mini
dataset made by lptpipe.data.synth in a temporary folder), prepared for the network's input size as the infer
stage prepares it. One warm-up forward, then `repeats` timed ones (median and fastest, wall time; the CPU time
of the process beside it). The training step (lite only; batch 2: keyframes 1 and 2, SGD) is timed after 3
warm-up steps, as the first steps of a random network draw unusually large proposals. FLOPs: one forward under
torch.utils.flop_counter.FlopCounterMode (convolutions, matrix products; gathers, sorts and NMS are not counted).
Peak memory: the child's peak resident set (VmHWM, CPU) or torch.cuda.max_memory_allocated (GPU). On a GPU, each
configuration runs in fp32 and with bf16 autocast.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import cpu_name

CHILD_FLAG = "--child"



def _samples(dataroot: str, keyframes: tuple[int, ...]):
    from lptpipe.data.nuscenes import NuScenesReader
    from lptpipe.geometry.projection import ProjectionParams
    from lptpipe.pipeline.params import load_stage_defaults
    from lptpipe.training.sample import triplet_sample

    scene = NuScenesReader(dataroot, "v1.0-mini").scene("scene-0061")
    params = ProjectionParams.from_mapping(load_stage_defaults()["project"])
    return [triplet_sample(scene, t, params) for t in keyframes]


def _child(config_name: str, dataroot: str, device: str, bf16: bool, repeats: int, threads: int | None) -> dict:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from lptpipe.model.config import load_model_config
    from lptpipe.model.efficientlpt import build_efficientlpt
    from lptpipe.model.normalisation import normalisation_from_images
    from lptpipe.model.preprocess import prepare_image, resize_panoptic
    from lptpipe.model.targets import build_target

    if threads is not None:
        torch.set_num_threads(threads)
    config = load_model_config(config_name)
    samples = _samples(dataroot, (1, 2))
    normalisation = normalisation_from_images([image for image, _ in samples])
    torch.manual_seed(0)
    model = build_efficientlpt(config, normalisation, generator=torch.Generator().manual_seed(0)).to(device)
    cuda = device.startswith("cuda")

    def sync() -> None:
        if cuda:
            torch.cuda.synchronize()

    def precision():
        return torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16)

    image = prepare_image(samples[1][0], normalisation, config.input_size)[None].to(device)
    # BatchNorm statistics of this image: with its initial running statistics a random B5 in eval mode blows its
    # activations up to ~1e6, the RPN decodes no box of positive size, and the cascade would have nothing to do.
    norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.momentum = 1.0
    with torch.no_grad(), precision():
        model.train().dense(image)
    for m, momentum in zip(norms, momenta, strict=True):
        m.momentum = momentum
    model.eval()
    with torch.no_grad(), precision():
        model(image)  # warm-up
        wall, cpu = [], []
        for _ in range(repeats):
            sync()
            t0, c0 = time.perf_counter(), time.process_time()
            prediction = model(image)[0]
            sync()
            wall.append(1000 * (time.perf_counter() - t0))
            cpu.append(1000 * (time.process_time() - c0))
        with FlopCounterMode(display=False) as counter:
            model(image)
        proposals = model.rpn(model.dense(image).pyramid, config.input_size)[0][0].shape[0]
    report = {
        "config": config_name,
        "input": f"{config.input_height} x {config.input_width}",
        "device": device,
        "precision": "bf16 autocast" if bf16 else "fp32",
        "parameters_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "gflops": counter.get_total_flops() / 1e9,
        "forward_ms_median": statistics.median(wall),
        "forward_ms_min": min(wall),
        "forward_cpu_ms_median": statistics.median(cpu),
        "proposals": proposals,
        "instances": prediction.num_instances,
        "threads": torch.get_num_threads(),
    }
    if config_name.endswith("lite"):
        targets = [build_target(*resize_panoptic(p, config.input_size)).to(device) for _, p in samples]
        batch = torch.stack([prepare_image(im, normalisation, config.input_size) for im, _ in samples]).to(device)
        optimiser = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)
        model.train()
        steps = []
        for step in range(3 + repeats):
            sync()
            t0 = time.perf_counter()
            with precision():
                loss = sum(model(batch, targets).values())
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            sync()
            if step >= 3:
                steps.append(1000 * (time.perf_counter() - t0))
        report["train_step_ms_median"] = statistics.median(steps)
        report["train_step_ms_min"] = min(steps)
    if cuda:
        report["peak_memory_gb"] = torch.cuda.max_memory_allocated() / 2**30
    else:
        report["peak_memory_gb"] = _peak_resident_gb()
    return report


def _peak_resident_gb() -> float:
    """This process's peak resident set (VmHWM; getrusage's ru_maxrss would carry the parent's over fork+exec)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 2**20
    raise RuntimeError("no VmHWM in /proc/self/status")


def _run_child(args: list[str]) -> dict:
    run = subprocess.run([sys.executable, __file__, CHILD_FLAG, *args], capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"benchmark child {args} failed:\n{run.stderr[-3000:]}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", nargs="+", default=["efficientlpt-lite", "efficientlpt-b5"])
    parser.add_argument("--repeats", type=int, default=5, help="timed forwards (and training steps) per config")
    parser.add_argument("--b5-repeats", type=int, default=1, help="timed forwards of B5 on the CPU (slow)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    args = parser.parse_args()

    import torch

    from lptpipe.data.synth import make_dataset

    with tempfile.TemporaryDirectory() as tmp:
        dataroot = str(make_dataset(Path(tmp) / "nuscenes", version="v1.0-mini", seed=0, keyframes=3))
        rows = []
        for name in args.configs:
            precisions = (False, True) if args.device == "cuda" else (False,)
            repeats = args.b5_repeats if (name.endswith("b5") and args.device == "cpu") else args.repeats
            for bf16 in precisions:
                child = [name, dataroot, args.device, str(int(bf16)), str(repeats), str(args.threads or 0)]
                rows.append(_run_child(child))
                print(json.dumps(rows[-1]), file=sys.stderr)

    machine = torch.cuda.get_device_name() if args.device == "cuda" else cpu_name()
    print(f"machine: {machine}; torch {torch.__version__}; threads {rows[0]['threads']}")
    print("| config | input | device | precision | params (M) | GFLOPs | forward ms (median / min) | "
          "train step ms, batch 2 (median / min) | peak memory GB | proposals / instances |")
    print("|---|---|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        train = (f"{r['train_step_ms_median']:.0f} / {r['train_step_ms_min']:.0f}"
                 if "train_step_ms_median" in r else "-")
        print(f"| {r['config']} | {r['input']} | {r['device']} | {r['precision']} | {r['parameters_m']:.2f} | "
              f"{r['gflops']:.1f} | {r['forward_ms_median']:.0f} / {r['forward_ms_min']:.0f} | {train} | "
              f"{r['peak_memory_gb']:.2f} | {r['proposals']} / {r['instances']} |")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == CHILD_FLAG:
        name, root, device, bf16, repeats, threads = sys.argv[2:8]
        print(json.dumps(_child(name, root, device, bool(int(bf16)), int(repeats), int(threads) or None)))
    else:
        main()
