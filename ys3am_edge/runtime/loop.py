"""The harvest loop: newest frame -> detect -> segment -> complete depth + model spears -> choose
targets -> robot frame -> hand over to the sender -> field log, timed per stage.

One iteration is `step()`. It never raises for bad data: an error inside one spear's model rejects
that spear (geometry does this), an error in a whole stage skips the frame with the reason counted
in `errors` and logged. The loop only wires the stages, times them and decides what to do on failure.

Nothing here waits for the bus: targets are handed to a `TargetSender` (its own thread, which
checks every safety rule at the moment of sending); their outcomes are read at the next step.
With `pipeline=True` detection and segmentation of the next frame run on a second thread while
this thread models, selects and hands over the current one (`runtime/pipeline.py`).
All figures live in one `LoopStats` (`runtime/stats.py`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from ys3am_edge.camera.base import CaptureDied, EndOfStream, LatestFrame
from ys3am_edge.errors import UserError
from ys3am_edge.geometry.frame import model_frame
from ys3am_edge.harvest.instance import attach_stems
from ys3am_edge.runtime.sender import TargetSender
from ys3am_edge.runtime.stats import STAGES, LoopStats  # noqa: F401 - STAGES re-exported
from ys3am_edge.types import Frame


@dataclass
class StepResult:
    sequence: int
    latency_ms: float
    stage_ms: dict
    detections: int
    stems_ok: int
    targets: int  # targets of this frame handed over to the sender
    # (target, None) for each of them: its outcome comes later (`arrived` of a later step, the field log)
    outcomes: list = field(default_factory=list)
    error: str | None = None
    choice: object = None  # the selector's Choice (targets, reasons per instance label)
    arrived: list = field(default_factory=list)  # `Sent` outcomes that came during this step
    instances: list = field(default_factory=list)  # the frame's instances, each with its stem model


@dataclass
class Perceived:
    """What the models made of one frame (the perception half of a step)."""

    frame: Frame
    stage_ms: dict
    detections: list = field(default_factory=list)
    labels: object = None
    instances: list = field(default_factory=list)
    error: Exception | None = None  # a failed stage: its name is the last key of stage_ms


def perceive(perception, frame: Frame) -> Perceived:
    """Detect and segment one frame, each stage timed; a failing stage is returned, not raised."""
    out = Perceived(frame, {})
    t0 = time.perf_counter()
    try:
        out.detections = perception.detect(frame.color)
        t1 = time.perf_counter()
        out.stage_ms["detect"] = (t1 - t0) * 1e3
        t0 = t1
        out.labels, out.instances = perception.segment_instances(frame.color, out.detections)
        out.stage_ms["segment"] = (time.perf_counter() - t0) * 1e3
    except Exception as err:  # noqa: BLE001 - a whole stage failed: the frame is skipped, the reason said
        out.stage_ms["detect" if "detect" not in out.stage_ms else "segment"] = (time.perf_counter() - t0) * 1e3
        out.error = err
    return out


class HarvestLoop:
    def __init__(self, frames, perception, geometry_params, selector, client=None, fieldlog=None,
                 max_targets_per_frame: int = 2, log=None, source: tuple[str, str] | None = None,
                 pipeline: bool = False, soil=None):
        self.frames = frames  # a LatestFrame (live, sim) or a FrameSource (recordings: every frame)
        self.perception = perception
        self.params = geometry_params
        self.selector = selector
        self.client = client
        self.sender = TargetSender(client) if client is not None else None
        self.fieldlog = fieldlog
        self.max_targets_per_frame = max_targets_per_frame
        self.log = log or (lambda msg: None)
        # (camera.source, its kind: live / replay / synthetic), written with every target in the field log
        self.source = source or ("unknown", "unknown")
        self.model_frame = model_frame  # the geometry of one frame (a benchmark may put the paper's here)
        self.soil = soil  # a SoilTracker (reuses the soil plane between frames) or None: fitted every frame
        self.stats = LoopStats(skipped=lambda: self.frames_skipped)
        self._busy_at_depth: int | None = None
        self._gave_up: dict[int, object] = {}  # wire_id -> target, for a late reply (the last 256)
        self._awaiting_cut: dict[int, object] = {}  # wire_id -> accepted target, until its cut is reported
        self._cut_unmatched: dict[int, str] = {}  # wire_id -> "done"/"aborted" reported before its outcome came
        self.last_step_end = time.monotonic()
        self._pipeline = None
        if pipeline and frames is not None:
            from ys3am_edge.runtime.pipeline import PerceptionWorker

            self._pipeline = PerceptionWorker(self._next_frame, perception)

    # --- figures (all from the one stats object) -------------------------------------------------
    @property
    def frames_skipped(self) -> int:
        return self.frames.skipped if isinstance(self.frames, LatestFrame) else 0

    @property
    def frames_done(self) -> int:
        return self.stats.counts["frames"]

    @property
    def stems_ok(self) -> int:
        return self.stats.counts["stems"]

    @property
    def targets_sent(self) -> int:
        return self.stats.counts["targets_sent"]

    @property
    def targets_acked(self) -> int:
        return self.stats.counts["targets_acked"]

    @property
    def targets_rejected(self) -> int:
        return self.stats.counts["targets_rejected"]

    @property
    def errors(self) -> dict:
        self._log_problems()
        return dict(self.stats.errors)

    def _log_problems(self) -> None:
        """The field log's own counts (a paused log, dropped records) mirrored into the errors; a log
        can pause between frames, so this is asked again whenever the errors are read."""
        if self.fieldlog is not None:
            for reason, n in self.fieldlog.problems().items():  # absolute counts
                self.stats.set_error(reason, n)

    @property
    def rate(self):
        return self.stats  # `.lag_ms`: the smoothed age of a frame when its processing ended

    # --- one iteration ------------------------------------------------------------------------
    def _next_frame(self, timeout: float) -> Frame | None:
        if isinstance(self.frames, LatestFrame):
            return self.frames.take(timeout)
        return self.frames.read()

    def step(self, timeout: float = 0.5) -> StepResult | None:
        """One iteration; None when no frame came (the loop still advanced). EndOfStream at the end
        of a recording."""
        try:  # a perceived frame from the worker (pipelined), else the next frame itself
            got = self._pipeline.take(timeout) if self._pipeline is not None else self._next_frame(timeout)
        except (EndOfStream, UserError, CaptureDied):
            raise  # the end, a configuration error, a dead capture thread: not for retrying here
        except Exception as err:  # noqa: BLE001 - a broken source must not take the service down
            self._error(f"source:{type(err).__name__}", str(err))
            got = None
        self.last_step_end = time.monotonic()
        if got is None:
            self.collect_outcomes()
            return None
        result = self.finish(got) if self._pipeline is not None else self.process(got)
        self.last_step_end = time.monotonic()
        return result

    def process(self, frame: Frame) -> StepResult:
        """All of one frame on this thread (recordings, benchmarks, tests, the non-pipelined loop)."""
        return self.finish(perceive(self.perception, frame))

    def finish(self, p: Perceived) -> StepResult:
        """The second half of a step: geometry, selection, hand-over, figures, field log."""
        frame, stage_ms = p.frame, dict(p.stage_ms)
        res = StepResult(frame.sequence, 0.0, stage_ms, len(p.detections), 0, 0)
        res.arrived = self.collect_outcomes()
        if p.error is not None:
            self._stage_failed(res, next(reversed(stage_ms)), p.error, frame)
            return res
        dets, labels, instances = p.detections, p.labels, p.instances
        t0 = time.perf_counter()
        try:
            depth_m = frame.depth_m()
            soil = self.soil.fit(labels, depth_m, frame.intrinsics) if self.soil is not None else None
            geo = self.model_frame(labels, depth_m, frame.intrinsics, self.params, soil=soil)
            instances = attach_stems(instances, geo.stems)
            stage_ms["geometry"] = (time.perf_counter() - t0) * 1e3
            t0 = time.perf_counter()
            choice = self.selector.choose(instances, frame.timestamp, frame.sequence, geo.soil_plane,
                                          frame.gravity, frame.odometry)
            stage_ms["select"] = (time.perf_counter() - t0) * 1e3
        except Exception as err:  # noqa: BLE001 - a whole stage failed: skip this frame, say why
            failed = "geometry" if "geometry" not in stage_ms else "select"
            stage_ms[failed] = (time.perf_counter() - t0) * 1e3
            self._stage_failed(res, failed, err, frame)
            return res
        res.stems_ok = sum(s.ok for s in geo.stems)
        res.choice, res.instances = choice, instances
        for target_id, gone in getattr(choice, "verified", ()):
            self.stats.add("cuts_verified" if gone else "cuts_not_verified")
            if self.fieldlog is not None:
                what = "gone in the next frames" if gone else "a stem still stands at its cut point"
                self.fieldlog.record("event", kind="cut_verified" if gone else "cut_not_verified",
                                     target_id=target_id, detail=f"target {target_id}: {what}",
                                     sequence=frame.sequence)
        t0 = time.perf_counter()
        if self.sender is None:  # no controller (a dry run): what would have been handed over
            res.outcomes = [(t, None) for t in choice.targets[: self.max_targets_per_frame]]
        elif not self._controller_full():
            for target in choice.targets[: self.max_targets_per_frame]:
                if not self.sender.submit(target):
                    self.stats.add("targets_handover_refused")
                    break
                self.selector.handed_over(target)  # not chosen again while its outcome is open
                self.stats.add("targets_handed_over")
                res.outcomes.append((target, None))
        stage_ms["send"] = (time.perf_counter() - t0) * 1e3
        res.targets = len(res.outcomes)
        res.latency_ms = (time.monotonic() - frame.timestamp) * 1e3
        self.stats.frame_done(res.latency_ms, stage_ms, res.stems_ok, choice.skipped, choice.over_ripe)
        if self.fieldlog is not None:
            # queues references (and a copy of color/depth); all encoding is on the log's thread
            self.fieldlog.frame(frame, res, dets, instances, labels, choice, geo.soil_plane,
                                getattr(self.selector, "hand_eye", None), self.frames_skipped)
            self._log_problems()
        return res

    def _stage_failed(self, res: StepResult, stage: str, err: Exception, frame: Frame) -> None:
        res.error = f"stage:{stage}:{type(err).__name__}"
        self._error(res.error, str(err), frame.sequence)
        res.latency_ms = (time.monotonic() - frame.timestamp) * 1e3
        self.stats.frame_done(res.latency_ms, res.stage_ms)

    def _error(self, reason: str, detail: str, sequence: int | None = None) -> None:
        self.stats.error(reason)
        self.log(f"frame {sequence}: {reason}: {detail}" if sequence is not None else f"{reason}: {detail}")
        if self.fieldlog is not None:
            self.fieldlog.record("event", kind="error", reason=reason, detail=detail, sequence=sequence)

    # --- outcomes -----------------------------------------------------------------------------
    def collect_outcomes(self) -> list:
        """What the sender and the controller said since the last call: counters, the selector's
        memory of sent spears, the field log's target records, a full controller's hold."""
        self._log_problems()
        if self.sender is None:
            return []
        arrived = self.sender.take_outcomes()
        for sent in arrived:
            self._outcome(sent)
        self.take_late_replies()
        self.take_cuts()
        return arrived

    def take_cuts(self) -> None:
        """The cuts the controller reported finished (or dropped uncut by an e-stop or a STOP): a
        finished one starts the selector's verification of its spear (gone in the next frames?)."""
        if self.client is None or not hasattr(self.client, "take_cuts_done"):
            return
        now = time.monotonic()
        for kind, ids in (("done", self.client.take_cuts_done()), ("aborted", self.client.take_cuts_aborted())):
            for wire_id in ids:
                target = self._awaiting_cut.pop(wire_id, None)
                if target is None:  # its outcome has not come back from the sender yet
                    self._cut_unmatched[wire_id] = kind
                    while len(self._cut_unmatched) > 256:
                        del self._cut_unmatched[next(iter(self._cut_unmatched))]
                    continue
                self._cut_reported(target, wire_id, kind, now)

    def _cut_reported(self, target, wire_id: int, kind: str, at: float) -> None:
        self.stats.add("cuts_done" if kind == "done" else "cuts_aborted")
        if kind == "done" and hasattr(self.selector, "cut_done"):
            self.selector.cut_done(target, at)
        if self.fieldlog is not None:
            self.fieldlog.record("event", kind=f"cut_{kind}", target_id=target.target_id, wire_id=wire_id,
                                 detail=f"target {target.target_id} (wire id {wire_id}): the controller reported "
                                 + ("its cut finished" if kind == "done" else "it dropped uncut (e-stop or STOP)"))

    def _awaits_cut(self, target, wire_id: int) -> None:
        kind = self._cut_unmatched.pop(wire_id, None)
        if kind is not None:  # reported before the sender's outcome came back
            self._cut_reported(target, wire_id, kind, time.monotonic())
            return
        self._awaiting_cut[wire_id] = target
        while len(self._awaiting_cut) > 256:  # a controller that never reports cuts: keep the newest
            del self._awaiting_cut[next(iter(self._awaiting_cut))]

    def _outcome(self, sent) -> None:
        target, outcome = sent.target, sent.outcome
        st = self.stats
        if outcome.attempts > 0:
            st.add("targets_sent")
            st.sent(sent.capture_to_send_ms)
        if outcome.acked or outcome.status == "dry_run" or (outcome.status == "gave_up" and outcome.attempts > 0):
            # acked, or sent and unanswered (its reply may be what was lost): either way the
            # controller may hold it, so the same spear is not sent again under a new id; a dry
            # run's answer stands for an acceptance, so a bench run chooses what a live one would
            self.selector.accepted(target)
        else:
            self.selector.released(target)  # not sent or refused: it may be chosen again
        if outcome.status == "gave_up" and outcome.attempts > 0:
            self._gave_up[outcome.wire_id] = target
            while len(self._gave_up) > 256:
                del self._gave_up[next(iter(self._gave_up))]
        if outcome.acked:
            st.add("targets_acked")
            if outcome.reason == "none":  # a live target in the controller's queue: its cut will be reported
                self._awaits_cut(target, outcome.wire_id)
        elif outcome.status == "dry_run":
            st.add("targets_dry_run")
        elif outcome.status == "rejected":
            st.add("targets_rejected")
        elif outcome.status == "not_sent":
            st.add("targets_held_back")
        if outcome.reason == "busy" and self.client is not None:
            # the controller's queue is full: wait until its status shows a free place
            self._busy_at_depth = self.client.status.queue_depth if self.client.status else 0
        self._log_target(target, outcome.wire_id, outcome.status, outcome.reason, outcome.attempts,
                         None if outcome.round_trip_s is None else round(outcome.round_trip_s * 1e3, 3),
                         capture_to_send_ms=round(sent.capture_to_send_ms, 3))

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
                self.stats.add("targets_acked")
                self.stats.add("targets_late_acked")
                if late.reason == "none":
                    self._awaits_cut(target, late.wire_id)
            else:
                self.stats.add("targets_rejected")
            self._log_target(target, late.wire_id, "acked" if late.accepted else "rejected",
                             "none" if late.accepted else late.reason, None, None, late=True,
                             after_give_up_ms=round(late.after_s * 1e3, 3))

    def _controller_full(self) -> bool:
        """After a `busy` answer, hold targets back until the controller's status shows its queue
        shorter than it was then (or idle), instead of offering it every frame's targets."""
        if self._busy_at_depth is None or self.client is None:
            return False
        st = self.client.status
        if st is None or st.queue_depth < self._busy_at_depth or st.state == "idle":
            self._busy_at_depth = None
            return False
        self.stats.add("frames_waiting_for_controller")
        return True

    def _log_target(self, target, wire_id, status, reason, attempts, rtt_ms, **extra) -> None:
        if self.fieldlog is not None:
            self.fieldlog.record("target", source=self.source[0], source_kind=self.source[1],
                                 target_id=target.target_id, wire_id=wire_id,
                                 frame=target.frame_sequence, position_m=[round(x, 5) for x in target.position_m],
                                 approach=[round(x, 4) for x in target.approach], radius_m=round(target.radius_m, 5),
                                 length_m=round(target.length_m, 4), confidence=round(target.confidence, 3),
                                 status=status, reason=reason, attempts=attempts, rtt_ms=rtt_ms, **extra)

    # --- the end ------------------------------------------------------------------------------
    def drain(self, timeout: float = 1.0) -> list:
        """Wait (up to `timeout`) for the outcomes of the targets handed over, and take them (the
        `Sent` outcomes that came, as `collect_outcomes` returns them)."""
        if self.sender is not None:
            self.sender.drain(timeout)
        return self.collect_outcomes()

    def close(self) -> None:
        """Stop the perception worker and the sender (nothing more goes to the bus from here)."""
        if self._pipeline is not None:
            self._pipeline.close()
        if self.sender is not None:
            self.sender.close()

    def summary(self, elapsed_s: float) -> dict:
        self.drain(0.5)
        self._log_problems()
        return self.stats.snapshot(elapsed_s).to_summary()
