"""prefetch: a background thread that runs an iterator a few items ahead of its consumer.

The infer stage reads and prepares the next triplet's range image (Parquet reads and numpy, which release the GIL)
while the network labels the current one (torch, which releases it too), so the network does not wait on I/O.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

_DONE = object()


class _Failure:
    def __init__(self, error: BaseException) -> None:
        self.error = error


def prefetch(items: Iterable[T], depth: int = 2) -> Iterator[T]:
    """The items of `items` in order, produced by a daemon thread at most `depth` ahead. An exception in the
    producer is raised here, at the item where it happened, with its own traceback; a consumer that stops early
    (break, an exception of its own, close()) stops the producer at its next item."""
    if depth < 1:
        raise ValueError(f"prefetch depth must be at least 1, got {depth}")
    buffer: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                buffer.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put(item):
                    return
        except BaseException as error:
            put(_Failure(error))
            return
        put(_DONE)

    worker = threading.Thread(target=produce, name="lptpipe-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            item = buffer.get()
            if item is _DONE:
                return
            if isinstance(item, _Failure):
                raise item.error
            yield item
    finally:
        stop.set()
        worker.join(timeout=5)
