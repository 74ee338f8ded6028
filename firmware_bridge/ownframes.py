"""Which controller frames on a shared bus come from our own in-process simulator.

On a `udp_multicast` bus the host hears its simulator and anyone else. At start the interlock
listens before the simulator starts, so any controller heard then is another one. After that, the
simulator's link records every frame before it goes out (`RecordingLink`), and the client claims
each controller frame it receives against that record (`OwnFrames.claim`): a frame nobody here
sent (a CTRL_STATUS heartbeat above all) is another controller that joined the bus. Recording
before sending means the client can never receive one of ours before it is on record; byte-equal
frames are counted, so another controller that says exactly what ours says still leaves one over.
"""

from __future__ import annotations

import threading
import time
from collections import deque

from firmware_bridge.protocol import WireFrame
from firmware_bridge.transport import Link, WrappedLink


class OwnFrames:
    """Frames our simulator sent, not yet received back, kept `keep_s` (a frame the bus lost is
    forgotten then, counted in `expired`)."""

    def __init__(self, keep_s: float = 2.0):
        self.keep_s = keep_s
        self.expired = 0
        self._out: dict[tuple[int, bytes], deque[float]] = {}
        self._recorded = 0
        self._lock = threading.Lock()

    def record(self, frame: WireFrame) -> None:
        now = time.monotonic()
        with self._lock:
            self._out.setdefault((frame.arbitration_id, bytes(frame.data)), deque()).append(now)
            self._recorded += 1
            if self._recorded % 64 == 0:
                self._expire(now)

    def claim(self, frame: WireFrame) -> bool:
        """True (and forgotten) when our simulator sent this frame; False: someone else did."""
        key = (frame.arbitration_id, bytes(frame.data))
        with self._lock:
            sent = self._out.get(key)
            if not sent:
                return False
            sent.popleft()
            if not sent:
                del self._out[key]
            return True

    def _expire(self, now: float) -> None:
        for key in list(self._out):
            sent = self._out[key]
            while sent and now - sent[0] > self.keep_s:
                sent.popleft()
                self.expired += 1
            if not sent:
                del self._out[key]


class RecordingLink(WrappedLink):
    """The simulator's link on a shared bus: records each frame in `own` before sending it."""

    def __init__(self, inner: Link, own: OwnFrames):
        super().__init__(inner, inner.name)
        self.own = own

    def _send_raw(self, frame: WireFrame) -> None:
        if not frame.is_error:
            self.own.record(frame)
        self.inner.send(frame)
