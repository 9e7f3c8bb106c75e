"""Progress callables for StageContext.progress: a tqdm bar on stderr in-process, silence in workers."""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any

from tqdm import tqdm


def tqdm_progress(iterable: Iterable[Any], total: int | None = None, desc: str | None = None) -> Iterable[Any]:
    """A transient bar under the runner's scene bar (leave=False: it disappears when the stage is done)."""
    return tqdm(iterable, total=total, desc=desc, leave=False, file=sys.stderr, dynamic_ncols=True)


def quiet_progress(iterable: Iterable[Any], total: int | None = None, desc: str | None = None) -> Iterable[Any]:
    """Worker processes share one terminal; only the parent draws bars."""
    return iterable
