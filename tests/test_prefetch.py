"""The training batch prefetcher keeps order, passes errors on, and stops when the loop breaks."""

import threading
import time

import pytest

from ys3am_edge.train.prefetch import prefetch


def test_order_and_all_items_kept():
    assert list(prefetch(iter(range(50)), depth=3)) == list(range(50))


def test_producer_error_reaches_the_consumer_after_the_items_before_it():
    def gen():
        yield 1
        yield 2
        raise ValueError("bad image")

    got = []
    with pytest.raises(ValueError, match="bad image"):
        for x in prefetch(gen()):
            got.append(x)
    assert got == [1, 2]


def test_breaking_out_stops_the_producer():
    produced = []

    def gen():
        for i in range(10_000):
            produced.append(i)
            yield i

    for x in prefetch(gen(), depth=2):
        if x == 3:
            break
    deadline = time.monotonic() + 5
    while any(t.name == "batch-prefetch" for t in threading.enumerate()) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not any(t.name == "batch-prefetch" for t in threading.enumerate())
    assert len(produced) < 10  # at most depth + a few ahead, not the whole generator
