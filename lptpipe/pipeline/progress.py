"""When commands draw progress bars, and the progress callables for StageContext.progress: a tqdm bar on stderr
in-process, silence in workers.

Every long command takes --quiet and --progress/--no-progress, and decides with show_bars: a bar redraws itself
with carriage returns, which a terminal shows as one moving line and a log file or a pipe keeps as a heap of lines.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any, TextIO

from tqdm import tqdm

QUIET_HELP = "No progress bars and no per-item lines; errors and the summary are still printed."
VERBOSE_HELP = "A line per scene on stderr as it finishes: what its stages did, their time, and the Ray node it ran on."
PROGRESS_HELP = "Progress bars on stderr; default: only when stderr is a terminal."


def show_bars(progress: bool | None, quiet: bool = False, stream: TextIO | None = None) -> bool:
    """Whether a command draws its bars: never with --quiet, as --progress/--no-progress says when given, otherwise
    only where `stream` (default: sys.stderr, where the bars go) is a terminal."""
    if quiet:
        return False
    if progress is not None:
        return progress
    stream = stream if stream is not None else sys.stderr
    isatty = getattr(stream, "isatty", None)
    return bool(isatty is not None and isatty())


def tqdm_progress(iterable: Iterable[Any], total: int | None = None, desc: str | None = None) -> Iterable[Any]:
    """A transient bar under the runner's scene bar (leave=False: it disappears when the stage is done)."""
    return tqdm(iterable, total=total, desc=desc, leave=False, file=sys.stderr, dynamic_ncols=True)


def quiet_progress(iterable: Iterable[Any], total: int | None = None, desc: str | None = None) -> Iterable[Any]:
    """Worker processes share one terminal; only the parent draws bars."""
    return iterable
