"""sd_notify without libsystemd: READY=1, STATUS=..., WATCHDOG=1, STOPPING=1 to $NOTIFY_SOCKET.

Does nothing when not started by systemd (no NOTIFY_SOCKET). The watchdog interval is half of
$WATCHDOG_USEC (when $WATCHDOG_PID is unset or ours), as sd_watchdog_enabled() recommends."""

from __future__ import annotations

import os
import socket
import time
from collections import deque


class Notifier:
    def __init__(self, environ=None):
        env = os.environ if environ is None else environ
        self.address = env.get("NOTIFY_SOCKET") or None
        self.sent: deque = deque(maxlen=100)  # the last message kinds, for tests and doctor
        self.errors = 0
        self._sock = None
        if self.address:
            addr = "\0" + self.address[1:] if self.address.startswith("@") else self.address
            self._addr = addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        ok = usec and usec.isdigit() and (not pid or pid == str(os.getpid()))
        self.watchdog_interval_s = int(usec) / 2e6 if ok else None
        self._last_ping = 0.0

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, text: str) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto(text.encode(), self._addr)
            self.sent.append(text.split("=", 1)[0])
        except OSError:
            self.errors += 1

    def ready(self, status: str = "") -> None:
        self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> None:
        self.notify(f"STATUS={text}")

    def watchdog(self) -> None:
        """Ping, at most every half watchdog interval; call only while the loop is advancing."""
        if self.watchdog_interval_s is None:
            return
        now = time.monotonic()
        if now - self._last_ping >= self.watchdog_interval_s * 0.5:
            self._last_ping = now
            self.notify("WATCHDOG=1")

    def stopping(self) -> None:
        self.notify("STOPPING=1")
