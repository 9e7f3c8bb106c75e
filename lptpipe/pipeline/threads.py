"""Threads per worker: torch, numba and BLAS threads so that workers x threads fits the CPUs this process may use.

Left alone, each worker of `lptpipe run --jobs N` starts as many threads as the machine has cores, and N workers
fight over them: on 2 cores, 2 workers of 2 torch threads each ran twice as slow as one worker. thread_env() is the
environment a worker must start with (libraries read it at import); apply_threads() sets what can still be set
after import.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from lptpipe.errors import ConfigError

CGROUP_CPU_MAX = Path("/sys/fs/cgroup/cpu.max")

# Read once, when the library loads: only a process started with them set obeys them.
BLAS_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
THREAD_ENV = (*BLAS_ENV, "NUMBA_NUM_THREADS")

THREADS_HELP = "torch, numba and BLAS threads per worker; default: the CPUs this process may use divided by --jobs."


def cpus_from_cgroup_quota(text: str) -> float | None:
    """CPUs a cgroup v2 `cpu.max` ("QUOTA PERIOD") allows: "200000 100000" -> 2.0; None for "max ..." or garbage."""
    parts = text.split()
    if len(parts) != 2 or parts[0] == "max":
        return None
    try:
        quota, period = int(parts[0]), int(parts[1])
    except ValueError:
        return None
    if quota <= 0 or period <= 0:
        return None
    return quota / period


def available_cpus() -> int:
    """CPUs this process may use: its affinity mask (else the machine's count), within a cgroup v2 quota; >= 1."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cpus = os.cpu_count() or 1
    try:
        quota = cpus_from_cgroup_quota(CGROUP_CPU_MAX.read_text(encoding="ascii"))
    except (OSError, UnicodeDecodeError):
        quota = None
    if quota is not None:
        # A quota of 1.5 CPUs gives the time of one and a half: a second busy thread would only be throttled.
        cpus = min(cpus, math.floor(quota))
    return max(1, cpus)


def threads_per_worker(jobs: int, threads: int | None, cpus: int | None = None) -> int:
    """`threads` if given (>= 1), else the CPUs (default: available_cpus()) divided among `jobs` workers, >= 1."""
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ConfigError(f"threads must be a positive integer, got {threads!r}")
        return threads
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs must be a positive integer, got {jobs!r}")
    cpus = cpus if cpus is not None else available_cpus()
    return max(1, cpus // jobs)


def thread_env(threads: int) -> dict[str, str]:
    """The environment variables a spawned worker must start with to use `threads` threads per library."""
    return dict.fromkeys(THREAD_ENV, str(threads))


def apply_threads(threads: int) -> None:
    """Make torch, numba and BLAS libraries loaded from now on use `threads` threads in this process."""
    # Imported here: the commands that never run stages need not load torch and numba.
    import numba
    import torch

    torch.set_num_threads(threads)
    if torch.get_num_interop_threads() != threads:
        try:
            torch.set_num_interop_threads(threads)
        except RuntimeError:
            pass  # torch refuses once it has run parallel work or the value was set: the old pool stays
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    # Not NUMBA_NUM_THREADS: numba rereads it when it compiles, and raises if it then differs from its running pool.
    os.environ.update(dict.fromkeys(BLAS_ENV, str(threads)))


@contextmanager
def threads_applied(threads: int) -> Iterator[None]:
    """apply_threads(threads) for the duration of the block; torch's, numba's and the environment's values back after.

    For a run in-process: the caller (a test, a notebook) runs other work after it."""
    import numba
    import torch

    torch_before, numba_before = torch.get_num_threads(), numba.get_num_threads()
    with environment(dict.fromkeys(BLAS_ENV, str(threads))):
        apply_threads(threads)
        try:
            yield
        finally:
            torch.set_num_threads(torch_before)
            numba.set_num_threads(numba_before)


@contextmanager
def environment(values: dict[str, str]) -> Iterator[None]:
    """os.environ with `values` set for the duration of the block (a spawned child starts with it), then as before."""
    before = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
