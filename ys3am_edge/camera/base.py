"""The FrameSource base class: what every camera source needs, written once.

Shaped like python-can's BusABC: the base owns timeouts, reconnect with exponential backoff, the
hardware reset after repeated failures, the all-zero-depth check and the counters; a backend
implements `_open`, `_read_raw(timeout)`, `_close` (and `_hardware_reset` where it has one).

`read()` never raises for a camera hiccup: it returns a Frame, or None when no good frame came
within the timeout (a timeout, a failure, a reconnect in progress — all counted), so the loop stays
alive and can report. Only the end of a recording raises (`EndOfStream`).

`LatestFrame` runs a real-time source on its own thread and hands the loop only the newest frame,
counting the ones the loop never took: capture never waits for inference.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass

import numpy as np

from ys3am_edge.errors import UserError
from ys3am_edge.types import Frame


class SourceError(RuntimeError):
    """A backend failure worth a reconnect (device lost, pipeline error)."""


class EndOfStream(Exception):
    """A recording has no more frames."""


class CaptureDied(RuntimeError):
    """The capture thread ended with an unexpected error: fatal, the service restarts."""


@dataclass
class SourceStats:
    frames: int = 0
    timeouts: int = 0
    errors: int = 0
    invalid_frames: int = 0  # e.g. all-zero depth: dropped, counted
    reconnects: int = 0
    hardware_resets: int = 0
    last_error: str = ""

    def to_json(self) -> dict:
        return asdict(self)


class FrameSource:
    """Base class. `realtime` sources are wrapped in LatestFrame by the loop; recordings are not."""

    name = "source"
    realtime = True

    def __init__(self, frame_timeout_s: float = 1.0, backoff_initial_s: float = 0.25, backoff_max_s: float = 8.0,
                 reset_after: int = 3, log=None):
        self.frame_timeout_s = frame_timeout_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.reset_after = reset_after
        self.stats = SourceStats()
        self.log = log or (lambda msg: None)  # public: the runtime points it at the field log
        self._opened = False
        self._failures = 0  # consecutive
        self._retry_at = 0.0
        self._backoff = backoff_initial_s

    # --- the public side -------------------------------------------------------------------
    def read(self) -> Frame | None:
        if not self._opened:
            now = time.monotonic()
            if now < self._retry_at:
                time.sleep(min(self._retry_at - now, self.frame_timeout_s))
                return None
            try:
                self._open()
                self._opened = True
                self.log(f"{self.name}: opened")
            except (EndOfStream, UserError):
                raise  # the end of a recording, or a configuration error no retry can fix
            except Exception as err:  # noqa: BLE001 - any backend failure is a reason to retry later
                self._failed(f"open failed: {err}")
                return None
        try:
            frame = self._read_raw(self.frame_timeout_s)
        except EndOfStream:
            raise
        except TimeoutError as err:
            self.stats.timeouts += 1
            self._failed(f"no frame within {self.frame_timeout_s:g} s ({err})" if str(err) else
                         f"no frame within {self.frame_timeout_s:g} s")
            return None
        except Exception as err:  # noqa: BLE001
            self._failed(f"read failed: {type(err).__name__}: {err}")
            return None
        if frame is None:
            return None
        if not np.any(frame.depth):
            self.stats.invalid_frames += 1
            self._failed("all-zero depth")
            return None
        self.stats.frames += 1
        self._failures = 0
        self._backoff = self.backoff_initial_s
        return frame

    def close(self) -> None:
        if self._opened:
            self._opened = False
            try:
                self._close()
            except Exception:  # noqa: BLE001 - closing a broken device must not raise
                pass

    # --- failure handling ------------------------------------------------------------------
    def _failed(self, why: str) -> None:
        self.stats.errors += 1
        self.stats.last_error = why
        self._failures += 1
        self.log(f"{self.name}: {why} (failure {self._failures} in a row)")
        if self._failures < 2 and why.startswith("no frame"):
            return  # one timeout is a hiccup: try again before tearing the device down
        self.close()
        if self.reset_after and self._failures >= self.reset_after and self._failures % self.reset_after == 0:
            try:
                if self._hardware_reset():
                    self.stats.hardware_resets += 1
                    self.log(f"{self.name}: hardware reset after {self._failures} failures")
            except Exception as err:  # noqa: BLE001
                self.log(f"{self.name}: hardware reset failed: {err}")
        self.stats.reconnects += 1
        self._retry_at = time.monotonic() + self._backoff
        self._backoff = min(self._backoff * 2.0, self.backoff_max_s)

    # --- backends --------------------------------------------------------------------------
    def _open(self) -> None:
        raise NotImplementedError

    def _read_raw(self, timeout: float) -> Frame | None:
        raise NotImplementedError

    def _close(self) -> None:
        pass

    def _hardware_reset(self) -> bool:
        return False


class LatestFrame:
    """A real-time source read on its own thread; `take()` returns the newest frame not yet taken.

    Frames that were replaced before the loop took them are counted in `skipped` and dropped: a
    stale frame is worse than a dropped one when the arm is about to cut. `stalled_s` says how long
    the capture thread has been inside one read (a hung driver shows up here)."""

    def __init__(self, source: FrameSource):
        self.source = source
        self.skipped = 0
        self.ended = False
        self.error: BaseException | None = None
        self._latest: Frame | None = None
        self._cond = threading.Condition()
        self._running = True
        self._in_read_since: float | None = None
        self._thread = threading.Thread(target=self._run, name=f"capture-{source.name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while self._running:
            self._in_read_since = time.monotonic()
            try:
                frame = self.source.read()
            except EndOfStream:
                with self._cond:
                    self.ended = True
                    self._cond.notify_all()
                return
            except BaseException as err:  # noqa: BLE001 - a bug in a backend: surface it to the loop
                with self._cond:
                    self.error = err
                    self._cond.notify_all()
                return
            finally:
                self._in_read_since = None
            if frame is None:
                continue
            with self._cond:
                if self._latest is not None:
                    self.skipped += 1
                self._latest = frame
                self._cond.notify_all()

    @property
    def stalled_s(self) -> float:
        t = self._in_read_since
        return 0.0 if t is None else time.monotonic() - t

    def take(self, timeout: float) -> Frame | None:
        with self._cond:
            self._cond.wait_for(lambda: self._latest is not None or self.ended or self.error is not None, timeout)
            frame, self._latest = self._latest, None
        if frame is None and self.error is not None:
            raise CaptureDied(f"capture thread died: {type(self.error).__name__}: {self.error}")
        if frame is None and self.ended:
            raise EndOfStream
        return frame

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=2.0 * self.source.frame_timeout_s + 1.0)
        self.source.close()
