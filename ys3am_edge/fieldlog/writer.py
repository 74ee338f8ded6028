"""The field log: one folder per run, written by a background thread so the loop never waits on disk.

    fieldlog/20261212T231500Z/
      run.json              config, versions, model cards, start time
      records-0000.jsonl    one JSON object per line: {"t": monotonic s, "wall": unix s, "topic": ..., ...}
      images/000123.color.jpg, 000123.depth.png   every Nth frame (config run.log_images_every)

Topics: frame (per-stage timing, detections, stems), target (what was sent and what became of it),
bus (every CAN/serial frame in and out, hex), event (camera reconnects, link up/down, e-stop,
errors), summary (at the end).

Why JSON lines and not MCAP (DESIGN.md suggested it): no extra dependency on the robot, readable
with grep/jq by the crew, and each record is one flushed line, so a power cut loses at most the line
being written — the property that made MCAP's small chunks attractive. Files roll over at 64 MB.
The queue is bounded: when the disk cannot keep up, records are dropped and counted, never queued
without limit and never blocking the loop.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

ROLL_BYTES = 64 * 1024 * 1024


def _default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (bytes, bytearray)):
        return o.hex()
    return str(o)


class FieldLog:
    def __init__(self, root: Path, images_every: int = 0, max_mb: float = 2000.0, queue_size: int = 4096):
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        self.dir = Path(root) / stamp
        n = 1
        while self.dir.exists():
            self.dir = Path(root) / f"{stamp}-{n}"
            n += 1
        (self.dir / "images").mkdir(parents=True)
        self.images_every = images_every
        self.max_bytes = max_mb * 1e6
        self.dropped = 0
        self.written = 0
        self.bytes = 0
        self._part = 0
        self._images_queued = 0
        self.last_error = ""
        self._file = self._open_part()
        self._q: queue.Queue = queue.Queue(queue_size)
        self._thread = threading.Thread(target=self._run, name="fieldlog", daemon=True)
        self._thread.start()

    def _open_part(self):
        return open(self.dir / f"records-{self._part:04d}.jsonl", "a", buffering=1, encoding="utf-8")

    def write_json(self, name: str, obj: dict) -> None:
        (self.dir / name).write_text(json.dumps(obj, indent=2, default=_default) + "\n")

    BULK_TOPICS = ("frame", "bus")  # dropped first when the log reaches its size limit

    def record(self, topic: str, **fields) -> None:
        """Queue one record; never blocks (a full queue drops and counts). Past `max_mb` only the
        small topics (target, event, summary) are kept."""
        if self.bytes > self.max_bytes and topic in self.BULK_TOPICS:
            self.dropped += 1
            return
        try:
            self._q.put_nowait(("rec", {"t": round(time.monotonic(), 6), "wall": round(time.time(), 3),
                                        "topic": topic, **fields}))
        except queue.Full:
            self.dropped += 1

    def image(self, sequence: int, color_rgb: np.ndarray, depth: np.ndarray) -> bool:
        """Queue a frame's images when it is one of every Nth and the log has room."""
        if not self.images_every or sequence % self.images_every or self.bytes > self.max_bytes:
            return False
        if self._images_queued >= 8:  # each is ~1.5 MB: bound the memory a slow disk can take
            self.dropped += 1
            return False
        try:
            self._q.put_nowait(("img", (sequence, color_rgb.copy(), depth.copy())))
            self._images_queued += 1
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def _run(self) -> None:
        while True:
            kind, item = self._q.get()
            if kind == "stop":
                self._file.close()
                break
            try:
                if kind == "rec":
                    line = json.dumps(item, default=_default, allow_nan=False) + "\n"
                    if self._file.tell() + len(line) > ROLL_BYTES:
                        self._file.close()
                        self._part += 1
                        self._file = self._open_part()
                    self._file.write(line)
                    self.bytes += len(line)
                    self.written += 1
                else:
                    self._images_queued -= 1
                    seq, color, depth = item
                    for name, img, params in ((f"{seq:06d}.color.jpg", cv2.cvtColor(color, cv2.COLOR_RGB2BGR),
                                               [cv2.IMWRITE_JPEG_QUALITY, 90]),
                                              (f"{seq:06d}.depth.png", depth, [])):
                        ok, buf = cv2.imencode(Path(name).suffix, img, params)
                        if ok:
                            (self.dir / "images" / name).write_bytes(buf.tobytes())
                            self.bytes += len(buf)
            except Exception as err:  # noqa: BLE001 - a full disk or a bad value must not stop the log
                self.dropped += 1
                self.last_error = f"{type(err).__name__}: {err}"

    def close(self, timeout: float = 1.0) -> None:
        """Flush what is queued (up to `timeout` s in all); the writer thread closes the file. If
        the disk is too slow for that, what is left is lost with the (daemon) thread at exit."""
        end = time.monotonic() + timeout
        try:
            self._q.put(("stop", None), timeout=timeout)
        except queue.Full:
            self.dropped += self._q.qsize()
        self._thread.join(max(0.0, end - time.monotonic()))


def read_records(folder: Path, topic: str | None = None) -> list[dict]:
    """All records of a run folder (optionally one topic); a torn last line is skipped."""
    out = []
    for part in sorted(Path(folder).glob("records-*.jsonl")):
        for line in part.read_text(encoding="utf-8").splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if topic is None or rec.get("topic") == topic:
                out.append(rec)
    return out
