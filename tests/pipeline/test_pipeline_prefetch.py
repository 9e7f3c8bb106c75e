"""prefetch: the items in order, the producer's exception where it happened, and a producer that stops with its
consumer."""

from __future__ import annotations

import threading

import pytest

from lptpipe.pipeline.prefetch import prefetch


def test_the_items_come_in_order_from_another_thread():
    producers = []

    def numbers():
        for i in range(50):
            producers.append(threading.current_thread().name)
            yield i

    assert list(prefetch(numbers(), depth=3)) == list(range(50))
    assert set(producers) == {"lptpipe-prefetch"}


def test_an_exception_of_the_producer_is_raised_at_its_item():
    def failing():
        yield 1
        yield 2
        raise ValueError("accumulate.parquet: row group 2 is damaged")

    seen = []
    with pytest.raises(ValueError, match="row group 2 is damaged"):
        for item in prefetch(failing()):
            seen.append(item)
    assert seen == [1, 2]


def test_a_consumer_that_stops_early_stops_and_closes_the_producer():
    closed = threading.Event()
    produced = []

    def endless():
        try:
            i = 0
            while True:
                produced.append(i)
                yield i
                i += 1
        finally:
            closed.set()

    items = prefetch(endless(), depth=2)
    assert [next(items) for _ in range(3)] == [0, 1, 2]
    items.close()
    assert closed.wait(5)
    assert len(produced) <= 3 + 2 + 1  # at most depth ahead, plus the item being put when it stopped


def test_depth_must_be_positive():
    with pytest.raises(ValueError, match="at least 1"):
        list(prefetch([1], depth=0))
