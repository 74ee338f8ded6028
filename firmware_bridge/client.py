"""The runtime side of the link: sends cut targets and keeps the controller connection honest.

Rules it enforces (each one has a test):
- a target is put on the bus only if it is younger than `max_target_age_s` (from frame capture,
  `time.monotonic()` seconds) and inside the configured reachable workspace, checked again before
  every retry; the frames say how long the target stays valid (`valid_for`);
- one target at a time: send, wait `ack_timeout_s` for the reply to that target_id, retry at most
  `retries` times on silence or a `malformed` answer, then give up and say so;
- heartbeat to the controller at `heartbeat_hz`; the link is down until the controller's status
  (its heartbeat) is seen and again whenever it is silent for `link_timeout_s`; nothing is sent
  while it is down;
- an e-stop (controller status or a reply with reason estop) latches: no target goes out until
  `resume()` is called, whatever the controller reports meanwhile;
- a reply for a target it already gave up on (it came after the last try's `ack_timeout_s`, e.g. on
  a slow bus) is not taken as the answer to another target, but it is what the controller did:
  it is kept in `late_replies` (`take_late_replies()`), counted and reported as a `late_reply`
  event, so a target logged `gave_up` that the controller accepted is then logged as accepted;
- a safety refusal (`refuse()`: another controller joined a shared bus — see `own_controller` —
  or the controller accepted a dry-run target) latches for the life of the client: STOP is sent
  once, and no target goes out again, whatever `resume()` says;
- with `dry_run` every target carries the dry-run flag and its expected answer is `dry_run`
  (outcome status `dry_run`); without it the flag is never set;
- other replies for another target_id (duplicated or reordered) and frames with a repeated alive
  counter are ignored and counted; CRC failures are counted; error frames (bus errors, bus-off) and
  send failures are reported as events, never swallowed.
Every frame in and out passes the link's taps (`link.add_tap`), which is how the field log sees them.
"""

from __future__ import annotations

import random
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

from firmware_bridge.ownframes import OwnFrames
from firmware_bridge.protocol import (
    CAN_ERR_BUSOFF,
    CTRL_STATUS,
    HOST_HEARTBEAT,
    HOST_STATES,
    STOP_RESUME,
    TARGET_REPLY,
    AliveCounters,
    ControllerStatus,
    CounterCheck,
    HostHeartbeat,
    ProtocolError,
    StopResume,
    TargetReply,
    WireFrame,
    WireTarget,
    decode,
    describe_error_frame,
    encode_message,
    encode_target,
)
from firmware_bridge.transport import Link, LinkError
from firmware_bridge.worker import LinkWorker

_ids = {StopResume: STOP_RESUME, HostHeartbeat: HOST_HEARTBEAT}


def drain(items: deque) -> list:
    """Everything in a deque another thread appends to, oldest first, without a lock: popleft is
    atomic, and an item appended meanwhile is either taken now or left for the next call."""
    out = []
    while True:
        try:
            out.append(items.popleft())
        except IndexError:
            return out

@dataclass(frozen=True)
class Workspace:
    """Axis-aligned reachable box in the robot base frame, metres."""

    x_min: float = -0.35
    x_max: float = 0.35
    y_min: float = -0.35
    y_max: float = 0.35
    z_min: float = -0.75
    z_max: float = -0.25

    def contains(self, p: tuple[float, float, float]) -> bool:
        x, y, z = p
        return (self.x_min <= x <= self.x_max and self.y_min <= y <= self.y_max
                and self.z_min <= z <= self.z_max)

    def validate(self) -> None:
        for lo, hi, axis in ((self.x_min, self.x_max, "x"), (self.y_min, self.y_max, "y"),
                             (self.z_min, self.z_max, "z")):
            if not lo < hi:
                raise ValueError(f"workspace {axis}_min {lo} must be below {axis}_max {hi}")
            if not (-3.2 <= lo and hi <= 3.2):
                raise ValueError(f"workspace {axis} range [{lo}, {hi}] m does not fit the wire (+-3.2 m)")


@dataclass(frozen=True)
class ClientSettings:
    max_target_age_s: float = 0.25
    ack_timeout_s: float = 0.05
    retries: int = 2
    heartbeat_hz: float = 10.0
    link_timeout_s: float = 0.35
    workspace: Workspace = field(default_factory=Workspace)
    dry_run: bool = False  # flag every target: a bench test, the controller must not act on it


@dataclass(frozen=True)
class TargetOutcome:
    """What became of one target.

    status: 'acked' (controller queued it), 'dry_run' (a dry-run target the controller checked and
    did not act on), 'rejected' (controller said no: `reason` is its reason),
    'not_sent' (held back here: stale, out_of_reach, link_down, estop, interlock, invalid, bus_error),
    or 'gave_up' (sent `attempts` times, then no_answer, stale, link_down, estop, interlock or bus_error).
    `reason` is a code for counting; `detail` is for people."""

    status: str
    reason: str
    wire_id: int
    attempts: int
    round_trip_s: float | None = None
    detail: str = ""

    @property
    def acked(self) -> bool:
        return self.status == "acked"


@dataclass(frozen=True)
class LateReply:
    """The controller's answer to a target the client had already given up on."""

    wire_id: int
    accepted: bool
    reason: str  # the controller's reason ("none" when accepted)
    after_s: float  # seconds after the client gave up


class _Pending:
    def __init__(self, wire_id: int):
        self.wire_id = wire_id
        self.reply: TargetReply | None = None


class ControllerClient(LinkWorker):
    """Use as a context manager; `send_target` blocks for at most (1 + retries) * ack_timeout_s."""

    thread_name = "ys3am-bridge-client"

    def __init__(self, link: Link, settings: ClientSettings | None = None,
                 on_event: Callable[[str, str], None] | None = None):
        super().__init__(link)
        self.settings = settings or ClientSettings()
        self.settings.workspace.validate()
        self._on_event = on_event
        self._hooks: list[Callable[[str, str], None]] = []
        self.counters: Counter = Counter()
        self.events: deque = deque(maxlen=1000)
        self.status: ControllerStatus | None = None
        self._link_up = False
        self._estop = False
        self._refused: str | None = None
        # On a shared bus: what the in-process simulator sent. A controller frame not in it is another controller.
        self.own_controller: OwnFrames | None = None
        self._last_status = -1e9
        self._started = time.monotonic()
        self._tx_counters = AliveCounters()
        self._rx_check = CounterCheck()
        # Start at a random id so a restarted runtime does not reuse ids the controller still remembers.
        self._next_wire_id = random.randint(1, 0xFFFF)
        self._pending: _Pending | None = None
        self._gave_up: dict[int, float] = {}  # wire_id -> when the client gave up on it (the last 256)
        self.late_replies: deque = deque(maxlen=1000)  # LateReply, until take_late_replies()
        # Cuts, from CTRL_STATUS's cuts_done counter: the controller works through its queue in the
        # order it accepted, so each step of the counter is the oldest accepted target not yet cut.
        self._to_cut: deque[int] = deque()  # wire ids accepted (live targets), cut not yet reported
        self._cuts_seen: int | None = None  # cuts_done of the last status (None: no status yet)
        self.cuts_done: deque = deque(maxlen=1000)  # wire ids whose cut the controller finished
        self.cuts_aborted: deque = deque(maxlen=1000)  # wire ids accepted, then dropped by an e-stop/stop
        self._cond = threading.Condition()
        self._target_lock = threading.Lock()
        self._tx_lock = threading.Lock()  # the alive counters are shared by the worker and the caller
        self._gate = threading.RLock()  # held from the latch check to the end of each target frame's send
        # What the host heartbeat reports: `health()` when set (asked at every beat, so a stuck caller
        # shows even though this thread still runs), else `host_state`; "stopping" once `stopping()`.
        self.host_state = "ok"
        self.health: Callable[[], str] | None = None
        self._stopping = False

    @property
    def link_up(self) -> bool:
        return self._link_up

    @property
    def estop_latched(self) -> bool:
        return self._estop

    @property
    def refused(self) -> str | None:
        """Why a safety refusal stopped all targets (None: none did)."""
        return self._refused

    def wait_link_up(self, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self._link_up, timeout)

    # --- commands --------------------------------------------------------------------------
    def stop(self, reason: int = 0) -> None:
        """Tell the controller to abort motion and clear its queue (also sent on shutdown)."""
        self._send_message(StopResume("stop", reason))
        self._abort_cuts()

    def stopping(self) -> None:
        """The host is shutting down: from now on (and at once) the heartbeat says `stopping`."""
        self._stopping = True
        self._beat()

    def resume(self) -> None:
        """The operator's explicit resume: clears the e-stop latch and asks the controller to resume."""
        with self._cond:
            self._estop = False
        self._event("resume", "e-stop latch cleared by resume()")
        self._send_message(StopResume("resume"))

    def latch_estop(self, why: str) -> None:
        """Latch an e-stop from outside (one that outlived a restart): nothing is sent until `resume()`."""
        self._latch_estop(why)

    def refuse(self, why: str) -> None:
        """A safety refusal: from now on no target goes out (a transfer on its way stops at its next
        frame), STOP is sent once, the `interlock_refused` event says why. Nothing clears it but a restart."""
        with self._cond:
            if self._refused is not None:
                return
            self._refused = why
            self._cond.notify_all()
        with self._gate:  # a target frame on its way when the flag was set has gone out now; no other will
            pass
        self.counters["interlock_refusals"] += 1
        self._event("interlock_refused", f"{why}; no more targets are sent (STOP sent)")
        self._send_message(StopResume("stop"))
        self._abort_cuts()

    def current_host_state(self) -> str:
        if self._stopping:
            return "stopping"
        if self.health is None:
            return self.host_state
        try:
            state = self.health()
        except Exception:  # noqa: BLE001 - a failing health check is itself a sign of trouble
            self.counters["health_errors"] += 1
            return "degraded"
        return state if state in HOST_STATES else "degraded"

    def _beat(self) -> None:
        self._send_message(HostHeartbeat(self.current_host_state(), int(time.monotonic() - self._started)))

    def send_target(self, target) -> TargetOutcome:
        """`target`: a ys3am_edge.types.CutTarget (robot frame), or anything with the same fields."""
        s = self.settings
        with self._target_lock:
            wire_id = self._next_wire_id
            self._next_wire_id = wire_id % 0xFFFF + 1
            attempts = 0
            while True:
                held = self._hold_back_reason(target)
                if held is not None:
                    status = "not_sent" if attempts == 0 else "gave_up"
                    return self._outcome(status, held, wire_id, attempts)
                if attempts > s.retries:
                    return self._outcome("gave_up", "no_answer", wire_id, attempts,
                                         detail=f"no acceptance after {attempts} attempts")
                age = time.monotonic() - target.capture_time
                wt = WireTarget(wire_id, tuple(target.position_m), tuple(target.approach), target.radius_m,
                                target.length_m, target.confidence, max(0.0, s.max_target_age_s - age), s.dry_run)
                try:
                    with self._tx_lock:
                        frames = encode_target(wt, self._tx_counters)
                except ProtocolError as err:
                    return self._outcome("not_sent", "invalid", wire_id, attempts, detail=str(err))
                pending = _Pending(wire_id)
                with self._cond:
                    self._pending = pending
                attempts += 1
                t0 = time.monotonic()
                try:
                    for f in frames:
                        with self._gate:  # `refuse` waits for this frame: none goes out after its event
                            if self._estop or self._refused or not self._link_up:  # latched meanwhile
                                break
                            self.link.send(f)
                except LinkError as err:
                    self._event("bus_error", str(err))
                    return self._outcome("not_sent" if attempts == 1 else "gave_up", "bus_error", wire_id, attempts,
                                         detail=str(err))
                with self._cond:
                    self._cond.wait_for(lambda p=pending: p.reply is not None or self._estop or self._refused,
                                        s.ack_timeout_s)
                    self._pending = None
                    if pending.reply is None:  # unanswered: a reply from now on (no try waiting) is late
                        self._gave_up[wire_id] = time.monotonic()
                reply = pending.reply
                if reply is None:
                    self.counters["ack_timeouts"] += 1
                    continue
                rtt = time.monotonic() - t0
                if reply.dry_run:
                    if s.dry_run:
                        return self._outcome("dry_run", "none", wire_id, attempts, rtt)
                    return self._outcome("rejected", "dry_run", wire_id, attempts, rtt,
                                         detail="the controller answered dry_run to a live target: not queued")
                if reply.accepted:
                    if s.dry_run:  # `_handle` has sent STOP and refused everything from now on
                        return self._outcome("acked", "dry_run_ignored", wire_id, attempts, rtt,
                                             detail="the controller queued a dry-run target")
                    return self._outcome("acked", "none", wire_id, attempts, rtt)
                if reply.reason == "malformed":
                    continue
                return self._outcome("rejected", reply.reason, wire_id, attempts, rtt)

    def _hold_back_reason(self, target) -> str | None:
        if self._refused is not None:
            return "interlock"
        if self._estop:
            return "estop"
        if not self._link_up:
            return "link_down"
        age = time.monotonic() - target.capture_time
        if age > self.settings.max_target_age_s:
            return "stale"
        if age < -0.01:  # captured "in the future": a clock mix-up, so its age cannot be trusted
            return "invalid"
        if not self.settings.workspace.contains(tuple(target.position_m)):
            return "out_of_reach"
        return None

    def take_late_replies(self) -> list[LateReply]:
        """The late replies that came since the last call (oldest first)."""
        return drain(self.late_replies)

    def take_cuts_done(self) -> list[int]:
        """Wire ids of the accepted targets whose cut the controller reported finished since the last
        call (its status's cuts_done counter), oldest first."""
        return drain(self.cuts_done)

    def take_cuts_aborted(self) -> list[int]:
        """Wire ids of accepted targets the controller dropped uncut (an e-stop or a STOP clears its
        queue) since the last call."""
        return drain(self.cuts_aborted)

    def wait_cuts_reported(self, timeout: float) -> bool:
        """Wait until every accepted target's cut was reported finished (or aborted); whether it was."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._to_cut, timeout)

    def _queued_for_cut(self, wire_id: int) -> None:
        """An acceptance of a live target (called on the receiving thread, in bus order, so that a
        cut reported right after its acceptance finds it queued). Retries reuse the id: once only."""
        if self.settings.dry_run:
            return
        with self._cond:
            if wire_id not in self._to_cut:
                self._to_cut.append(wire_id)

    def _count_cuts(self, status: ControllerStatus) -> None:
        with self._cond:  # an RLock: `_abort_cuts` takes it again
            if status.state in ("estop", "fault"):  # the controller aborted and cleared its queue
                self._abort_cuts()
            elif self._cuts_seen is not None:
                n = (status.cuts_done - self._cuts_seen) % 0x10000
                for _ in range(min(n, len(self._to_cut))):
                    self.cuts_done.append(self._to_cut.popleft())
            self._cuts_seen = status.cuts_done
            self._cond.notify_all()

    def _abort_cuts(self) -> None:
        with self._cond:
            self.cuts_aborted.extend(self._to_cut)
            self._to_cut.clear()
            self._cond.notify_all()

    def _outcome(self, status: str, reason: str, wire_id: int, attempts: int, rtt: float | None = None,
                 detail: str = "") -> TargetOutcome:
        with self._cond:
            if status == "gave_up" and attempts > 0:  # on the bus: the controller may still answer it
                self._gave_up[wire_id] = time.monotonic()
                while len(self._gave_up) > 256:
                    del self._gave_up[next(iter(self._gave_up))]
            else:  # answered (or never sent): no reply to it is a late answer
                self._gave_up.pop(wire_id, None)
        self.counters[f"targets_{status}"] += 1
        if status != "acked":
            self.counters[f"targets_{status}_{reason}"] += 1
        return TargetOutcome(status, reason, wire_id, attempts, rtt, detail or reason)

    # --- background: heartbeat out, everything in ------------------------------------------
    def _send_message(self, message) -> bool:
        with self._tx_lock:
            frame = encode_message(message, self._tx_counters.take(_ids[type(message)]))
            return self._send(frame)

    def _send(self, frame: WireFrame) -> bool:
        try:
            self.link.send(frame)
            return True
        except LinkError as err:
            self._event("bus_error", str(err))
            return False

    def add_event_hook(self, hook: Callable[[str, str], None]) -> None:
        """Another `hook(kind, detail)` for every event (after the one given at construction)."""
        self._hooks.append(hook)

    def _event(self, kind: str, detail: str) -> None:
        self.counters[f"event_{kind}"] += 1
        self.events.append((time.monotonic(), kind, detail))
        for hook in ([self._on_event] if self._on_event is not None else []) + self._hooks:
            try:
                hook(kind, detail)
            except Exception:  # noqa: BLE001 - a logging hook must not take the link down
                self.counters["hook_errors"] += 1

    def _work(self) -> None:
        while self._running:
            try:
                self._run_until_error()
            except Exception as err:  # noqa: BLE001 - this thread must outlive any bug or odd frame
                self.counters["worker_errors"] += 1
                self._set_link(False, f"client worker error: {type(err).__name__}: {err}")
                self._event("worker_error", f"{type(err).__name__}: {err}")
                time.sleep(0.05)

    def _run_until_error(self) -> None:
        period = 1.0 / self.settings.heartbeat_hz
        next_beat = time.monotonic()
        while self._running:
            now = time.monotonic()
            if now >= next_beat:
                self._beat()
                next_beat = max(next_beat + period, now)
            if self._link_up and now - self._last_status > self.settings.link_timeout_s:
                self._set_link(False, f"no controller status for {now - self._last_status:.2f} s")
            try:
                frame = self.link.recv(min(0.01, max(0.0, next_beat - time.monotonic())))
            except LinkError as err:
                self._event("bus_error", str(err))
                time.sleep(0.05)
                continue
            if frame is not None:
                self._handle(frame)

    def _set_link(self, up: bool, why: str) -> None:
        with self._cond:
            if self._link_up == up:
                return
            self._link_up = up
            if not up:
                self._rx_check.reset()
            self._cond.notify_all()
        self._event("link_up" if up else "link_down", why)

    def _latch_estop(self, why: str) -> None:
        with self._cond:
            if self._estop:
                return
            self._estop = True
            self._cond.notify_all()
        self._event("estop", why)
        self._abort_cuts()  # an e-stop aborts the controller's motion and clears its queue

    def _handle(self, frame: WireFrame) -> None:
        if frame.is_error:
            if frame.arbitration_id & CAN_ERR_BUSOFF:
                self.counters["bus_off"] += 1
                self._event("bus_off", describe_error_frame(frame))
                self._set_link(False, "bus-off")
            else:
                self.counters["bus_errors"] += 1
                self._event("bus_error", describe_error_frame(frame))
            return
        if frame.arbitration_id not in (CTRL_STATUS, TARGET_REPLY):
            return  # our own traffic echoed, or another node's
        own = self.own_controller
        if own is not None and not own.claim(frame):  # a controller frame our simulator never sent
            self.counters["rx_foreign_controller"] += 1
            what = "heartbeat (CTRL_STATUS)" if frame.arbitration_id == CTRL_STATUS else "TARGET_REPLY"
            self.refuse(f"another controller joined {self.link.name} (a {what} not from the in-process simulator)")
            return
        try:
            d = decode(frame)
        except ProtocolError as err:
            self.counters[f"rx_{err.kind}"] += 1
            return
        if self._rx_check.classify(frame.arbitration_id, d.counter) == "duplicate":
            self.counters["rx_duplicates"] += 1
            return
        if isinstance(d.message, ControllerStatus):
            self.status = d.message
            self._last_status = time.monotonic()
            self._count_cuts(d.message)
            if d.message.state == "estop":
                self._latch_estop("controller reports e-stop")
            self._set_link(True, f"controller status {d.message.state}")
        elif isinstance(d.message, TargetReply):
            reply = d.message
            if reply.accepted and self.settings.dry_run:
                self.refuse(f"the controller queued dry-run target {reply.target_id}: it does not honour the "
                            "dry-run flag")
            if reply.reason == "estop":
                self._latch_estop(f"target {reply.target_id} rejected: e-stop")
            with self._cond:
                p = self._pending
                if p is not None and p.reply is None and reply.target_id == p.wire_id:
                    if reply.accepted and not reply.dry_run:
                        self._queued_for_cut(reply.target_id)
                    p.reply = reply
                    self._cond.notify_all()
                    return
                gave_up_at = self._gave_up.pop(reply.target_id, None) if reply.reason != "malformed" else None
            if gave_up_at is not None:
                if reply.accepted and not reply.dry_run:
                    self._queued_for_cut(reply.target_id)
                late = LateReply(reply.target_id, reply.accepted, "dry_run" if reply.dry_run else reply.reason,
                                 time.monotonic() - gave_up_at)
                self.late_replies.append(late)
                self.counters["late_replies_" + ("accepted" if reply.accepted else "rejected")] += 1
                self._event("late_reply", f"target {reply.target_id} "
                            f"{'accepted' if reply.accepted else 'rejected (' + reply.reason + ')'} by the "
                            f"controller {late.after_s:.3f} s after this side gave up")
                return
            self.counters["rx_unexpected_replies"] += 1
