"""Host-side fault injection: a link that drops, corrupts, duplicates or reorders chosen frames the
host sends, so the controller's rejection of broken CUT_TARGET transfers is exercised end to end.

The controller simulator's own faults (`simulator.Faults`) act on what the controller sends; this
layer wraps the host's link (`FaultyLink(open_link(...), [FrameFault(...)])`) and acts on what the
host sends, before the bus. What the protocol says must follow (README, "A target is applied whole
or not at all"): a frame whose CRC fails is dropped, a repeated alive counter is a duplicate and
ignored, anything out of sequence is answered `malformed` once and the host retries; a lost commit
is never answered and the host retries after `ack_timeout_s`.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_bridge.protocol import CUT_TARGET, WireFrame
from firmware_bridge.transport import Link, WrappedLink

FAULT_KINDS = ("drop", "corrupt", "duplicate", "reorder")


def corrupt(frame: WireFrame, byte: int, mask: int) -> WireFrame:
    """`frame` with `data[byte]` XOR `mask`: any position, the CRC byte included."""
    if not 0 <= byte < len(frame.data):
        raise ValueError(f"byte {byte} is outside a {len(frame.data)}-byte frame")
    data = bytearray(frame.data)
    data[byte] ^= mask
    return WireFrame(frame.arbitration_id, bytes(data), frame.timestamp, frame.is_error)


def cut_target_part(frame: WireFrame) -> int | None:
    """The part number (byte 1, bits 4-6) of a CUT_TARGET frame, read raw so that it works on any frame."""
    if frame.arbitration_id != CUT_TARGET or len(frame.data) < 2:
        return None
    return (frame.data[1] >> 4) & 0x7


@dataclass
class FrameFault:
    """`kind` done to the frames of `arbitration_id` (CUT_TARGET parts: only part `part`, None for
    any), to the first `times` of them (0: every one). corrupt: XOR `mask` into byte `byte`;
    reorder: the frame goes out after the next frame of the same id. `hits` counts what it did."""

    kind: str
    part: int | None = None
    arbitration_id: int = CUT_TARGET
    byte: int = 0
    mask: int = 0x01
    times: int = 1
    hits: int = 0

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown host fault {self.kind!r}; kinds: {', '.join(FAULT_KINDS)}")
        if self.byte < 0 or not 1 <= self.mask <= 0xFF or self.times < 0:
            raise ValueError(f"fault {self.kind}: byte >= 0, mask 1..255 and times >= 0 (got {self.byte}, "
                             f"{self.mask}, {self.times})")

    def matches(self, frame: WireFrame) -> bool:
        if self.times and self.hits >= self.times:
            return False
        if frame.is_error or frame.arbitration_id != self.arbitration_id:
            return False
        return self.part is None or cut_target_part(frame) == self.part


class FaultyLink(WrappedLink):
    """The host's link with faults on what it sends (the first matching fault per frame applies).
    Its own taps see the frames as the host sent them; `inner`'s see what went on the bus."""

    def __init__(self, inner: Link, faults: list[FrameFault]):
        super().__init__(inner, f"faulty:{inner.name}")
        self.faults = list(faults)
        self._held: WireFrame | None = None

    def _send_raw(self, frame: WireFrame) -> None:
        out = self._apply(frame)
        held = self._held
        if held is not None and held is not frame and held.arbitration_id == frame.arbitration_id:
            self._held = None
            out.append(held)
        for f in out:
            self.inner.send(f)

    def _apply(self, frame: WireFrame) -> list[WireFrame]:
        fault = next((f for f in self.faults if f.matches(frame)), None)
        if fault is None:
            return [frame]
        fault.hits += 1
        self.counters[f"fault_{fault.kind}"] += 1
        if fault.kind == "drop":
            return []
        if fault.kind == "corrupt":
            return [corrupt(frame, fault.byte, fault.mask)]
        if fault.kind == "duplicate":
            return [frame, frame]
        self._held = frame  # reorder: after the next frame of this id
        return []

    def _close_raw(self) -> None:
        self._held = None
        super()._close_raw()
