"""Links that carry protocol frames: CAN through python-can, serial through pyserial.

Shaped like python-can's own bus classes: the base `Link` owns what every link needs (the taps
that hand each frame in and out to the field log, counters, the send lock, error translation)
and each backend implements `_send_raw` / `_recv_raw`.

Serial carries exactly the CAN frames, so one codec serves both: each frame becomes a packet
`id (2 bytes LE; bit 15 = error frame) | dlc (1) | data | CRC-16/CCITT-FALSE (2 bytes LE, over
what precedes it)`, COBS-encoded and terminated by 0x00. A receiver that joins mid-stream or sees
line noise drops bytes up to the next 0x00 and counts the bad packet.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from firmware_bridge.integrity import CobsError, cobs_decode, cobs_encode, crc16_ccitt_false
from firmware_bridge.protocol import ProtocolError, WireFrame

Tap = Callable[[str, WireFrame], None]


class LinkError(RuntimeError):
    """The link itself failed (bus error on send, port gone, interface missing)."""


@dataclass(frozen=True)
class LinkSettings:
    """How to reach the controller. `transport` 'can' uses interface/channel/bitrate/fd;
    'serial' uses serial_url/baudrate (any pyserial URL: /dev/ttyACM0, loop://, a pty path)."""

    transport: str = "can"
    interface: str = "virtual"
    channel: str = "ys3am"
    bitrate: int = 500_000
    fd: bool = False
    serial_url: str = "/dev/ys3am-controller"
    baudrate: int = 1_000_000


SOFTWARE_CAN_INTERFACES = ("virtual", "udp_multicast")


def hardware_reason(settings: LinkSettings) -> str | None:
    """Why these settings may reach real hardware (a CAN adapter, a serial port), or None for a
    software-only link: python-can's `virtual` (one process) or `udp_multicast` (processes on one
    host), serial `loop://` or a pseudo-terminal (`/dev/pts/N`). The controller simulator runs
    only on a software link."""
    if settings.transport == "can":
        if settings.interface in SOFTWARE_CAN_INTERFACES:
            return None
        return (f"CAN interface {settings.interface}:{settings.channel} may be a real bus (software buses: "
                f"{', '.join(SOFTWARE_CAN_INTERFACES)})")
    url = settings.serial_url
    if url.startswith("loop://"):
        return None
    if not url.startswith(("/", ".")) and "://" in url:
        return f"serial URL {url} may reach a real controller (software: loop:// or a pty /dev/pts/N)"
    import os

    if os.path.realpath(url).startswith("/dev/pts/"):
        return None
    return f"serial port {url} is not a pseudo-terminal (/dev/pts/N): it may be a real controller"


class Link:
    """Base class: counters, taps (every frame in and out), a lock so threads can share a link.
    `hardware` is None for a software-only link, else why it may reach real hardware."""

    hardware: str | None = "unknown link type"

    def __init__(self, name: str):
        self.name = name
        self.counters: Counter = Counter()
        self._taps: list[Tap] = []
        self._send_lock = threading.Lock()
        self._closed = False

    def add_tap(self, tap: Tap) -> None:
        """`tap(direction, frame)` is called for every frame sent ('tx') and received ('rx')."""
        self._taps.append(tap)

    def _tap(self, direction: str, frame: WireFrame) -> None:
        for tap in self._taps:
            tap(direction, frame)

    def send(self, frame: WireFrame) -> None:
        frame = WireFrame(frame.arbitration_id, frame.data, time.monotonic(), frame.is_error)
        with self._send_lock:
            try:
                self._send_raw(frame)
            except LinkError:
                self.counters["tx_errors"] += 1
                raise
        self.counters["tx"] += 1
        self._tap("tx", frame)

    def recv(self, timeout: float) -> WireFrame | None:
        """The next frame (error frames included, flagged `is_error`), or None after `timeout` s."""
        frame = self._recv_raw(max(0.0, timeout))
        if frame is not None:
            self.counters["rx_error_frames" if frame.is_error else "rx"] += 1
            self._tap("rx", frame)
        return frame

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._close_raw()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # backends
    def _send_raw(self, frame: WireFrame) -> None:
        raise NotImplementedError

    def _recv_raw(self, timeout: float) -> WireFrame | None:
        raise NotImplementedError

    def _close_raw(self) -> None:
        pass


class WrappedLink(Link):
    """A link around another one (host-side fault injection, a record of what a simulator sent):
    frames pass through to `inner`, whose counters and taps see what really went on the wire;
    this link's taps see what its user sent. It may reach hardware exactly when `inner` may."""

    def __init__(self, inner: Link, name: str):
        super().__init__(name)
        self.inner = inner
        self.hardware = inner.hardware

    def _send_raw(self, frame: WireFrame) -> None:
        self.inner.send(frame)

    def _recv_raw(self, timeout: float) -> WireFrame | None:
        return self.inner.recv(timeout)

    def _close_raw(self) -> None:
        self.inner.close()


class CanLink(Link):
    """python-can: socketcan, pcan, slcan, virtual, udp_multicast ... (classic or FD frames)."""

    def __init__(self, settings: LinkSettings):
        import can

        super().__init__(f"can:{settings.interface}:{settings.channel}")
        self.hardware = hardware_reason(settings)
        self._can = can
        self._fd = settings.fd
        kwargs = {"interface": settings.interface, "channel": settings.channel, "fd": settings.fd}
        if settings.interface not in ("virtual", "udp_multicast"):
            kwargs["bitrate"] = settings.bitrate
        if settings.interface == "udp_multicast":
            kwargs.pop("fd")  # udp_multicast always carries FD-capable frames
        try:
            self._bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as err:
            raise LinkError(f"cannot open CAN {settings.interface}:{settings.channel}: {err}") from None

    def _send_raw(self, frame: WireFrame) -> None:
        msg = self._can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False,
                                is_error_frame=frame.is_error, is_fd=self._fd)
        try:
            self._bus.send(msg, timeout=0.05)
        except (self._can.CanError, OSError) as err:
            raise LinkError(f"CAN send failed: {err}") from None

    def _recv_raw(self, timeout: float) -> WireFrame | None:
        try:
            msg = self._bus.recv(timeout)
        except (self._can.CanError, OSError) as err:
            raise LinkError(f"CAN receive failed: {err}") from None
        if msg is None:
            return None
        return WireFrame(msg.arbitration_id, bytes(msg.data), time.monotonic(), bool(msg.is_error_frame))

    def _close_raw(self) -> None:
        self._bus.shutdown()


def encode_packet(frame: WireFrame) -> bytes:
    """A frame as one delimited serial packet."""
    if not 0 <= frame.arbitration_id <= 0x7FFF or len(frame.data) > 64:
        raise ProtocolError("value", f"frame 0x{frame.arbitration_id:X}/{len(frame.data)} bytes cannot be framed")
    head = (frame.arbitration_id | (0x8000 if frame.is_error else 0)).to_bytes(2, "little") + bytes((len(frame.data),))
    body = head + bytes(frame.data)
    return cobs_encode(body + crc16_ccitt_false(body).to_bytes(2, "little")) + b"\x00"


def decode_packet(packet: bytes) -> WireFrame:
    """One packet without its delimiter -> frame; ProtocolError('framing', ...) when it is not one."""
    try:
        raw = cobs_decode(packet)
    except CobsError as err:
        raise ProtocolError("framing", f"COBS: {err}") from None
    if len(raw) < 5:
        raise ProtocolError("framing", f"packet of {len(raw)} bytes is too short")
    body, crc = raw[:-2], int.from_bytes(raw[-2:], "little")
    if crc16_ccitt_false(body) != crc:
        raise ProtocolError("framing", "CRC-16 mismatch")
    ident, dlc = int.from_bytes(body[:2], "little"), body[2]
    if dlc != len(body) - 3:
        raise ProtocolError("framing", f"length byte {dlc} but {len(body) - 3} data bytes")
    return WireFrame(ident & 0x7FFF, bytes(body[3:]), 0.0, bool(ident & 0x8000))


class PacketSplitter:
    """Bytes from the line -> frames. Keeps partial packets between calls; bad packets are returned
    as ProtocolError values (not raised) so a reader can count them and go on."""

    MAX_PACKET = 2 * 64 + 16

    def __init__(self):
        self._buf = bytearray()
        self._discarding = False

    def feed(self, data: bytes) -> list[WireFrame | ProtocolError]:
        out: list[WireFrame | ProtocolError] = []
        for b in data:
            if b == 0:
                if self._discarding:
                    out.append(ProtocolError("framing", "oversized packet dropped"))
                elif self._buf:
                    try:
                        out.append(decode_packet(bytes(self._buf)))
                    except ProtocolError as err:
                        out.append(err)
                self._buf.clear()
                self._discarding = False
            elif not self._discarding:
                self._buf.append(b)
                if len(self._buf) > self.MAX_PACKET:
                    self._buf.clear()
                    self._discarding = True
        return out


class SerialLink(Link):
    """pyserial, any URL; COBS packets with a CRC-16 carrying the same frames as CAN."""

    def __init__(self, settings: LinkSettings):
        import serial

        super().__init__(f"serial:{settings.serial_url}")
        self.hardware = hardware_reason(settings)
        self._serial_mod = serial
        try:
            # write_timeout: a controller that stops reading must not block the heartbeat or shutdown
            self._port = serial.serial_for_url(settings.serial_url, baudrate=settings.baudrate, timeout=0.0,
                                               write_timeout=0.05)
        except (serial.SerialException, OSError, ValueError) as err:
            raise LinkError(f"cannot open serial {settings.serial_url}: {err}") from None
        self._splitter = PacketSplitter()
        self._pending: list[WireFrame] = []

    def _send_raw(self, frame: WireFrame) -> None:
        try:
            self._port.write(encode_packet(frame))
            self._port.flush()
        except (self._serial_mod.SerialException, OSError) as err:
            raise LinkError(f"serial write failed: {err}") from None

    def _recv_raw(self, timeout: float) -> WireFrame | None:
        deadline = time.monotonic() + timeout
        while not self._pending:
            try:
                self._port.timeout = max(0.0, deadline - time.monotonic())
                chunk = self._port.read(max(1, self._port.in_waiting))
            except (self._serial_mod.SerialException, OSError, TypeError) as err:
                raise LinkError(f"serial read failed: {err}") from None
            for item in self._splitter.feed(chunk):
                if isinstance(item, ProtocolError):
                    self.counters["framing_errors"] += 1
                else:
                    self._pending.append(item)
            if not self._pending and time.monotonic() >= deadline:
                return None
        f = self._pending.pop(0)
        return WireFrame(f.arbitration_id, f.data, time.monotonic(), f.is_error)

    def _close_raw(self) -> None:
        self._port.close()


def open_link(settings: LinkSettings) -> Link:
    if settings.transport == "can":
        return CanLink(settings)
    if settings.transport == "serial":
        return SerialLink(settings)
    raise LinkError(f"unknown transport {settings.transport!r}; expected 'can' or 'serial'")
