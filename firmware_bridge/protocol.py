"""The end-effector message set: typed values <-> CAN frames, through the DBC (`ys3am.dbc`).

The DBC is the one description of the wire; cantools encodes and decodes it here and generates the
firmware's C from it. This module adds what a DBC cannot say:

- End-to-end protection on every message: byte 0 is a CRC-8/SAE-J1850 over the arbitration id (two
  bytes, little endian) and bytes 1..DLC-1; the low nibble of byte 1 is an alive counter (+1 mod 16
  per frame of one id from one sender). A receiver drops a frame whose CRC fails and treats a
  repeated counter as a duplicate.
- A cut target is 118 bits of payload, more than one classic 8-byte frame. It travels as four data
  parts and a commit under one multiplexed id (CUT_TARGET, `part` 0..4). The controller applies it
  whole or not at all: only when the four parts came in order with consecutive counters, all carry
  the same target_id and dry-run flag, and the commit's CRC-16 over their payload matches
  (`TargetAssembler`). A broken transfer is answered `malformed` once; its remaining parts are
  dropped until the next part 0, so one broken transfer never answers a retry of the same id.
- Dry run (bench test of a real controller with a non-live source): every CUT_TARGET frame of such
  a target has `dry_run` = 1 (byte 1, bit 7); the controller checks it like any target and answers
  TARGET_REPLY result `dry_run`, but must never move the arm for it.
  Why not ISO-TP or CAN FD: both would need the firmware to carry a transport stack or FD hardware;
  five classic frames need neither and a commissioning engineer can read each one in candump.
- SI units in every Python value; millimetres and milliradians only on the wire (DBC scaling).

`decode()` is total: any (id, bytes) either decodes to a typed message or raises `ProtocolError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import cantools

from firmware_bridge.integrity import crc8_sae_j1850, crc16_ccitt_false

DBC_PATH = Path(__file__).with_name("ys3am.dbc")

STOP_RESUME = 0x080
CUT_TARGET = 0x100
TARGET_REPLY = 0x110
CTRL_STATUS = 0x120
HOST_HEARTBEAT = 0x130

CONTROLLER_STATES = ("idle", "moving", "cutting", "done", "fault", "estop")
REJECT_REASONS = ("none", "unreachable", "busy", "stale", "malformed", "estop")
REPLY_RESULTS = ("accepted", "rejected", "dry_run")
HOST_STATES = ("ok", "degraded", "stopping")
COMMANDS = ("stop", "resume")
DATA_PARTS = 4
COMMIT_PART = 4

# SocketCAN error-frame classes (linux/can/error.h), carried in the id of an error frame.
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100


class ProtocolError(ValueError):
    """A frame that is not a valid message of this protocol. `kind` says why, for counting."""

    def __init__(self, kind: str, detail: str, target_id: int | None = None):
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.target_id = target_id


@dataclass(frozen=True)
class WireFrame:
    """One classic CAN frame as the transports carry it. `timestamp`: monotonic seconds at tx/rx."""

    arbitration_id: int
    data: bytes
    timestamp: float = 0.0
    is_error: bool = False


# --- typed messages (SI units) ----------------------------------------------------------------
@dataclass(frozen=True)
class StopResume:
    command: str  # "stop" | "resume"
    reason: int = 0


@dataclass(frozen=True)
class TargetReply:
    """`dry_run`: the answer to a dry-run target the controller would have taken (result 2: checked,
    not queued, never cut); `accepted` is then False."""

    target_id: int
    accepted: bool
    reason: str = "none"  # one of REJECT_REASONS
    queue_depth: int = 0
    dry_run: bool = False


@dataclass(frozen=True)
class ControllerStatus:
    state: str  # one of CONTROLLER_STATES
    current_target: int = 0
    error_code: int = 0
    queue_depth: int = 0
    cuts_done: int = 0


@dataclass(frozen=True)
class HostHeartbeat:
    host_state: str = "ok"
    uptime_s: int = 0


@dataclass(frozen=True)
class TargetPart:
    """One CUT_TARGET frame: its part number and its signals in wire units (mm, mrad, ms, %)."""

    target_id: int
    part: int
    signals: dict = field(default_factory=dict)
    dry_run: bool = False


@dataclass(frozen=True)
class WireTarget:
    """A cut target as the controller sees it (robot base frame, SI units)."""

    target_id: int
    position_m: tuple[float, float, float]
    approach: tuple[float, float, float]  # unit vector
    radius_m: float
    length_m: float
    confidence: float  # 0..1
    valid_for_s: float
    dry_run: bool = False  # a bench test: the controller must not act on it


@dataclass(frozen=True)
class Decoded:
    name: str
    counter: int
    message: object
    frame: WireFrame


@cache
def database() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DBC_PATH), strict=True)


def _e2e_crc(arbitration_id: int, payload: bytes) -> int:
    return crc8_sae_j1850(bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF)) + payload)


def _seal(arbitration_id: int, data: bytes) -> bytes:
    """Fill byte 0 with the E2E CRC over the id and bytes 1.."""
    return bytes((_e2e_crc(arbitration_id, data[1:]),)) + data[1:]


class AliveCounters:
    """The sender side of the alive counter: one 4-bit counter per arbitration id."""

    def __init__(self):
        self._next: dict[int, int] = {}

    def take(self, arbitration_id: int) -> int:
        c = self._next.get(arbitration_id, 0)
        self._next[arbitration_id] = (c + 1) & 0xF
        return c


class CounterCheck:
    """The receiver side: classifies each counter of one id as new, duplicate or after a gap."""

    def __init__(self):
        self._last: dict[int, int] = {}

    def classify(self, arbitration_id: int, counter: int) -> str:
        last = self._last.get(arbitration_id)
        self._last[arbitration_id] = counter
        if last is None or counter == (last + 1) & 0xF:
            return "new"
        if counter == last:
            return "duplicate"
        return "gap"

    def reset(self) -> None:
        self._last.clear()


def _encode(name: str, signals: dict, counter: int) -> WireFrame:
    msg = database().get_message_by_name(name)
    try:
        data = msg.encode({"crc": 0, "counter": counter, **signals}, scaling=False, strict=True)
    except (cantools.database.EncodeError, KeyError, ValueError) as err:
        raise ProtocolError("value", f"{name}: {err}") from None
    return WireFrame(msg.frame_id, _seal(msg.frame_id, bytes(data)))


def encode_message(message: object, counter: int) -> WireFrame:
    """One single-frame message (not a target: see `encode_target`)."""
    if isinstance(message, StopResume):
        return _encode("STOP_RESUME", {"command": COMMANDS.index(message.command), "reason": message.reason}, counter)
    if isinstance(message, TargetReply):
        if message.accepted and message.dry_run:
            raise ProtocolError("value", f"target {message.target_id}: a dry-run reply is never an acceptance")
        result = 2 if message.dry_run else 0 if message.accepted else 1
        return _encode("TARGET_REPLY", {"target_id": message.target_id, "result": result,
                                        "reason": REJECT_REASONS.index(message.reason),
                                        "queue_depth": min(message.queue_depth, 255)}, counter)
    if isinstance(message, ControllerStatus):
        return _encode("CTRL_STATUS", {"state": CONTROLLER_STATES.index(message.state),
                                       "current_target": message.current_target, "error_code": message.error_code,
                                       "queue_depth": min(message.queue_depth, 255),
                                       "cuts_done": message.cuts_done & 0xFFFF}, counter)
    if isinstance(message, HostHeartbeat):
        return _encode("HOST_HEARTBEAT", {"host_state": HOST_STATES.index(message.host_state),
                                          "uptime": min(int(message.uptime_s), 0xFFFF)}, counter)
    raise TypeError(f"not a single-frame message: {message!r}")


def _raw(value: float, scale: float) -> int:
    return int(round(value / scale))


def target_signals(t: WireTarget) -> list[dict]:
    """The four data parts of a target, in raw wire units (0.1 mm, mrad, 0.5 %, ms)."""
    x, y, z = (v * 1000.0 for v in t.position_m)
    ax, ay, az = t.approach
    norm = math.sqrt(ax * ax + ay * ay + az * az)
    if not norm > 0 or not math.isfinite(norm):
        raise ProtocolError("value", f"target {t.target_id}: approach {t.approach} is not a direction")
    ax, ay, az = ax / norm, ay / norm, az / norm
    values = (x, y, z, t.radius_m, t.length_m, t.confidence, t.valid_for_s)
    if not all(math.isfinite(v) for v in values):
        raise ProtocolError("value", f"target {t.target_id}: non-finite value")
    return [
        {"pos_x": _raw(x, 0.1), "pos_y": _raw(y, 0.1)},
        {"pos_z": _raw(z, 0.1), "radius": _raw(t.radius_m * 1000.0, 0.1),
         "confidence": _raw(max(0.0, min(1.0, t.confidence)) * 100.0, 0.5)},
        {"approach_az": int(round(math.atan2(ay, ax) * 1000.0)),
         "approach_el": int(round(math.asin(max(-1.0, min(1.0, az))) * 1000.0))},
        {"length": _raw(t.length_m * 1000.0, 0.1), "valid_for": max(0, min(0xFFFF, _raw(t.valid_for_s, 0.001)))},
    ]


def payload_crc(parts: list[bytes]) -> int:
    """CRC-16 over bytes 2..7 of the four data frames, in part order."""
    return crc16_ccitt_false(b"".join(p[2:8] for p in parts))


def encode_target(target: WireTarget, counters: AliveCounters) -> list[WireFrame]:
    """The five CUT_TARGET frames of one target (four data parts, then the commit)."""
    if not 0 <= target.target_id <= 0xFFFF:
        raise ProtocolError("value", f"target_id {target.target_id} does not fit 16 bits")
    frames = []
    head = {"target_id": target.target_id, "dry_run": int(bool(target.dry_run))}
    for part, signals in enumerate(target_signals(target)):
        frames.append(_encode("CUT_TARGET", {"part": part, **head, **signals}, counters.take(CUT_TARGET)))
    commit = {"part": COMMIT_PART, **head, "data_parts": DATA_PARTS,
              "payload_crc": payload_crc([f.data for f in frames])}
    frames.append(_encode("CUT_TARGET", commit, counters.take(CUT_TARGET)))
    return frames


# --- decoding ---------------------------------------------------------------------------------
def _choice(names: tuple[str, ...], raw: int, what: str) -> str:
    if not 0 <= raw < len(names):
        raise ProtocolError("value", f"{what} {raw} is not one of 0..{len(names) - 1}")
    return names[raw]


def decode(frame: WireFrame) -> Decoded:
    """Check E2E protection and decode; `ProtocolError` for anything that is not a valid message."""
    if frame.is_error:
        raise ProtocolError("error_frame", describe_error_frame(frame))
    try:
        msg = database().get_message_by_frame_id(frame.arbitration_id)
    except KeyError:
        raise ProtocolError("unknown_id", f"id 0x{frame.arbitration_id:03X} is not in the DBC") from None
    data = bytes(frame.data)
    if len(data) != msg.length:
        raise ProtocolError("dlc", f"{msg.name} needs {msg.length} bytes, got {len(data)}")
    if data[0] != _e2e_crc(frame.arbitration_id, data[1:]):
        raise ProtocolError("crc", f"{msg.name} CRC-8 mismatch")
    try:
        s = msg.decode(data, decode_choices=False, scaling=False)
    except Exception as err:  # cantools raises several types; every one is a bad frame here
        raise ProtocolError("malformed", f"{msg.name}: {err}") from None
    counter = int(s["counter"])
    if msg.name == "STOP_RESUME":
        m: object = StopResume(_choice(COMMANDS, s["command"], "command"), int(s["reason"]))
    elif msg.name == "TARGET_REPLY":
        result = _choice(REPLY_RESULTS, s["result"], "result")
        reason = _choice(REJECT_REASONS, s["reason"], "reason")
        m = TargetReply(int(s["target_id"]), result == "accepted", reason, int(s["queue_depth"]),
                        result == "dry_run")
    elif msg.name == "CTRL_STATUS":
        m = ControllerStatus(_choice(CONTROLLER_STATES, s["state"], "state"), int(s["current_target"]),
                             int(s["error_code"]), int(s["queue_depth"]), int(s["cuts_done"]))
    elif msg.name == "HOST_HEARTBEAT":
        m = HostHeartbeat(_choice(HOST_STATES, s["host_state"], "host_state"), int(s["uptime"]))
    else:  # CUT_TARGET
        part = int(s["part"])
        if part > COMMIT_PART:
            raise ProtocolError("value", f"CUT_TARGET part {part} is not 0..4", int(s["target_id"]))
        signals = {k: int(v) for k, v in s.items() if k not in ("crc", "counter", "part", "target_id", "dry_run")}
        m = TargetPart(int(s["target_id"]), part, signals, bool(s["dry_run"]))
    return Decoded(msg.name, counter, m, frame)


class TargetAssembler:
    """The controller side of a target: collects parts 0..3, applies the commit, all or nothing.

    `feed` returns the complete `WireTarget` on a valid commit, None while parts are pending, and
    raises ProtocolError("malformed", ..., target_id) when a sequence is broken (the half-built
    target is discarded; the controller answers `malformed` so the host retries). What is left of
    a broken transfer (frames of the answered target_id up to the next part 0) is dropped without
    another answer: a second `malformed` for the same id would be taken as the answer to its retry."""

    def __init__(self):
        self._reset()
        self._discarding: int | None = None  # target_id of a broken transfer whose rest is dropped

    def _reset(self) -> None:
        self._id: int | None = None
        self._frames: list[bytes] = []
        self._signals: dict = {}
        self._counter: int | None = None
        self._dry_run = False

    def feed(self, d: Decoded) -> WireTarget | None:
        p: TargetPart = d.message  # type: ignore[assignment]
        if p.part == 0:  # a new target always starts at part 0, abandoning any unfinished one
            self._reset()
            self._discarding = None
            self._id, self._counter, self._dry_run = p.target_id, d.counter, p.dry_run
            self._frames.append(d.frame.data)
            self._signals.update(p.signals)
            return None
        if self._id is None and p.target_id == self._discarding:
            return None  # the rest of a transfer already answered `malformed`
        expected_part = len(self._frames)
        broken = (self._id is None or p.target_id != self._id or self._counter is None
                  or d.counter != (self._counter + 1) & 0xF or p.dry_run != self._dry_run
                  or (p.part != expected_part and not (p.part == COMMIT_PART and expected_part == DATA_PARTS)))
        if broken:
            tid = self._id if self._id is not None else p.target_id
            self._reset()
            self._discarding = tid
            raise ProtocolError("malformed", f"target {tid}: part {p.part} out of sequence", tid)
        self._counter = d.counter
        if p.part < COMMIT_PART:
            self._frames.append(d.frame.data)
            self._signals.update(p.signals)
            return None
        frames, s, tid, dry_run = self._frames, self._signals, self._id, self._dry_run
        self._reset()
        if p.signals.get("data_parts") != DATA_PARTS or p.signals.get("payload_crc") != payload_crc(frames):
            self._discarding = tid
            raise ProtocolError("malformed", f"target {tid}: commit does not match its parts", tid)
        az, el = s["approach_az"] / 1000.0, s["approach_el"] / 1000.0
        direction = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
        return WireTarget(tid, (s["pos_x"] * 1e-4, s["pos_y"] * 1e-4, s["pos_z"] * 1e-4), direction,
                          s["radius"] * 1e-4, s["length"] * 1e-4, s["confidence"] * 0.005, s["valid_for"] * 1e-3,
                          dry_run)


# --- for people reading the bus ---------------------------------------------------------------
def describe_error_frame(frame: WireFrame) -> str:
    cls = frame.arbitration_id
    names = [n for bit, n in ((CAN_ERR_BUSOFF, "bus-off"), (CAN_ERR_CRTL, "controller problem"),
                              (CAN_ERR_PROT, "protocol violation"), (CAN_ERR_ACK, "no acknowledge"),
                              (CAN_ERR_BUSERROR, "bus error"), (CAN_ERR_RESTARTED, "controller restarted"))
             if cls & bit]
    return "error frame: " + (", ".join(names) or f"class 0x{cls:X}")


def describe(frame: WireFrame) -> str:
    """One line with names and physical values, like candump with the DBC applied."""
    data = frame.data.hex(" ").upper()
    head = f"{frame.timestamp:12.6f}  {frame.arbitration_id:03X}  [{len(frame.data)}]  {data:<23}"
    if frame.is_error:
        return f"{head}  {describe_error_frame(frame)}"
    try:
        d = decode(frame)
    except ProtocolError as err:
        return f"{head}  !! {err}"
    msg = database().get_message_by_frame_id(frame.arbitration_id)
    phys = msg.decode(frame.data, decode_choices=True, scaling=True)
    body = " ".join(f"{k}={_fmt(v)}{_unit(msg, k)}" for k, v in phys.items() if k != "crc")
    return f"{head}  {d.name:<14} {body}"


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _unit(msg, name: str) -> str:
    unit = msg.get_signal_by_name(name).unit
    return unit if unit else ""
