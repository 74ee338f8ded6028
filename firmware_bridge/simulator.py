"""The end-effector controller's stand-in: speaks the protocol of `ys3am.dbc` and misbehaves on demand.

It behaves like the firmware should: it assembles targets all-or-nothing (`TargetAssembler`),
rejects what it cannot reach, what arrived after its `valid_for`, what does not fit its queue, and
everything while e-stopped; it works through its queue one cut per `cycle_time_s` (a delta-arm
asparagus harvester reports 3.44 s per spear) reporting moving -> cutting -> done; it reports its
status at `heartbeat_hz` and on every change; it stops when told, and aborts and clears its queue
when the host's heartbeat is lost. An e-stop holds until the button is released (fault cleared)
and the host sends resume. A dry-run target (the `dry_run` flag on its frames) is checked like any
other and answered `dry_run` when it would have been accepted, but never queued or cut
(`dry_run_targets`).

Faults (switch them while it runs, `set_fault`): drop / corrupt_crc / duplicate are probabilities
per outgoing frame (corrupt_crc changes byte `corrupt_byte`, 0..7, or a random one with -1),
reorder swaps outgoing frames in pairs, delay_s processes every incoming frame that late, silent
stops the status heartbeat, reject answers every target with that reason, estop presses the
e-stop, bus_off sends a bus-off error frame and then neither sends nor receives. Faults on what
the host sends are `firmware_bridge.faults.FaultyLink`.
"""

from __future__ import annotations

import random
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field, fields

from firmware_bridge.client import Workspace
from firmware_bridge.faults import corrupt
from firmware_bridge.protocol import (
    CAN_ERR_BUSOFF,
    CAN_ERR_RESTARTED,
    CUT_TARGET,
    HOST_HEARTBEAT,
    REJECT_REASONS,
    STOP_RESUME,
    AliveCounters,
    ControllerStatus,
    CounterCheck,
    ProtocolError,
    TargetAssembler,
    TargetReply,
    WireFrame,
    WireTarget,
    decode,
    encode_message,
)
from firmware_bridge.transport import Link, LinkError
from firmware_bridge.worker import LinkWorker

HOST_LOST = 1


@dataclass
class Faults:
    drop: float = 0.0
    corrupt_crc: float = 0.0
    corrupt_byte: int = 0  # which byte corrupt_crc changes; -1: a random one per frame
    duplicate: float = 0.0
    reorder: bool = False
    delay_s: float = 0.0
    silent: bool = False
    reject: str = ""
    estop: bool = False
    bus_off: bool = False


FAULT_NAMES = tuple(f.name for f in fields(Faults))
FRAME_BYTES = 8  # what the simulator sends (CTRL_STATUS, TARGET_REPLY) is 8 bytes long


def _corrupt_byte(value: int) -> int:
    if not -1 <= value < FRAME_BYTES:
        raise ValueError(f"fault corrupt_byte={value} must be a byte position 0..{FRAME_BYTES - 1}, or -1 for a "
                         "random one")
    return value


def parse_fault(text: str) -> tuple[str, object]:
    """'drop=0.2', 'silent', 'reject=busy' -> (name, value); ValueError with the allowed names."""
    name, _, value = text.partition("=")
    name = name.strip().replace("-", "_")
    kinds = {f.name: f.type for f in fields(Faults)}
    if name not in kinds:
        raise ValueError(f"unknown fault {name!r}; faults: {', '.join(FAULT_NAMES)}")
    kind = kinds[name]
    if kind in ("bool", bool):
        return name, value.strip().lower() not in ("0", "false", "off", "no") if value else True
    if kind in ("int", int):
        try:
            return name, _corrupt_byte(int(value))
        except ValueError as err:
            raise ValueError(str(err) if "corrupt_byte=" in str(err) else
                             f"fault {name} needs an integer, e.g. {name}=3") from None
    if kind in ("str", str):
        reason = value.strip() or "busy"
        if reason not in REJECT_REASONS[1:]:
            raise ValueError(f"reject={reason!r}; reasons: {', '.join(REJECT_REASONS[1:])}")
        return name, reason
    try:
        v = float(value)
    except ValueError:
        raise ValueError(f"fault {name} needs a number, e.g. {name}=0.2") from None
    if name != "delay_s" and not 0.0 <= v <= 1.0:
        raise ValueError(f"fault {name}={v} is a probability in [0, 1]")
    if name == "delay_s" and not 0.0 <= v <= 10.0:
        raise ValueError(f"fault delay_s={v} must be in [0, 10] s")
    return name, v


@dataclass(frozen=True)
class SimulatorSettings:
    workspace: Workspace = field(default_factory=Workspace)
    cycle_time_s: float = 3.44
    queue_size: int = 4
    heartbeat_hz: float = 10.0
    host_timeout_s: float = 0.5
    seed: int = 0


class ControllerSimulator(LinkWorker):
    """Run it in a thread (`start`/`close`, or a `with` block) or in the foreground (`run`)."""

    thread_name = "ys3am-controller-sim"

    def _work(self) -> None:
        self.run()

    def __init__(self, link: Link, settings: SimulatorSettings | None = None, faults: Faults | None = None):
        if link.hardware is not None:  # a stand-in must never answer in place of (or beside) a real arm
            link.close()
            raise LinkError(f"the controller simulator never opens a hardware interface: {link.hardware}")
        super().__init__(link)
        self.settings = settings or SimulatorSettings()
        self.faults = faults or Faults()
        self.counters: Counter = Counter()
        self.accepted: list[WireTarget] = []
        self.dry_run: list[WireTarget] = []  # dry-run targets answered `dry_run`: never queued, never cut
        self._rng = random.Random(self.settings.seed)
        self._tx = AliveCounters()
        self._assembler = TargetAssembler()
        self._rx_check = CounterCheck()
        self._queue: deque[tuple[WireTarget, float]] = deque()
        self._recent_ids: deque[int] = deque(maxlen=64)
        self._current: tuple[WireTarget, float] | None = None
        self._state = "idle"
        self._error = 0
        self._cuts = 0
        self._estop = False
        self._was_bus_off = False
        self._host_seen = -1.0
        self.host_state: str | None = None  # the last host state its heartbeat reported
        self._inbox: deque[tuple[float, WireFrame]] = deque()
        self._held: tuple[float, WireFrame] | None = None
        self._lock = threading.Lock()

    def set_fault(self, name: str, value: object) -> None:
        if name not in FAULT_NAMES:
            raise ValueError(f"unknown fault {name!r}; faults: {', '.join(FAULT_NAMES)}")
        if name == "corrupt_byte":
            _corrupt_byte(value)
        with self._lock:
            setattr(self.faults, name, value)

    def clear_faults(self) -> None:
        with self._lock:
            self.faults = Faults()

    @property
    def state(self) -> str:
        return self._state

    def run(self, duration_s: float | None = None) -> None:
        self._running = True
        end = None if duration_s is None else time.monotonic() + duration_s
        period = 1.0 / self.settings.heartbeat_hz
        next_beat = time.monotonic()
        last_sent_state: tuple | None = None
        while self._running and (end is None or time.monotonic() < end):
            now = time.monotonic()
            with self._lock:
                self._bus_off_transition()
                self._estop_transition()
                self._check_host(now)
                self._advance_motion(now)
                state = self._status()
                if now >= next_beat or (state != last_sent_state):
                    if not self.faults.silent:
                        self._emit(encode_message(state, self._tx.take(0x120)))
                    last_sent_state = state
                    if now >= next_beat:
                        next_beat = max(next_beat + period, now)
                while self._inbox and self._inbox[0][0] <= now:
                    self._process(self._inbox.popleft()[1], now)
                if self._held is not None and now - self._held[0] > 0.02:
                    self._put(self._held[1])
                    self._held = None
            try:
                frame = None if self.faults.bus_off else self.link.recv(0.002)
            except LinkError:
                self.counters["link_errors"] += 1
                frame = None
            if self.faults.bus_off:
                time.sleep(0.005)
            if frame is not None:
                with self._lock:
                    self._inbox.append((time.monotonic() + self.faults.delay_s, frame))

    # --- behaviour -----------------------------------------------------------------------
    def _status(self) -> ControllerStatus:
        current = self._current[0].target_id if self._current else 0
        return ControllerStatus(self._state, current, self._error, len(self._queue), self._cuts)

    def _abort(self) -> None:
        self._queue.clear()
        self._recent_ids.clear()
        self._current = None
        if self._state not in ("estop", "fault"):
            self._state = "idle"

    def _estop_transition(self) -> None:
        if self.faults.estop and not self._estop:
            self._estop = True
            self._abort()
            self._state = "estop"
            self.counters["estops"] += 1

    def _bus_off_transition(self) -> None:
        if self.faults.bus_off and not self._was_bus_off:
            self._was_bus_off = True
            self._put(WireFrame(CAN_ERR_BUSOFF, bytes(8), is_error=True))  # the last thing it says
        elif not self.faults.bus_off and self._was_bus_off:
            self._was_bus_off = False
            self._put(WireFrame(CAN_ERR_RESTARTED, bytes(8), is_error=True))

    def _check_host(self, now: float) -> None:
        lost = self._host_seen > 0 and now - self._host_seen > self.settings.host_timeout_s
        if lost and self._error != HOST_LOST:
            self._error = HOST_LOST
            self._abort()
            self._rx_check.reset()  # a restarted host counts from 0 again: its first frame is not a duplicate
            self._assembler = TargetAssembler()
            self.counters["host_lost"] += 1
        elif not lost and self._error == HOST_LOST:
            self._error = 0

    def _advance_motion(self, now: float) -> None:
        if self._state in ("estop", "fault"):
            return
        cycle = self.settings.cycle_time_s
        if self._current is None and self._queue:
            self._current = (self._queue.popleft()[0], now)
        while self._current is not None and now - self._current[1] >= cycle:  # cuts finished since last look
            self._cuts += 1
            started = self._current[1] + cycle
            self._current = (self._queue.popleft()[0], started) if self._queue else None
        if self._current is None:
            self._state = "idle"
            return
        t = (now - self._current[1]) / cycle
        self._state = "moving" if t < 0.45 else "cutting" if t < 0.85 else "done"

    def _process(self, frame: WireFrame, now: float) -> None:
        if frame.is_error:
            return
        try:
            d = decode(frame)
        except ProtocolError as err:
            self.counters[f"rx_{err.kind}"] += 1
            return
        if self._rx_check.classify(frame.arbitration_id, d.counter) == "duplicate":
            self.counters["rx_duplicates"] += 1  # CAN may deliver a frame twice: apply it once
            return
        if frame.arbitration_id == HOST_HEARTBEAT:
            self._host_seen = now
            self.host_state = d.message.host_state
        elif frame.arbitration_id == STOP_RESUME:
            if d.message.command == "stop":
                self.counters["stops"] += 1
                self._abort()
            elif self._estop and not self.faults.estop:
                self._estop = False
                self._state = "idle"
                self.counters["resumes"] += 1
        elif frame.arbitration_id == CUT_TARGET:
            try:
                target = self._assembler.feed(d)
            except ProtocolError as err:
                self.counters["rx_malformed_targets"] += 1
                self._reply(TargetReply(err.target_id or 0, False, "malformed", len(self._queue)))
                return
            if target is not None:
                self._reply(self._judge(target, frame.timestamp, now))

    def _judge(self, t: WireTarget, received: float, now: float) -> TargetReply:
        def no(reason: str) -> TargetReply:
            self.counters[f"rejected_{reason}"] += 1
            return TargetReply(t.target_id, False, reason, len(self._queue))

        if self._estop or self._state == "estop":
            return no("estop")
        if not t.dry_run and t.target_id in self._recent_ids:  # a retry of one queued: answer, never cut twice
            self.counters["repeated_targets"] += 1
            return TargetReply(t.target_id, True, "none", len(self._queue))
        if self.faults.reject:
            return no(self.faults.reject)
        if now - received > t.valid_for_s:
            return no("stale")
        if not self.settings.workspace.contains(t.position_m):
            return no("unreachable")
        if self._error == HOST_LOST or len(self._queue) >= self.settings.queue_size:
            return no("busy")
        if t.dry_run:  # a bench test: what it would have done, and never a motion
            self.dry_run.append(t)
            self.counters["dry_run_targets"] += 1
            return TargetReply(t.target_id, False, "none", len(self._queue), dry_run=True)
        self._recent_ids.append(t.target_id)
        self._queue.append((t, now))
        self.accepted.append(t)
        self.counters["accepted"] += 1
        return TargetReply(t.target_id, True, "none", len(self._queue))

    def _reply(self, reply: TargetReply) -> None:
        frame = encode_message(reply, self._tx.take(0x110))
        self._emit(frame)
        if self._rng.random() < self.faults.duplicate:
            self._emit(frame)

    # --- the faulty wire -----------------------------------------------------------------
    def _emit(self, frame: WireFrame) -> None:
        f = self.faults
        if f.bus_off:
            return
        if self._rng.random() < f.drop:
            self.counters["dropped"] += 1
            return
        if self._rng.random() < f.corrupt_crc:
            byte = self._rng.randrange(len(frame.data)) if f.corrupt_byte < 0 else f.corrupt_byte
            frame = corrupt(frame, byte, 0x5A)
            self.counters["corrupted"] += 1
        if f.reorder:
            if self._held is None:
                self._held = (time.monotonic(), frame)
                return
            held, self._held = self._held[1], None
            self._put(frame)
            self._put(held)
            self.counters["reordered"] += 1
            return
        self._put(frame)

    def _put(self, frame: WireFrame) -> None:
        try:
            self.link.send(frame)
        except LinkError:
            self.counters["link_errors"] += 1
