"""Targets leave the loop here: the loop hands them over and goes on; the link's own thread sends.

Why a thread: `ControllerClient.send_target` waits for the controller's acknowledgement and retries
(up to (1 + retries) x ack_timeout_s, 150 ms with the defaults). On the loop's thread that wait is
frames not processed. Here the loop's cost is a queue put, and outcomes come back at the next step.

What does not change: every safety rule is checked by `send_target` at the moment of sending, not
at hand-over — e-stop, link down, target age (a target that waited here too long goes out stale,
i.e. not at all), workspace. A hand-over queue that is full refuses the target (the loop counts it
and offers a newer one later) instead of queueing old targets. After the controller answers
`busy`, the targets still waiting here are not sent (their outcome says `controller_busy`): the
controller's queue is full and they would only be refused.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from dataclasses import dataclass

from firmware_bridge.client import TargetOutcome, drain


@dataclass(frozen=True)
class Sent:
    """One target's outcome, with when it was handed over and when its send began (monotonic s)."""

    target: object
    outcome: TargetOutcome
    handed_at: float
    send_started: float

    @property
    def capture_to_send_ms(self) -> float:
        """Capture -> the send began (its first frame goes to the bus at once unless held back)."""
        return (self.send_started - self.target.capture_time) * 1e3


class TargetSender:
    """Sends targets on its own thread through `client.send_target`, in hand-over order."""

    def __init__(self, client, max_waiting: int = 4, clock=time.monotonic):
        self.client = client
        self._clock = clock
        self._waiting: queue.Queue = queue.Queue(max_waiting)
        self._done: deque = deque()
        self._idle = threading.Condition()
        self._busy = 0  # targets handed over (waiting or being sent) whose outcome is not in `_done` yet
        self._closed = False
        self.refused = 0  # hand-overs refused because `max_waiting` targets were waiting
        self._thread = threading.Thread(target=self._run, name="ys3am-target-sender", daemon=True)
        self._thread.start()

    def submit(self, target) -> bool:
        """Hand a target over; False (never a wait) when the queue is full or the sender closed."""
        if self._closed:
            return False
        with self._idle:
            self._busy += 1
        try:
            self._waiting.put_nowait((target, self._clock()))
            return True
        except queue.Full:
            with self._idle:
                self._busy -= 1
                self._idle.notify_all()
            self.refused += 1
            return False

    def take_outcomes(self) -> list[Sent]:
        """Outcomes that came since the last call, oldest first."""
        return drain(self._done)

    @property
    def waiting(self) -> int:
        """Targets handed over whose outcome has not been taken yet (queued or being sent)."""
        with self._idle:
            return self._busy

    def drain(self, timeout: float) -> bool:
        """Wait until every handed-over target has an outcome; whether that happened in time."""
        with self._idle:
            return self._idle.wait_for(lambda: self._busy == 0, timeout)

    def close(self, timeout: float = 0.5) -> None:
        """Stop sending: what still waits is not sent (no outcome); the current send may finish."""
        self._closed = True
        while True:
            try:
                self._waiting.get_nowait()
            except queue.Empty:
                break
        try:
            self._waiting.put((None, 0.0), timeout=timeout)
        except queue.Full:  # a submit raced in after the drain: the daemon thread goes with the process
            return
        self._thread.join(timeout)

    def _finish(self, target, outcome: TargetOutcome, handed: float, started: float) -> None:
        self._done.append(Sent(target, outcome, handed, started))
        with self._idle:
            self._busy -= 1
            self._idle.notify_all()

    def _run(self) -> None:
        while True:
            target, handed = self._waiting.get()
            if target is None:
                return
            started = self._clock()
            try:
                outcome = self.client.send_target(target)
            except Exception as err:  # noqa: BLE001 - a bug in one send must not end sending for the run
                outcome = TargetOutcome("not_sent", "sender_error", 0, 0, detail=f"{type(err).__name__}: {err}")
            self._finish(target, outcome, handed, started)
            if outcome.reason == "busy":  # the controller's queue is full: do not offer it the rest
                while True:
                    try:
                        t, h = self._waiting.get_nowait()
                    except queue.Empty:
                        break
                    if t is None:
                        return
                    self._finish(t, TargetOutcome("not_sent", "controller_busy", 0, 0,
                                                  detail="the controller's queue was full"), h, self._clock())
