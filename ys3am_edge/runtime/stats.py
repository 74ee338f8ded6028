"""The loop's figures, in one place: counters and latency windows, and one consistent snapshot.

Four readers want them — the status line, the metrics endpoint, the summary JSON, the field log —
and the loop, the target sender and a metrics request live on different threads. Every update
and every snapshot takes the same lock, so a snapshot is one instant (a frame is counted with
its latency and its stage times, never one without the other), and every reader gets its figures
from `snapshot()` under the same names: the summary's keys, the metrics' names (`ys3am_` + key,
`_total` for counters) and the status line's words are all these.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

STAGES = ("detect", "segment", "geometry", "select", "send")

# Counters of the run, by their one name (summary key; metric ys3am_<name>_total).
COUNTERS = (
    "frames",                         # frames processed
    "stems",                          # spears modelled ("ok")
    "targets_handed_over",            # targets given to the sender thread
    "targets_handover_refused",       # the sender's queue was full: not handed over
    "targets_sent",                   # targets on the bus at least once
    "targets_acked",                  # the controller queued them
    "targets_dry_run",                # dry run: the controller checked them and did not act on them
    "targets_rejected",               # the controller said no
    "targets_held_back",              # not sent: e-stop, link down, stale, out of reach, busy, ...
    "targets_late_acked",             # given up on, then the controller's late reply said accepted
    "targets_over_ripe",              # longer than the grade's window (cut all the same)
    "frames_waiting_for_controller",  # frames whose targets waited for a full controller queue
    "cuts_done",                      # the controller reported the cut finished (CTRL_STATUS cuts_done)
    "cuts_aborted",                   # accepted, then dropped uncut by an e-stop or a STOP
    "cuts_verified",                  # a finished cut's spear was gone in the next frames
    "cuts_not_verified",              # ... a stem still stood there leaning alike (a missed cut, or a neighbour)
)

WINDOW = 100_000  # frames kept for the percentiles (an hour at 30 fps): bounded on a day-long run
RECENT = 1000  # the metrics' p95 is over the last this many frames (about 35 s at 30 fps)


def _pct(values, q) -> float | None:
    return round(float(np.percentile(values, q)), 3) if len(values) else None


@dataclass
class Snapshot:
    """The loop's figures at one instant. `to_summary()` is the summary JSON's body."""

    elapsed_s: float
    counts: dict
    frames_skipped: int
    errors: dict
    rejections: dict
    lag_ms: float
    latency_ms: dict  # p50 / p95 / p99 over the window
    recent_latency_p95_ms: float | None
    stage_ms: dict
    send_ms: dict  # capture -> the send began, per target (on the sender's thread)
    fps: float

    def to_summary(self) -> dict:
        c = self.counts
        return {"frames": c["frames"], "frames_skipped": self.frames_skipped, "fps": self.fps,
                "latency_ms": self.latency_ms, "stage_ms": self.stage_ms, "capture_to_send_ms": self.send_ms,
                **{k: v for k, v in c.items() if k != "frames"},
                "rejections": self.rejections, "errors": self.errors}

    def to_metrics(self) -> dict:
        m = {f"ys3am_{k}_total": v for k, v in self.counts.items()}
        m["ys3am_frames_skipped_total"] = self.frames_skipped
        m["ys3am_lag_ms"] = round(self.lag_ms, 3)
        if self.recent_latency_p95_ms is not None:
            m["ys3am_latency_p95_ms"] = self.recent_latency_p95_ms
        for reason, n in self.errors.items():
            m[f'ys3am_errors_total{{reason="{reason}"}}'] = n
        return m

    def status_text(self, fps_now: float) -> str:
        c = self.counts
        return (f"{fps_now:4.1f} fps | frames {c['frames']} skipped {self.frames_skipped} | stems {c['stems']} | "
                f"targets sent {c['targets_sent']} acked {c['targets_acked']} | lag {self.lag_ms:.0f} ms")


class LoopStats:
    """Counters and windows, updated by the loop (and the sender's outcomes), read as snapshots."""

    def __init__(self, skipped=lambda: 0, clock=time.monotonic):
        self._lock = threading.Lock()
        self._skipped = skipped  # the frame hand-over's count of frames the loop never saw
        self._clock = clock
        self._t0 = clock()
        self.counts: Counter = Counter({k: 0 for k in COUNTERS})
        self.errors: Counter = Counter()
        self.rejections: Counter = Counter()
        self.latency_ms: deque = deque(maxlen=WINDOW)
        self.stage_ms: dict[str, deque] = {s: deque(maxlen=WINDOW) for s in STAGES}
        self.send_ms: deque = deque(maxlen=WINDOW)
        self.lag_ms = 0.0  # smoothed age of a frame when its processing ended (openpilot's ratekeeper idea)

    def restart_clock(self) -> None:
        with self._lock:
            self._t0 = self._clock()

    def add(self, name: str, n: int = 1) -> None:
        if name not in self.counts:
            raise KeyError(f"unknown loop counter {name!r}")
        with self._lock:
            self.counts[name] += n

    def error(self, reason: str) -> None:
        with self._lock:
            self.errors[reason] += 1

    def set_error(self, reason: str, n: int) -> None:
        """An absolute count kept elsewhere (the field log's own problems), mirrored here."""
        with self._lock:
            self.errors[reason] = n

    def frame_done(self, latency_ms: float, stage_ms: dict, stems: int = 0, rejections: dict | None = None,
                   over_ripe: int = 0) -> None:
        """One frame, all its figures at once (a snapshot sees all of them or none)."""
        with self._lock:
            self.latency_ms.append(latency_ms)
            for k, v in stage_ms.items():
                self.stage_ms[k].append(v)
            self.counts["frames"] += 1
            self.counts["stems"] += stems
            self.counts["targets_over_ripe"] += over_ripe
            if rejections:
                self.rejections.update(rejections)
            self.lag_ms = latency_ms if self.lag_ms == 0.0 else 0.9 * self.lag_ms + 0.1 * latency_ms

    def sent(self, capture_to_send_ms: float) -> None:
        with self._lock:
            self.send_ms.append(capture_to_send_ms)

    def snapshot(self, elapsed_s: float | None = None, windows: bool = True) -> Snapshot:
        """`windows=False` (the status line, the metrics: once a second) leaves out the percentiles
        over the whole window, which cost milliseconds on an hour of frames; the recent p95 stays."""
        with self._lock:
            elapsed = self._clock() - self._t0 if elapsed_s is None else elapsed_s
            lat = list(self.latency_ms) if windows else []
            recent = list(itertools.islice(reversed(self.latency_ms), RECENT))
            stages = {k: list(v) if windows else [] for k, v in self.stage_ms.items()}
            send = list(self.send_ms) if windows else []
            counts = dict(self.counts)
            errors, rejections, lag = dict(self.errors), dict(sorted(self.rejections.items())), self.lag_ms
        return Snapshot(
            elapsed_s=elapsed, counts=counts, frames_skipped=int(self._skipped()), errors=errors,
            rejections=rejections, lag_ms=lag,
            latency_ms={"p50": _pct(lat, 50), "p95": _pct(lat, 95), "p99": _pct(lat, 99)},
            recent_latency_p95_ms=_pct(recent, 95),
            stage_ms={k: {"p50": _pct(v, 50), "p95": _pct(v, 95), "p99": _pct(v, 99)} for k, v in stages.items()},
            send_ms={"p50": _pct(send, 50), "p95": _pct(send, 95), "p99": _pct(send, 99)},
            fps=round(counts["frames"] / elapsed, 3) if elapsed > 0 else 0.0)
