"""Peak memory of a scene run does not grow with the scene's length.

Makes one synthetic scene of 40 and one of 200 keyframes, runs the whole pipeline (oracle backend)
on each in a fresh process (after a warm-up run that fills the numba cache), and compares the
processes' peak RSS. Every stage streams one triplet at
a time, so the two peaks should be within 10 % of each other.

    python benchmarks/bench_memory.py [--keyframes 40 200] [--out /tmp/lptpipe-bench-memory]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# The peak is read from /proc/self/status (VmHWM: the high-water mark of this process's own memory map).
# getrusage's ru_maxrss would not do: Linux carries it across fork and exec, so the child would report
# the parent's size at fork time, and the parent has just made the synthetic scene in memory.
CHILD = r"""
import json, re, sys, time
from pathlib import Path
from lptpipe.pipeline.run_config import RunSettings, record_settings
from lptpipe.workdir import execute
data, work = sys.argv[1], Path(sys.argv[2])
settings = RunSettings(dataroot=data, version="v1.0-mini", scenes=("scene-0061",), overrides=("infer.backend=oracle",))
record_settings(work, settings)
t0 = time.perf_counter()
result = execute(work, settings, show_progress=False)
seconds = time.perf_counter() - t0
assert result.ok, result.summary()
status = open("/proc/self/status").read()
peak_kb = int(re.search(r"VmHWM:\s+(\d+) kB", status).group(1))
print(json.dumps({"peak_rss_mb": peak_kb / 1024, "seconds": seconds}))
"""


def measure(keyframes: int, out: Path) -> dict:
    from lptpipe.data.synth import make_dataset

    data = make_dataset(out / f"data-{keyframes}", version="v1.0-mini", seed=7, scenes=1, keyframes=keyframes)
    proc = subprocess.run([sys.executable, "-c", CHILD, str(data), str(out / f"work-{keyframes}")],
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"pipeline run on {keyframes} keyframes failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--keyframes", type=int, nargs=2, default=[40, 200])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="lptpipe-bench-memory-"))
    # A first short run compiles and caches the numba kernels, so that neither measured process pays
    # the compiler's memory (a constant of about 150 MB, whatever the scene's length).
    measure(2, out)
    rows = []
    for k in args.keyframes:
        t0 = time.perf_counter()
        m = measure(k, out)
        rows.append((k, m["peak_rss_mb"], m["seconds"], time.perf_counter() - t0))
    print(f"{'keyframes':>9}  {'peak RSS MB':>11}  {'pipeline s':>10}  {'s/keyframe':>10}")
    for k, rss, sec, _ in rows:
        print(f"{k:>9}  {rss:>11.1f}  {sec:>10.1f}  {sec / k:>10.3f}")
    ratio = rows[1][1] / rows[0][1]
    print(f"peak RSS ratio {rows[1][0]} / {rows[0][0]} keyframes: {ratio:.3f} (goal: within 10 %)")
    if abs(ratio - 1.0) > 0.10:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
