"""The harvest loop: newest frame -> detect -> segment -> complete depth + model spears -> choose
targets -> robot frame -> controller -> field log, timed per stage.

One iteration is `step()`. It never raises for bad data: an error inside one spear's model rejects
that spear (geometry does this), an error in a whole stage skips the frame with the reason counted
in `errors` and logged. The loop only wires the stages, times them and decides what to do on failure.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from ys3am_edge.camera.base import CaptureDied, EndOfStream, LatestFrame
from ys3am_edge.errors import UserError
from ys3am_edge.geometry.frame import model_frame
from ys3am_edge.harvest.instance import attach_stems
from ys3am_edge.types import Frame

STAGES = ("detect", "segment", "geometry", "select", "send")


@dataclass
class StepResult:
    sequence: int
    latency_ms: float
    stage_ms: dict
    detections: int
    stems_ok: int
    targets: int
    outcomes: list = field(default_factory=list)
    error: str | None = None
    choice: object = None  # the selector's Choice (targets, reasons per instance label)


class RateKeeper:
    """Reports how far behind the camera the loop runs (openpilot's ratekeeper idea): `lag_ms` is
    the age of the frame when its processing finished, smoothed."""

    def __init__(self):
        self.lag_ms = 0.0

    def done(self, capture_time: float) -> float:
        lag = (time.monotonic() - capture_time) * 1000.0
        self.lag_ms = lag if self.lag_ms == 0.0 else 0.9 * self.lag_ms + 0.1 * lag
        return lag


class HarvestLoop:
    def __init__(self, frames, perception, geometry_params, selector, client=None, fieldlog=None,
                 max_targets_per_frame: int = 2, log=None, source: tuple[str, str] | None = None):
        self.frames = frames  # a LatestFrame (live, sim) or a FrameSource (recordings: every frame)
        self.perception = perception
        self.params = geometry_params
        self.selector = selector
        self.client = client
        self.fieldlog = fieldlog
        self.max_targets_per_frame = max_targets_per_frame
        self.log = log or (lambda msg: None)
        # (camera.source, its kind: live / replay / synthetic), written with every target in the field log
        self.source = source or ("unknown", "unknown")
        self.errors: Counter = Counter()
        # the last 100 000 frames (an hour at 30 fps) for the percentiles: bounded on a day-long run
        self.latency_ms: deque = deque(maxlen=100_000)
        self.stage_ms: dict[str, deque] = {s: deque(maxlen=100_000) for s in STAGES}
        self.frames_done = 0
        self.stems_ok = 0
        self.targets_sent = 0
        self.targets_acked = 0
        self.targets_rejected = 0
        self.targets_held = 0
        self.targets_deferred = 0  # frames whose targets waited for a full controller queue
        self._busy_at_depth: int | None = None
        self._gave_up: dict[int, object] = {}  # wire_id -> target, for a late reply (the last 256)
        self.targets_late_acked = 0  # logged gave_up, then the controller's late reply said accepted
        self.rejections: Counter = Counter()  # Reason value -> stems not made targets, over the run
        self.over_ripe = 0  # targets longer than the grade's window (cut all the same)
        self.rate = RateKeeper()
        self.last_step_end = time.monotonic()

    @property
    def frames_skipped(self) -> int:
        return self.frames.skipped if isinstance(self.frames, LatestFrame) else 0

    def _next_frame(self, timeout: float) -> Frame | None:
        if isinstance(self.frames, LatestFrame):
            return self.frames.take(timeout)
        return self.frames.read()

    def step(self, timeout: float = 0.5) -> StepResult | None:
        """One iteration; None when no frame came (the loop still advanced). EndOfStream at the end
        of a recording."""
        try:
            frame = self._next_frame(timeout)
        except (EndOfStream, UserError, CaptureDied):
            raise  # the end, a configuration error, a dead capture thread: not for retrying here
        except Exception as err:  # noqa: BLE001 - a broken source must not take the service down
            self._error(f"source:{type(err).__name__}", str(err))
            self.last_step_end = time.monotonic()
            return None
        self.last_step_end = time.monotonic()
        if frame is None:
            return None
        result = self.process(frame)
        self.last_step_end = time.monotonic()
        return result

    def _error(self, reason: str, detail: str, sequence: int | None = None) -> None:
        self.errors[reason] += 1
        self.log(f"frame {sequence}: {reason}: {detail}" if sequence is not None else f"{reason}: {detail}")
        if self.fieldlog is not None:
            self.fieldlog.record("event", kind="error", reason=reason, detail=detail, sequence=sequence)

    def take_late_replies(self) -> None:
        """The controller's answers that came after the client gave up on a target: the field log gets
        the target again with its real outcome (`late: true`), the counters move from gave_up to it."""
        if self.client is None or not hasattr(self.client, "take_late_replies"):
            return
        for late in self.client.take_late_replies():
            target = self._gave_up.pop(late.wire_id, None)
            if target is None:
                continue  # not one this loop logged as gave_up
            if late.accepted:
                self.targets_acked += 1
                self.targets_late_acked += 1
            else:
                self.targets_rejected += 1
            self._log_target(target, late.wire_id, "acked" if late.accepted else "rejected",
                             "none" if late.accepted else late.reason, None, None, late=True,
                             after_give_up_ms=round(late.after_s * 1e3, 3))

    def process(self, frame: Frame) -> StepResult:
        self.take_late_replies()
        stage_ms: dict[str, float] = {}
        rgb = frame.color
        res = StepResult(frame.sequence, 0.0, stage_ms, 0, 0, 0)

        def timed(name, fn, *a):
            t0 = time.perf_counter()
            try:
                return fn(*a)
            finally:
                stage_ms[name] = (time.perf_counter() - t0) * 1000.0

        try:
            dets = timed("detect", self.perception.detect, rgb)
            res.detections = len(dets)
            labels, instances = timed("segment", self.perception.segment_instances, rgb, dets)
            geo = timed("geometry", model_frame, labels, frame.depth_m(), frame.intrinsics, self.params)
            instances = attach_stems(instances, geo.stems)
            choice = timed("select", self.selector.choose, instances, frame.timestamp, frame.sequence,
                           geo.soil_plane, frame.gravity, frame.odometry)
        except Exception as err:  # noqa: BLE001 - a whole stage failed: skip this frame, say why
            failed = next(reversed(stage_ms))  # `timed` records a stage even when it raises
            res.error = f"stage:{failed}:{type(err).__name__}"
            self._error(res.error, str(err), frame.sequence)
            self._finish(frame, res)
            return res
        res.stems_ok = sum(s.ok for s in geo.stems)
        self.stems_ok += res.stems_ok
        self.rejections.update(choice.skipped)
        self.over_ripe += choice.over_ripe
        res.choice = choice
        t0 = time.perf_counter()
        for target in choice.targets[: self.max_targets_per_frame] if not self._controller_full() else []:
            outcome = self._send(target)
            res.outcomes.append((target, outcome))
            if outcome is not None and outcome.reason == "busy":
                # the controller's queue is full: wait until its status shows a free place
                self._busy_at_depth = self.client.status.queue_depth if self.client.status else 0
                break
        stage_ms["send"] = (time.perf_counter() - t0) * 1000.0
        res.targets = len(res.outcomes)
        self._finish(frame, res)
        if self.fieldlog is not None:
            self.fieldlog.record(
                "frame", sequence=frame.sequence, capture_t=round(frame.timestamp, 6),
                latency_ms=round(res.latency_ms, 3), stage_ms={k: round(v, 3) for k, v in stage_ms.items()},
                detections=[{"box": [round(x, 1) for x in d.box_xyxy], "score": round(d.score, 3)} for d in dets],
                stems=[{**(i.stem.to_json() if i.stem is not None else {"id": i.label, "status": "no_model"}),
                        "instance": i.to_json(),
                        "reason": choice.reasons[i.label].value if i.label in choice.reasons else None}
                       for i in instances], skipped=choice.skipped,
                soil_plane=None if geo.soil_plane is None else [float(x) for x in geo.soil_plane])
            self.fieldlog.image(frame.sequence, frame.color, frame.depth)
        return res

    def _controller_full(self) -> bool:
        """After a `busy` answer, hold targets back until the controller's status shows its queue
        shorter than it was then (or idle), instead of offering it every frame's targets."""
        if self._busy_at_depth is None or self.client is None:
            return False
        st = self.client.status
        if st is None or st.queue_depth < self._busy_at_depth or st.state == "idle":
            self._busy_at_depth = None
            return False
        self.targets_deferred += 1
        return True

    def _send(self, target):
        if self.client is None:
            return None
        outcome = self.client.send_target(target)
        if outcome.attempts > 0:
            self.targets_sent += 1
        if outcome.acked or (outcome.status == "gave_up" and outcome.attempts > 0):
            # acked, or sent and unanswered (its reply may be what was lost): either way the
            # controller may hold it, so the same spear is not sent again under a new id
            self.selector.accepted(target)
        if outcome.status == "gave_up" and outcome.attempts > 0:
            self._gave_up[outcome.wire_id] = target
            while len(self._gave_up) > 256:
                del self._gave_up[next(iter(self._gave_up))]
        if outcome.acked:
            self.targets_acked += 1
        elif outcome.status == "rejected":
            self.targets_rejected += 1
        elif outcome.status == "not_sent":
            self.targets_held += 1
        self._log_target(target, outcome.wire_id, outcome.status, outcome.reason, outcome.attempts,
                         None if outcome.round_trip_s is None else round(outcome.round_trip_s * 1e3, 3))
        return outcome

    def _log_target(self, target, wire_id, status, reason, attempts, rtt_ms, **extra) -> None:
        if self.fieldlog is not None:
            self.fieldlog.record("target", source=self.source[0], source_kind=self.source[1],
                                 target_id=target.target_id, wire_id=wire_id,
                                 frame=target.frame_sequence, position_m=[round(x, 5) for x in target.position_m],
                                 approach=[round(x, 4) for x in target.approach], radius_m=round(target.radius_m, 5),
                                 length_m=round(target.length_m, 4), confidence=round(target.confidence, 3),
                                 status=status, reason=reason, attempts=attempts, rtt_ms=rtt_ms, **extra)

    def _finish(self, frame: Frame, res: StepResult) -> None:
        res.latency_ms = self.rate.done(frame.timestamp)
        self.latency_ms.append(res.latency_ms)
        for k, v in res.stage_ms.items():
            self.stage_ms[k].append(v)
        self.frames_done += 1

    def summary(self, elapsed_s: float) -> dict:
        self.take_late_replies()

        def pct(values, q):
            return round(float(np.percentile(values, q)), 3) if values else None

        lat = self.latency_ms
        return {
            "frames": self.frames_done, "frames_skipped": self.frames_skipped,
            "fps": round(self.frames_done / elapsed_s, 3) if elapsed_s > 0 else 0.0,
            "latency_ms": {"p50": pct(lat, 50), "p95": pct(lat, 95), "p99": pct(lat, 99)},
            "stage_ms": {k: {"p50": pct(v, 50), "p95": pct(v, 95)} for k, v in self.stage_ms.items()},
            "stems": self.stems_ok, "targets_sent": self.targets_sent, "targets_acked": self.targets_acked,
            "targets_rejected": self.targets_rejected, "targets_held_back": self.targets_held,
            "targets_late_acked": self.targets_late_acked,
            "frames_waiting_for_controller": self.targets_deferred,
            "rejections": dict(sorted(self.rejections.items())), "targets_over_ripe": self.over_ripe,
            "errors": dict(self.errors),
        }
