"""benchmarks/bench_infer.py runs (one triplet of a small world, the current code only), so that the script the
inference figures of benchmarks/RESULTS.md come from cannot rot between the runs that record them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_infer.py"


@pytest.mark.slow
def test_bench_infer_times_one_triplet_by_part() -> None:
    done = subprocess.run([sys.executable, str(SCRIPT), "--keyframes", "3", "--triplets", "1", "--no-baseline"],
                          capture_output=True, text=True, cwd=SCRIPT.parent, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    reports = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    (current,) = reports
    assert current["code"] == "current" and current["triplets"] == 1
    assert set(current["parts_ms"]) == {"dense", "rpn", "cascade", "fusion", "io_and_rest"}
    assert all(ms > 0 for name, ms in current["parts_ms"].items() if name != "io_and_rest")
    assert current["seconds_per_triplet"] > 0
