"""One link and one background thread: the shape shared by the client and the controller simulator."""

from __future__ import annotations

import threading

from firmware_bridge.transport import Link


class LinkWorker:
    """Runs `_work()` on a daemon thread between `start()` and `close()` (or in a `with` block);
    `_work` loops while `self._running`. `close()` stops the thread, then closes the link."""

    thread_name = "ys3am-link-worker"

    def __init__(self, link: Link):
        self.link = link
        self._running = False
        self._thread: threading.Thread | None = None

    def _work(self) -> None:
        raise NotImplementedError

    def start(self):
        self._running = True
        self._thread = threading.Thread(target=self._work, name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.link.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()
