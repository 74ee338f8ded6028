"""The e-stop as the host keeps it: one latch file, one state, one resume rule.

- An e-stop seen at any time — the controller's status or a reply with reason estop, start-up
  included (the hook is on the client before its thread starts, so the link-up wait cannot miss
  it) — latches: in memory at once, and in the latch file (`OUTPUT_DIR/estop.latched`), written to
  a temporary file, fsync'ed, renamed over the latch and the folder fsync'ed, so a power cut leaves
  either no latch or a whole one. A write that fails is retried on every `poll()`; until it
  succeeds the e-stop holds in memory and cannot be resumed.
- While latched no target is sent (the client holds them back), whatever the controller reports.
- A latch file found at start-up latches before the link opens (`attach`): a host restart never
  resumes by itself.
- Resume only by the operator: `ys3am-edge bridge resume` removes the file (`clear_latch`); the
  running service notices on its next `poll()` and sends RESUME. If the controller is still
  e-stopped, its next status latches again.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from ys3am_edge.errors import UserError

LATCH_NAME = "estop.latched"


def latch_path(cfg) -> Path:
    return Path(cfg.run.output_dir) / LATCH_NAME


def _check_is_file(path: Path) -> None:
    if os.path.lexists(path) and not path.is_file():
        raise UserError(f"e-stop latch {path} exists but is not a regular file; remove it by hand only once the "
                        "machine is safe")


def read_latch(path: Path) -> str | None:
    """The reason of a latched e-stop, or None when there is no latch file. One-line error when the
    path is something other than a file or cannot be read."""
    path = Path(path)
    _check_is_file(path)
    try:
        return path.read_bytes().decode("utf-8", "replace").strip() or "e-stop (no reason recorded)"
    except (FileNotFoundError, NotADirectoryError):  # no latch (NotADirectory: a file where its folder goes)
        return None
    except OSError as err:
        raise UserError(f"e-stop latch {path}: cannot read it ({err})") from None


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_latch(path: Path, text: str) -> None:
    """Write the latch durably (temporary file, fsync, rename, fsync of the folder); OSError on failure."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.write(fd, text.encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)
    _fsync_dir(path.parent)


def clear_latch(path: Path) -> str | None:
    """The operator's resume (`bridge resume`): remove the latch durably; its reason, or None if none."""
    path = Path(path)
    why = read_latch(path)
    if why is None:
        return None
    try:
        path.unlink()
        _fsync_dir(path.parent)
    except FileNotFoundError:
        pass
    except OSError as err:
        raise UserError(f"cannot clear the e-stop latch {path}: {err}") from None
    return why


class Estop:
    """The host's e-stop state for one run, shared by the client's thread and the loop."""

    def __init__(self, path: Path, log=None):
        self.path = Path(path)
        self._log = log or (lambda msg: None)
        self._lock = threading.Lock()
        self.reason = read_latch(self.path)
        self._latched = self.reason is not None
        self._on_disk = self._latched
        self.write_errors = 0

    @property
    def latched(self) -> bool:
        return self._latched

    def attach(self, client) -> None:
        """Call before `client.start()`: a latch from an earlier run holds the client back, and every
        e-stop the client sees from now on is latched here."""
        if self._latched:
            client.latch_estop(f"e-stop latched before this start ({self.path}: {self.reason}); resume with "
                               "`ys3am-edge bridge resume`")
        client.add_event_hook(lambda kind, detail: self.seen(detail) if kind == "estop" else None)

    def seen(self, why: str) -> None:
        """An e-stop, from any thread."""
        with self._lock:
            if not self._latched:
                self._latched, self.reason = True, why
            if not self._on_disk:
                self._write()

    def _write(self) -> None:
        try:
            write_latch(self.path, f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {self.reason}\n")
            self._on_disk = True
        except OSError as err:
            self.write_errors += 1
            if self.write_errors == 1:
                self._log(f"cannot write the e-stop latch {self.path}: {err}; the e-stop holds in memory and "
                          "cannot be resumed until the latch is written (retrying)")

    def poll(self) -> bool:
        """From the loop, every iteration: True once when the operator removed the latch (send RESUME now)."""
        with self._lock:
            if not self._latched:
                return False
            if not self._on_disk:
                self._write()
                return False
            if os.path.lexists(self.path):
                return False
            self._latched, self._on_disk, self.reason = False, False, None
            return True
