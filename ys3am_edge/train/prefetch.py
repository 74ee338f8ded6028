"""Prepare training batches on a background thread while the model trains on the last one.

Decoding, letterboxing and augmenting 16 images is ~1 s per step on this CPU and the step itself
~1.5 s; OpenCV releases the GIL, so a second thread overlaps the two. One producer thread
consumes the generator in order, so a seeded run stays reproducible (the random generator is
advanced exactly as without prefetching).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from typing import TypeVar

T = TypeVar("T")
_DONE = object()


def prefetch(items: Iterator[T], depth: int = 2) -> Iterator[T]:
    """Yield `items` in order, producing up to `depth` ahead on a daemon thread. An exception in
    the producer is raised in the consumer at the point it would have happened."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(_DONE)
        except BaseException as err:  # handed to the consumer, not lost on this thread
            q.put(err)

    worker = threading.Thread(target=produce, name="batch-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            item = q.get()
            if item is _DONE:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        worker.join(timeout=5)
