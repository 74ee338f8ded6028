"""The field log: one folder per run, MCAP files written by a background thread so the loop never
waits on the disk.

    fieldlog/20261212T231500Z/
      log-0000.mcap     every topic of topics.py, zstd chunks; a new file only after a pause or at 2 GiB
      run.json          config, versions, model cards, start time (also in each MCAP as metadata "run")

Why MCAP and not JSON lines: Foxglove opens it (images, 3D scene, plots, log), `mcap` reads it from
Python, and every channel carries its schema. Why the plain `mcap` writer and not `foxglove-sdk`:
the SDK (a 54 MB Rust extension) reports a failed write only on stderr and then refuses every later
write ("attempted another write after a write method failed"), so it can neither keep targets in
preference to images nor resume when space returns; here we own each chunk's write.

The loop's side (`frame`, `record`) only copies the frame's arrays and queues references; encoding
(JPEG, protobuf, JSON, outlines, zstd) happens on the writer thread. The queue is bounded: a full
queue drops and counts, never blocks. At most MAX_PENDING_FRAMES frames wait at once (memory).

Crash safety: chunks are closed at CHUNK_BYTES or every FLUSH_S, whichever first, and fsync'ed every
FSYNC_S, so `kill -9` loses at most the open chunk (and what is still queued); the reader recovers a
file without its summary section. A write that fails is cut back to the last whole record
(`ftruncate`), so a file never holds a torn record.

Disk safety (priorities in topics.py):
  - images pause when free space falls below the reserve (leaves room for targets, events, the
    e-stop latch and the journal) or the run reaches its cap (`run.log_max_mb`, `run.log_keep_gb`);
  - on ENOSPC the open file is given up (it stays readable), targets/events of the failed chunk and
    after are held in memory (bounded), records and images dropped and counted; every PROBE_S the
    free space is looked at and, when it is back, logging resumes in a new file with the held ones
    first. Each change is an event in the log, a line on stderr, and a count in `problems()`
    (which the loop adds to its `errors`);
  - a start on a full disk runs without a log (the same held state) and says so; never a crash;
  - retention (retention.py) at start and every RETENTION_S, never the current run.
"""

from __future__ import annotations

import errno
import json
import os
import queue
import shutil
import threading
import time
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from ys3am_edge import __version__
from ys3am_edge.fieldlog import messages as M
from ys3am_edge.fieldlog import retention
from ys3am_edge.fieldlog.topics import BY_NAME, RECORD_TOPICS, RUN_METADATA, TOPICS, schema_record

CHUNK_BYTES = 1 << 20  # uncompressed; about one 640x480 frame with its depth
FLUSH_S = 1.0
FSYNC_S = 5.0
ROLL_BYTES = 2 << 30
PROBE_S = 1.0
RETENTION_S = 60.0
MAX_PENDING_FRAMES = 12
OUTCOME_WAIT_S = 2.0  # a frame's scene/record waits this long for the outcomes of its targets
HELD_MAX_BYTES = 16 << 20
FULL = (errno.ENOSPC, errno.EDQUOT)
IMAGE_POLICIES = ("all", "every_n", "none")
_STOP = object()


def _open_file(path: Path):
    return open(path, "xb", buffering=0)


class _Segment:
    """One MCAP file being written. It is the mcap Writer's output stream: each write is whole
    records, and a write that fails is truncated away, so the file ends at a record boundary."""

    def __init__(self, path: Path, opener, metadata: dict | None):
        self.path = path
        self.pos = 0
        self.file = opener(path)
        self.pending_bytes = 0
        self.pending = Counter()  # priority -> messages in the open chunk
        self.pending_keep: list = []  # keep-priority messages of the open chunk (held again if it fails)
        self.pending_frame: int | None = None  # the last /frame sequence in the open chunk
        self.messages = 0
        try:
            # our own chunk boundaries (flush_chunk): the Writer never closes a chunk by itself
            self.writer = Writer(self, chunk_size=1 << 62, compression=CompressionType.ZSTD)
            self.writer.start(profile="", library=f"ys3am-edge/{__version__}; {LIBRARY_IDENTIFIER}")
            self.channels = {}
            schemas = {}
            for t in TOPICS:
                if t.schema not in schemas:
                    enc, data = schema_record(t.schema)
                    schemas[t.schema] = self.writer.register_schema(t.schema, enc, data)
                self.channels[t.name] = self.writer.register_channel(t.name, t.encoding, schemas[t.schema])
            if metadata is not None:
                self.add_metadata(metadata)
        except BaseException:
            self.abandon()
            if self.pos == 0:  # nothing of it on disk (a full disk at the header): leave no empty file
                try:
                    path.unlink()
                except OSError:
                    pass
            raise

    # the stream protocol the mcap Writer uses
    def write(self, data) -> int:
        view = memoryview(data)
        try:
            while view:
                n = self.file.write(view)
                if n is None or n <= 0:
                    raise OSError(errno.EIO, "short write")
                view = view[n:]
        except OSError:
            try:
                self.file.truncate(self.pos)
                self.file.seek(self.pos)
            except (OSError, ValueError):
                pass
            raise
        self.pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def add(self, topic: str, log_ns: int, publish_ns: int, data: bytes, sequence: int, priority: str) -> None:
        self.writer.add_message(self.channels[topic], log_ns, data, publish_ns, sequence & 0xFFFFFFFF)
        self.pending_bytes += len(data)
        self.pending[priority] += 1
        self.messages += 1
        if priority == "keep":
            self.pending_keep.append((topic, log_ns, publish_ns, data, sequence))
        if topic == "/frame":
            self.pending_frame = sequence

    def add_metadata(self, run: dict) -> None:
        self.writer.add_metadata(RUN_METADATA, {"json": json.dumps(run, default=M._default)})

    def flush_chunk(self) -> int | None:
        """Close the open chunk (compress, write, index). Returns the last frame sequence it held."""
        self.writer.flush()
        last, self.pending_frame = self.pending_frame, None
        self.pending_bytes = 0
        self.pending.clear()
        self.pending_keep.clear()
        return last

    def fsync(self) -> None:
        try:
            os.fsync(self.file.fileno())
        except (OSError, AttributeError, ValueError):
            pass

    def finish(self) -> None:
        self.writer.finish()
        self.fsync()
        self.close()

    def abandon(self) -> None:
        """Give the file up as it is on disk (whole records, no summary: readable with recovery)."""
        self.close()

    def close(self) -> None:
        try:
            self.file.close()
        except OSError:
            pass


class FieldLog:
    """The run's field log. `frame()` and `record()` are called by the loop and other threads,
    never block and never raise for a disk problem; everything else happens on the writer thread.

    images: "all" (every processed frame), "every_n" (a processed frame at least `images_every`
    frames after the last one with images, so a skipped frame does not lose its turn) or "none".
    max_mb: images stop when this run's log holds this many MB (0: only `keep_gb` limits it).
    keep_gb: all runs under `root` together (retention.py; 0: keep everything).
    opener / disk_free: for tests (a file object that fails like a full disk; a free-space probe).
    """

    def __init__(self, root, images: str = "all", images_every: int = 30, max_mb: float = 0.0,
                 keep_gb: float = 0.0, *, log=None, color_format: str = "jpeg", chunk_bytes: int = CHUNK_BYTES,
                 flush_s: float = FLUSH_S, reserve_bytes: int | None = None, queue_size: int = 4096,
                 opener=None, disk_free=None):
        if images not in IMAGE_POLICIES:
            raise ValueError(f"images must be one of {', '.join(IMAGE_POLICIES)}, got {images!r}")
        if color_format not in ("jpeg", "png"):
            raise ValueError(f"color_format must be jpeg or png, got {color_format!r}")
        self.root = Path(root)
        self.images = "none" if images == "every_n" and images_every <= 0 else images
        self.images_every = max(1, int(images_every))
        self.color_format = color_format
        self.keep_bytes = keep_gb * 1e9
        caps = [b for b in (max_mb * 1e6, self.keep_bytes) if b > 0]
        self.cap_bytes = min(caps) if caps else float("inf")
        self.chunk_bytes = int(chunk_bytes)
        self.flush_s = flush_s
        self._log = log or (lambda msg: None)
        self._opener = opener or _open_file
        self._disk_free = disk_free or self._free_bytes
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        self.dir = self.root / stamp
        n = 1
        while self.dir.exists():
            self.dir = self.root / f"{stamp}-{n}"
            n += 1
        if reserve_bytes is None:
            try:
                total = shutil.disk_usage(self._existing(self.root)).total
            except OSError:
                total = 0
            reserve_bytes = int(min(64 << 20, 0.02 * total))
        self.reserve_bytes = int(reserve_bytes)

        # counters (read by anyone, written by the writer thread unless said otherwise)
        self.bytes_before = 0  # bytes of the segments already closed or given up
        self.frames = 0
        self.frames_with_images = 0
        self.flushed_sequence: int | None = None  # the last frame whose records are on disk (kill -9 keeps it)
        self.messages = 0
        self.cpu_s = 0.0  # writer thread CPU
        self.loop_s = 0.0  # time the loop spent in frame() (written by the loop's thread)
        self.drops: Counter = Counter()  # priority -> messages not written (paused, disk full, queue full)
        self._problems: Counter = Counter()
        self.last_error = ""
        self.files: list[Path] = []
        self.state = "writing"  # writing | images_paused | paused | closed
        self._images_paused = False
        self._low_disk = False
        self._capped = False
        self._seg: _Segment | None = None
        self._next_index = 0
        self._held: list = []
        self._held_bytes = 0
        self._paused_since: float | None = None
        self._run_json: dict | None = None
        self._last_image_seq: int | None = None
        self._deferred: dict[int, tuple] = {}  # frame sequence -> (FrameItem, images, deadline)
        self._pending_frames = threading.BoundedSemaphore(MAX_PENDING_FRAMES)
        self._closed = False
        self._q: queue.Queue = queue.Queue(queue_size)
        self._start_note: str | None = None

        try:
            removed = retention.enforce(self.root, self.keep_bytes)
        except OSError as err:
            removed = []
            self.last_error = f"retention: {err}"
        try:
            self.dir.mkdir(parents=True)
            self._open_segment()
        except OSError as err:
            if err.errno not in FULL:
                raise
            self._seg = None
            why = f"disk full at {self.root} ({err.strerror or err})"
            self._start_note = why
            self._pause(why, at_start=True)
        for name, size in removed:
            self.record("event", kind="retention", detail=f"removed run {name} ({size / 1e6:.1f} MB) to keep "
                                                          f"the logs under {keep_gb:g} GB")
        self._thread = threading.Thread(target=self._run, name="fieldlog", daemon=True)
        self._thread.start()

    # --- the loop's side -------------------------------------------------------------------
    def record(self, topic: str, **fields) -> None:
        """Queue one record (target, event, bus, summary); never blocks (a full queue drops and counts)."""
        if topic not in RECORD_TOPICS and topic != "frame":
            raise ValueError(f"field log: no topic {topic!r} (topics.py lists them)")
        if self._closed:
            return
        try:
            self._q.put_nowait(("rec", topic, time.time_ns(), time.monotonic(), fields))
        except queue.Full:
            self._dropped_on_queue("keep" if topic in ("target", "event", "summary") else "record")

    def frame(self, frame, result=None, detections=(), instances=(), labels=None, choice=None, soil_plane=None,
              hand_eye=None, frames_skipped: int = 0) -> None:
        """Queue one processed frame: its images (per the image policy), the stems, the scene, the
        annotations, what was sent. Copies the color and depth (a camera may reuse its buffers);
        the label image is made new by the segmenter for every frame and is only referenced."""
        if self._closed:
            return
        t0 = time.perf_counter()
        try:
            if not self._pending_frames.acquire(blocking=False):
                self._dropped_on_queue("record")
                return
            images = self._want_images(frame.sequence)
            now_ns, now_mono = time.time_ns(), time.monotonic()
            stamp_ns = now_ns - int((now_mono - frame.timestamp) * 1e9)
            he = None if hand_eye is None else (hand_eye.rotation, hand_eye.translation)
            item = M.FrameItem(
                now_ns, stamp_ns, now_mono, frame.sequence, frame.timestamp, frame.intrinsics,
                latency_ms=getattr(result, "latency_ms", 0.0), stage_ms=dict(getattr(result, "stage_ms", {}) or {}),
                detections=tuple(detections or ()), instances=tuple(instances or ()), labels=labels,
                reasons=dict(getattr(choice, "reasons", {}) or {}), skipped=dict(getattr(choice, "skipped", {}) or {}),
                soil_plane=soil_plane, outcomes=tuple(getattr(result, "outcomes", ()) or ()),
                gravity=frame.gravity, odometry=frame.odometry, hand_eye=he, frames_skipped=frames_skipped,
                error=getattr(result, "error", None),
                color=frame.color.copy() if images else None, depth=frame.depth.copy() if images else None)
            try:
                self._q.put_nowait(("frame", item))
            except queue.Full:
                self._pending_frames.release()
                self._dropped_on_queue("record")
        finally:
            self.loop_s += time.perf_counter() - t0

    def write_json(self, name: str, obj: dict) -> None:
        """A JSON file beside the MCAP files (run.json: also the MCAP metadata "run"); written by
        the writer thread, so a full disk at start costs a count, not the run."""
        if not self._closed:
            try:
                self._q.put_nowait(("json", name, obj))
            except queue.Full:
                self._dropped_on_queue("keep")

    def _want_images(self, sequence: int) -> bool:
        if self.images == "none" or self._images_paused or self._seg is None and self.state == "paused":
            return False
        if self.images == "every_n":
            if self._last_image_seq is not None and sequence - self._last_image_seq < self.images_every:
                return False
            self._last_image_seq = sequence
        return True

    def _dropped_on_queue(self, priority: str) -> None:
        self.drops[priority] += 1
        self._problems["fieldlog_queue_full"] += 1

    # --- what the run reports --------------------------------------------------------------
    @property
    def dropped(self) -> int:
        return sum(self.drops.values())

    @property
    def paused(self) -> bool:
        return self.state == "paused"

    @property
    def bytes(self) -> int:
        seg = self._seg  # read once: the writer thread may give it up meanwhile
        return self.bytes_before + (seg.pos if seg is not None else 0)

    def problems(self) -> dict[str, int]:
        """Counts for the run's `errors` (fieldlog_paused, fieldlog_disk_low, fieldlog_queue_full,
        fieldlog_lost_keep, fieldlog_write_error), only the non-zero ones."""
        return {k: v for k, v in sorted(self._problems.items()) if v}

    def status(self) -> dict:
        return {"dir": str(self.dir), "files": [p.name for p in self.files], "state": self.state,
                "bytes": self.bytes, "frames": self.frames, "frames_with_images": self.frames_with_images,
                "messages": self.messages, "dropped": dict(self.drops), "held": len(self._held),
                "writer_cpu_ms_per_frame": round(1e3 * self.cpu_s / self.frames, 3) if self.frames else None,
                "loop_ms_per_frame": round(1e3 * self.loop_s / self.frames, 3) if self.frames else None,
                "problems": self.problems(), "last_error": self.last_error or None}

    def close(self, timeout: float = 1.0) -> None:
        """Write what is queued and finish the file (up to `timeout` s in all). If the disk is too
        slow for that, the rest is lost with the (daemon) thread at exit; the file stays readable."""
        if self._closed:
            return
        self._closed = True
        end = time.monotonic() + timeout
        try:
            self._q.put(_STOP, timeout=timeout)
        except queue.Full:
            self.drops["record"] += self._q.qsize()
        self._thread.join(max(0.0, end - time.monotonic()))

    # --- the writer thread -------------------------------------------------------------------
    @staticmethod
    def _existing(p: Path) -> Path:
        p = Path(p).absolute()
        while not p.exists() and p != p.parent:
            p = p.parent
        return p

    def _free_bytes(self) -> int:
        return shutil.disk_usage(self._existing(self.dir)).free

    def _open_segment(self) -> None:
        path = self.dir / f"log-{self._next_index:04d}.mcap"
        while path.exists():
            self._next_index += 1
            path = self.dir / f"log-{self._next_index:04d}.mcap"
        seg = _Segment(path, self._opener, self._run_json)
        self._next_index += 1
        self._seg = seg
        self.files.append(path)

    def _run(self) -> None:
        now = time.monotonic()
        self._next_flush = now + self.flush_s
        self._next_fsync = now + FSYNC_S
        self._next_check = now
        self._next_retention = now + RETENTION_S
        while True:
            wait = max(0.0, min(self._next_flush, self._next_check) - time.monotonic())
            try:
                item = self._q.get(timeout=wait)
            except queue.Empty:
                item = None
            t0 = time.thread_time()
            try:
                if item is _STOP:
                    self._finish()
                    break
                if item is not None:
                    self._handle(item)
                self._housekeeping()
            except Exception as err:  # noqa: BLE001 - nothing may stop the log thread or reach the loop
                self._problems["fieldlog_write_error"] += 1
                self.last_error = f"{type(err).__name__}: {err}"
            finally:
                self.cpu_s += time.thread_time() - t0
        self.state = "closed"

    def _handle(self, item) -> None:
        kind = item[0]
        if kind == "frame":
            try:
                self._write_frame(item[1])
            finally:
                self._pending_frames.release()
        elif kind == "rec":
            _, topic, log_ns, t, fields = item
            if topic == "frame":  # an old-style frame record
                self._emit("/frame", log_ns, log_ns, M.to_json_bytes({"t": round(t, 6), **fields}),
                           int(fields.get("sequence", 0) or 0))
                return
            self._write_record(topic, log_ns, t, fields)
        elif kind == "json":
            _, name, obj = item
            if name == "run.json":
                self._run_json = obj
                if self._seg is not None:
                    try:
                        self._seg.add_metadata(obj)
                    except OSError as err:
                        self._disk_failed(err)
            self._write_side_file(name, obj)

    def _write_record(self, topic: str, log_ns: int, t: float, fields: dict) -> None:
        if topic == "bus":
            fields = M.decode_bus(fields)
        payload = {"t": round(t, 6), **fields}
        for name in RECORD_TOPICS[topic]:
            if name == "/log":
                data = M.to_json_bytes(_log_message(log_ns, fields))
            else:
                data = M.to_json_bytes(payload)
            self._emit(name, log_ns, log_ns, data, int(fields.get("sequence") or 0) if topic == "event" else 0)
        if topic == "target" and not fields.get("late") and fields.get("frame") in self._deferred:
            item = self._deferred[fields["frame"]][0]
            item.statuses[fields.get("target_id")] = str(fields.get("status"))
            if not item.handed_over:  # every target of that frame has its outcome: its scene can go
                self._write_frame_records(*self._deferred.pop(fields["frame"])[:2])

    def _write_frame(self, item: M.FrameItem) -> None:
        seq, log_ns, stamp = item.sequence, item.log_ns, item.stamp_ns
        images = []
        if item.color is not None and self._accepts("image"):
            self._emit("/camera/color", log_ns, stamp, M.color_message(item, self.color_format), seq)
            self._emit("/camera/depth", log_ns, stamp, M.depth_message(item), seq)
            images += ["color", "depth"]
            if item.labels is not None:
                self._emit("/camera/labels", log_ns, stamp, M.labels_message(item), seq)
                images.append("labels")
            self.frames_with_images += 1
        elif item.color is not None:
            self.drops["image"] += 3
        self.frames += 1
        if not self._accepts("record"):
            self.drops["record"] += 5
            return
        item.outlines = M.outlines(item)
        item.color = item.depth = item.labels = None  # only the small parts wait for the outcomes
        item.take_outcomes()
        if item.handed_over:
            self._deferred[seq] = (item, images, time.monotonic() + OUTCOME_WAIT_S)
        else:
            self._write_frame_records(item, images)

    def _write_frame_records(self, item: M.FrameItem, images: list) -> None:
        """The records of a frame whose targets' outcomes are known (or waited for long enough):
        the scene and annotations are colored by them."""
        seq, log_ns, stamp = item.sequence, item.log_ns, item.stamp_ns
        if item.intrinsics is not None:
            self._emit("/camera/calibration", log_ns, stamp, M.to_json_bytes(M.calibration(item)), seq)
        self._emit("/tf", log_ns, stamp, M.to_json_bytes(M.transforms(item)), seq)
        self._emit("/camera/annotations", log_ns, stamp, M.to_json_bytes(M.annotations(item)), seq)
        self._emit("/scene", log_ns, stamp, M.to_json_bytes(M.scene(item)), seq)
        self._emit("/frame", log_ns, stamp, M.to_json_bytes(M.frame_record(item, images)), seq)

    def _write_due_frames(self, now: float | None = None) -> None:
        """Frames that waited OUTCOME_WAIT_S for outcomes (all of them with now=None: closing)."""
        while self._deferred:
            seq, (item, images, deadline) = next(iter(self._deferred.items()))
            if now is not None and deadline > now:
                break
            del self._deferred[seq]
            self._write_frame_records(item, images)

    def _accepts(self, priority: str) -> bool:
        if self._seg is None:
            return priority == "keep"
        return not (priority == "image" and self._images_paused)

    def _emit(self, topic: str, log_ns: int, publish_ns: int, data: bytes, sequence: int) -> None:
        priority = BY_NAME[topic].priority
        if self._seg is None:
            if priority == "keep" and self._held_bytes + len(data) <= HELD_MAX_BYTES:
                self._held.append((topic, log_ns, publish_ns, data, sequence))
                self._held_bytes += len(data)
            else:
                self.drops[priority] += 1
                if priority == "keep":
                    self._problems["fieldlog_lost_keep"] += 1
            return
        if priority == "image" and self._images_paused:
            self.drops["image"] += 1
            return
        self._seg.add(topic, log_ns, publish_ns, data, sequence, priority)
        self.messages += 1
        if self._seg.pending_bytes >= self.chunk_bytes:
            self._flush_chunk()

    def _flush_chunk(self) -> None:
        seg = self._seg
        if seg is None:
            return
        try:
            last = seg.flush_chunk()
        except OSError as err:
            self._disk_failed(err)
            return
        if last is not None:
            self.flushed_sequence = last
        if not self._capped and self.bytes >= self.cap_bytes:
            self._check_space()  # the run's cap: at once, not at the next probe
        if seg.pos >= ROLL_BYTES:
            self._roll()

    def _roll(self) -> None:
        seg = self._seg
        try:
            seg.finish()
        except OSError as err:
            self.last_error = f"finishing {seg.path.name}: {err}"
        self.bytes_before += seg.pos
        self._seg = None
        try:
            self._open_segment()
        except OSError as err:
            self._disk_failed(err, opening=True)

    def _disk_failed(self, err: OSError, opening: bool = False) -> None:
        """A write failed: give the file up as it is, hold its chunk's targets/events, pause."""
        seg = self._seg
        if seg is not None:
            held = list(seg.pending_keep)
            for prio, n in seg.pending.items():
                if prio != "keep":
                    self.drops[prio] += n
            self.bytes_before += seg.pos
            seg.abandon()
            self._seg = None
            self._held = held + self._held
            self._held_bytes += sum(len(m[3]) for m in held)
        if err.errno not in FULL:
            self._problems["fieldlog_write_error"] += 1
            self.last_error = f"{type(err).__name__}: {err}"
        if self.state != "paused":
            self._pause(f"{'cannot open a log file' if opening else 'write failed'}: {err.strerror or err}")

    def _pause(self, why: str, at_start: bool = False) -> None:
        self._problems["fieldlog_paused"] += 1  # counted before the state says so: a reader of both agrees
        self._paused_since = time.monotonic()
        self.state = "paused"
        if at_start:
            self._log(f"field log: cannot start ({why}); running WITHOUT a field log until space returns at "
                      f"{self.root} (targets and events are held in memory meanwhile)")
        else:
            self._log(f"field log PAUSED: {why}; targets and events held in memory, records and images "
                      f"dropped until space returns")
        self._event("fieldlog_paused", why)

    def _event(self, kind: str, detail: str, **extra) -> None:
        """An event of the log itself, written like everyone else's (held while paused)."""
        self._write_record("event", time.time_ns(), time.monotonic(), {"kind": kind, "detail": detail, **extra})

    def _housekeeping(self) -> None:
        now = time.monotonic()
        if self._deferred:
            self._write_due_frames(now)
        if now >= self._next_flush:
            self._next_flush = now + self.flush_s
            if self._seg is not None and self._seg.pending_bytes:
                self._flush_chunk()
        if self._seg is not None and now >= self._next_fsync:
            self._next_fsync = now + FSYNC_S
            self._seg.fsync()
        if now >= self._next_check:
            self._next_check = now + PROBE_S
            self._check_space()
        if now >= self._next_retention:
            self._next_retention = now + RETENTION_S
            try:
                for name, size in retention.enforce(self.root, self.keep_bytes, current=self.dir):
                    self._event("retention", f"removed run {name} ({size / 1e6:.1f} MB) to keep the logs under "
                                             f"{self.keep_bytes / 1e9:g} GB")
            except OSError as err:
                self.last_error = f"retention: {err}"

    def _check_space(self) -> None:
        try:
            free = self._disk_free()
        except OSError:
            return
        if self._seg is None:
            if free >= self.reserve_bytes + self.chunk_bytes:
                self._resume(free)
            return
        low = free < self.reserve_bytes + self.chunk_bytes if not self._low_disk else \
            free < self.reserve_bytes + 2 * self.chunk_bytes
        capped = self.bytes >= self.cap_bytes
        if low and not self._low_disk:
            self._problems["fieldlog_disk_low"] += 1
            self._log(f"field log: disk nearly full ({free / 1e6:.1f} MB free): images paused, targets and "
                      f"events still written")
            self._event("fieldlog_images_paused", f"disk nearly full: {free / 1e6:.1f} MB free")
        elif self._low_disk and not low:
            self._event("fieldlog_images_resumed", f"{free / 1e6:.1f} MB free")
        if capped and not self._capped:
            self._log(f"field log: this run's log holds {self.bytes / 1e6:.0f} MB (its cap): images stop here")
            self._event("fieldlog_images_paused", f"this run's log reached its cap of {self.cap_bytes / 1e6:.0f} MB")
        self._low_disk, self._capped = low, capped
        self._images_paused = low or capped
        self.state = "images_paused" if self._images_paused else "writing"

    def _resume(self, free: int) -> None:
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            self._open_segment()
        except OSError as err:
            if err.errno not in FULL:
                self.last_error = f"{type(err).__name__}: {err}"
            return
        held, self._held, self._held_bytes = self._held, [], 0
        paused_s = time.monotonic() - (self._paused_since or time.monotonic())
        self.state = "writing"
        self._images_paused = self._low_disk = False
        for topic, log_ns, publish_ns, data, seq in held:
            self._emit(topic, log_ns, publish_ns, data, seq)
        if self._seg is None:  # failed again while writing the held ones: still paused
            return
        if self._run_json is not None:
            self._write_side_file("run.json", self._run_json)
        what = (f"after {paused_s:.1f} s ({free / 1e6:.1f} MB free); wrote {len(held)} held records; dropped so "
                f"far: {dict(self.drops)}")
        self._log(f"field log resumed {what} in {self._seg.path.name}")
        self._event("fieldlog_resumed", what, paused_s=round(paused_s, 3), held=len(held))
        self._flush_chunk()

    def _write_side_file(self, name: str, obj: dict) -> None:
        if not self.dir.exists():
            return
        tmp = self.dir / f".{name}.tmp"
        try:
            tmp.write_text(json.dumps(obj, indent=2, default=M._default) + "\n")
            os.replace(tmp, self.dir / name)
        except OSError as err:
            try:
                tmp.unlink()
            except OSError:
                pass
            if err.errno not in FULL:
                self._problems["fieldlog_write_error"] += 1
            self.last_error = f"{name}: {err}"

    def _finish(self) -> None:
        self._write_due_frames()
        if self._seg is None and self._held:
            try:
                self._check_space()  # one last chance for the held targets and events
            except OSError:
                pass
        if self._held:
            self._problems["fieldlog_lost_keep"] += len(self._held)
            self.drops["keep"] += len(self._held)
            self._held = []
        seg = self._seg
        if seg is None:
            return
        try:
            seg.finish()
        except OSError as err:  # the summary section did not fit: the file stays readable without it
            self.last_error = f"finishing {seg.path.name}: {err}"
            seg.abandon()
        self.bytes_before += seg.pos
        self._seg = None


_LEVELS = {"error": 4, "estop": 4, "bus_off": 4, "worker_error": 4, "link_down": 3, "bus_error": 3,
           "fieldlog_paused": 3, "fieldlog_images_paused": 3, "camera": 3}


def _log_message(log_ns: int, fields: dict) -> dict:
    kind = str(fields.get("kind", "event"))
    detail = fields.get("detail", "")
    extra = {k: v for k, v in fields.items() if k not in ("kind", "detail")}
    text = str(detail) + ("" if not extra else " " + " ".join(f"{k}={v}" for k, v in extra.items()))
    s, n = divmod(int(log_ns), 1_000_000_000)
    return {"timestamp": {"sec": s, "nsec": n}, "level": _LEVELS.get(kind, 2), "message": text, "name": kind,
            "file": "", "line": 0}
