"""Two stages in flight: the models look at frame t+1 while the loop's thread models frame t.

ONNX Runtime releases the GIL while it runs, so detection and segmentation on this worker thread
and geometry (numpy) on the loop's thread use both cores. The hand-over holds one perceived frame:
the worker waits for the loop to take it before it takes the next camera frame, so nothing queues
up and a frame is never older than one perception plus one geometry; the camera's newest-frame
hand-over (`LatestFrame`) counts what was skipped, as without the pipeline.

Whether it pays is measured, not assumed (`ys3am-edge bench loop`, docs/loop-speed.md): it raises
throughput when perception and geometry are of similar size, and can add latency when both
compete for the same two cores with ORT's own threads.
"""

from __future__ import annotations

import queue
import threading

from ys3am_edge.runtime.loop import perceive


class PerceptionWorker:
    def __init__(self, next_frame, perception, poll_s: float = 0.1):
        self._next_frame = next_frame  # (timeout) -> Frame | None, may raise EndOfStream and others
        self._perception = perception
        self._poll = poll_s
        self._out: queue.Queue = queue.Queue(1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ys3am-perception", daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._out.put(item, timeout=self._poll)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self._next_frame(self._poll)
            except BaseException as err:  # noqa: BLE001 - the loop's thread decides (re-raised by take)
                self._put(("raise", err))
                return
            if frame is None:
                continue
            if not self._put(("ok", perceive(self._perception, frame))):
                return

    def take(self, timeout: float):
        """The next perceived frame, None when none came within `timeout`; the source's exceptions
        (end of a recording, a dead capture thread) are raised here, on the loop's thread."""
        try:
            kind, item = self._out.get(timeout=timeout)
        except queue.Empty:
            return None
        if kind == "raise":
            self._out.put(("raise", item))  # it stays the answer for every later call
            raise item
        return item

    def close(self, timeout: float = 1.0) -> None:
        self._stop.set()
        self._thread.join(timeout)
