"""Where a run's scenes run (run_pipeline's executor), and the words the commands use for the choice."""

from __future__ import annotations

import enum

LOCAL = "local"
RAY = "ray"
EXECUTORS = (LOCAL, RAY)


class Executor(enum.StrEnum):
    """The commands' --executor: typer refuses another word before anything is recorded."""

    local = LOCAL
    ray = RAY


EXECUTOR_HELP = ("Where scenes run: local (this process, or --jobs worker processes) or ray (--jobs Ray workers, on "
                 "the cluster at --ray-address or on a Ray started here; the 'ray' extra). On a cluster the work dir "
                 "and the dataset must be on storage every node sees.")
RESUME_EXECUTOR_HELP = EXECUTOR_HELP + " Default: as the run was started (run.json)."
RAY_ADDRESS_HELP = ("A running Ray cluster for --executor ray: auto, HOST:6379 or ray://HOST:10001 (default: start Ray "
                    "here, sized by --jobs).")
RESUME_RAY_ADDRESS_HELP = ("A running Ray cluster for --executor ray: auto, HOST:6379 or ray://HOST:10001 (default: "
                           "the address the run was started with, if it ran on Ray with one; else start Ray here).")
RETRIES_HELP = ("With --executor ray: times a scene whose worker died (killed, node lost) is given to another worker; "
                "a scene that fails on its input is not retried.")
