"""A serial cable made of two pseudo-terminals, for running host and controller simulator on one machine.

Each end is a real tty (`/dev/pts/N`) that pyserial opens like /dev/ttyACM0; a thread copies the
bytes between the two pty masters, as a null-modem cable would. Used by the serial hardware-in-loop
tests and by `ys3am-edge bridge sim-controller --transport serial --pty`.
"""

from __future__ import annotations

import os
import select
import threading
import tty


class PtyCable:
    def __init__(self):
        self._masters = []
        self.ends: list[str] = []
        self._slaves = []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)  # no echo, no line editing: a cable carries bytes, until pyserial opens it
            self._masters.append(master)
            self._slaves.append(slave)  # kept open so the master never sees a hang-up between users
            self.ends.append(os.ttyname(slave))
        self.bytes_moved = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, name="pty-cable", daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        a, b = self._masters
        peer = {a: b, b: a}
        while not self._stop.is_set():
            ready, _, _ = select.select([a, b], [], [], 0.05)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                    view = memoryview(data)
                    while view:  # a pty may take less than offered
                        n = os.write(peer[fd], view)
                        view = view[n:]
                        self.bytes_moved += n
                except OSError:
                    continue  # the other end not open (yet): the bytes are lost, like on a real line

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        for fd in self._masters + self._slaves:
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
