"""A dependency-free progress bar for long work, on stderr.

On a terminal it redraws one line; elsewhere (CI, journald) it prints a line at every 10 %, so
logs stay readable.
"""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, total: int, label: str, unit: str = "items", stream=None):
        self.total = max(int(total), 1)
        self.label = label
        self.unit = unit
        self.stream = stream or sys.stderr
        self.done = 0
        self.start = time.monotonic()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_decile = -1

    def update(self, n: int = 1) -> None:
        self.done += n
        elapsed = time.monotonic() - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = max(self.total - self.done, 0) / rate if rate > 0 else 0.0  # an estimated total can be passed
        frac = self.done / self.total
        text = f"{self.label} {self.done}/{self.total} {self.unit}  {rate:.1f}/s  ETA {eta:.0f}s"
        if self.tty:
            bar = "#" * int(frac * 30)
            self.stream.write(f"\r[{bar:<30}] {text}")
            if self.done >= self.total:
                self.stream.write("\n")
            self.stream.flush()
        else:
            decile = int(frac * 10)
            if decile != self._last_decile or self.done >= self.total:
                self._last_decile = decile
                self.stream.write(text + "\n")
                self.stream.flush()

    def elapsed(self) -> float:
        return time.monotonic() - self.start
