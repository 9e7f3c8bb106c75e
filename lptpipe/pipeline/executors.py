"""Where a run's scenes run (run_pipeline's executor), and the words the commands use for the choice."""

from __future__ import annotations

LOCAL = "local"
RAY = "ray"
EXECUTORS = (LOCAL, RAY)

EXECUTOR_HELP = ("Where scenes run: local (this process, or --jobs worker processes) or ray (--jobs Ray workers, on "
                 "the cluster at --ray-address or on a Ray started here; the 'ray' extra). On a cluster the work dir "
                 "and the dataset must be on storage every node sees.")
RAY_ADDRESS_HELP = ("A running Ray cluster for --executor ray: auto, HOST:6379 or ray://HOST:10001 (default: start Ray "
                    "here, sized by --jobs).")
RETRIES_HELP = ("With --executor ray: times a scene whose worker died (killed, node lost) is given to another worker; "
                "a scene that fails on its input is not retried.")
