"""Reading a field log back: a run folder (all its MCAP files in order) or one `.mcap` file.

Files are read front to back, record by record, with mcap's record parsers. A file that was never
finished (kill -9, power cut, a full disk) has no summary section and may end inside a record:
reading stops at the last whole record and says so (`FileReport.problem`), which is the recovery
the writer's design counts on (writer.py: whole records only, small chunks). A chunk whose CRC
does not match ends the reading of that file the same way.

`logged_frames()` is what replay and export use: per processed frame the color, depth and labels
(when logged), the intrinsics with the depth scale, the capture timestamp and sequence, the logged
stems and the targets sent from it.
"""

from __future__ import annotations

import heapq
import io
import json
import os
import struct
from collections import defaultdict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from ys3am_edge.errors import UserError
from ys3am_edge.fieldlog import proto
from ys3am_edge.fieldlog.topics import RUN_METADATA
from ys3am_edge.types import Frame, Intrinsics

MAGIC = b"\x89MCAP0\r\n"
SHORT_NAMES = {"/frame": "frame", "/target": "target", "/event": "event", "/bus": "bus", "/summary": "summary"}
IMAGE_TOPICS = ("/camera/color", "/camera/depth", "/camera/labels")


class LogError(UserError):
    """A log that cannot be read: one line, exit 2."""


@dataclass
class LogMessage:
    topic: str
    schema: str
    encoding: str
    log_ns: int
    publish_ns: int
    sequence: int
    data: bytes

    def json(self) -> dict:
        return json.loads(self.data)

    def image(self) -> np.ndarray:
        """The image of a CompressedImage (RGB for color) or RawImage (16UC1 / mono8 / mono16)."""
        return decode_image(self.schema, self.data)


@dataclass
class FileReport:
    path: Path
    size: int
    finished: bool = False  # the summary section and footer are there (the writer closed it)
    read_bytes: int = 0
    messages: int = 0
    problem: str | None = None  # why reading stopped before the end, if it did

    def line(self) -> str:
        if self.finished:
            return f"{self.path.name}: complete, {self.messages} messages"
        why = self.problem or "no summary section (not closed by the writer)"
        return (f"{self.path.name}: unfinished, recovered {self.messages} messages, "
                f"{self.read_bytes} of {self.size} bytes ({why})")


def decode_image(schema: str, data: bytes) -> np.ndarray:
    msg = proto.decode(schema, data)
    if schema == "foxglove.CompressedImage":
        img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"undecodable {msg.format} image")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img
    dtypes = {"16UC1": "<u2", "mono16": "<u2", "mono8": "u1", "8UC1": "u1"}
    if msg.encoding not in dtypes:
        raise ValueError(f"RawImage encoding {msg.encoding!r} is not one this log writes")
    dt = np.dtype(dtypes[msg.encoding])
    arr = np.frombuffer(msg.data, dt).reshape(msg.height, msg.step // dt.itemsize)[:, : msg.width]
    return arr.astype(dt.newbyteorder("=")) if dt.itemsize > 1 else arr.copy()


def log_files(path) -> list[Path]:
    """The MCAP files of a log: a folder's log-*.mcap (or *.mcap) in order, or the file itself."""
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file or folder")
    if p.is_dir():
        files = sorted(p.glob("log-*.mcap")) or sorted(p.glob("*.mcap"))
        if not files:
            old = " (an old JSON-lines log: records-*.jsonl)" if any(p.glob("records-*.jsonl")) else ""
            raise LogError(f"{p}: no field log here (no .mcap files){old}")
        return files
    return [p]


class LogReader:
    """All messages of a log in the order they were written, across its files."""

    def __init__(self, path):
        self.path = Path(path)
        self.files = log_files(path)
        self.reports: list[FileReport] = []
        self.metadata: dict[str, dict] = {}

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        wanted = None if topics is None else set(topics)
        self.reports = []
        for f in self.files:
            report = FileReport(f, _size(f))
            self.reports.append(report)
            yield from _read_file(f, report, wanted, self.metadata)

    def run_info(self) -> dict | None:
        """run.json as logged (the MCAP metadata "run", else the file beside the MCAP files)."""
        if RUN_METADATA in self.metadata:
            return self.metadata[RUN_METADATA]
        side = (self.path if self.path.is_dir() else self.path.parent) / "run.json"
        try:
            return json.loads(side.read_text())
        except (OSError, ValueError):
            return None


def _size(f: Path) -> int:
    try:
        return f.stat().st_size
    except OSError as err:
        raise LogError(f"{f}: cannot read ({err.strerror or err})") from None


def _read_file(path: Path, report: FileReport, wanted: set | None, metadata: dict) -> Iterator[LogMessage]:
    try:
        fh = open(path, "rb")
    except OSError as err:
        raise LogError(f"{path}: cannot read ({err.strerror or err})") from None
    with fh:
        if report.size == 0:  # created, then the disk was full before its header: nothing in it
            report.problem = "empty file"
            return
        if fh.read(8) != MAGIC:
            raise LogError(f"{path}: not an MCAP file (no MCAP magic at its start)")
        pos = 8
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        summary = False
        while True:
            head = fh.read(9)
            if len(head) == 0:
                break  # ends after a whole record: unfinished but nothing torn
            if len(head) < 9:
                report.problem = f"the last record is cut off at byte {pos}"
                break
            opcode, length = struct.unpack("<BQ", head)
            if pos + 9 + length > report.size:
                report.problem = f"the last record (at byte {pos}, {length} bytes) is cut off at the end of the file"
                break
            if summary and opcode != Opcode.FOOTER:
                fh.seek(length, io.SEEK_CUR)
                pos += 9 + length
                continue
            body = fh.read(length)
            try:
                records = _records(opcode, body)
            except Exception as err:  # noqa: BLE001 - a damaged record ends this file's reading, said plainly
                report.problem = f"damaged record at byte {pos} ({type(err).__name__}: {err})"
                break
            pos += 9 + length
            report.read_bytes = pos
            if opcode == Opcode.FOOTER:
                report.finished = fh.read(8) == MAGIC
                report.read_bytes = report.size if report.finished else pos
                break
            if opcode == Opcode.DATA_END:
                summary = True  # what follows repeats schemas/channels and holds indexes: not needed
                continue
            for rec in records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Metadata):
                    if "json" in rec.metadata:
                        try:
                            metadata[rec.name] = json.loads(rec.metadata["json"])
                        except ValueError:
                            pass
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        continue
                    report.messages += 1
                    if wanted is not None and ch.topic not in wanted:
                        continue
                    sc = schemas.get(ch.schema_id)
                    yield LogMessage(ch.topic, sc.name if sc else "", ch.message_encoding, rec.log_time,
                                     rec.publish_time, rec.sequence, rec.data)
        if not report.finished and report.problem is None and report.read_bytes < report.size:
            report.problem = f"stopped at byte {report.read_bytes}"


def _records(opcode: int, body: bytes) -> list:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.CHUNK:
        return breakup_chunk(Chunk.read(stream), validate_crc=True)
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, len(body))]
    if opcode == Opcode.SCHEMA:
        return [Schema.read(stream)]
    if opcode == Opcode.CHANNEL:
        return [Channel.read(stream)]
    if opcode == Opcode.METADATA:
        return [Metadata.read(stream)]
    return []


def read_records(path, topic: str | None = None) -> list[dict]:
    """The JSON records of a log (frame, target, event, bus, summary) as dicts with `topic` (the
    short name) and `wall` (unix s) added, in the order written; optionally one topic."""
    topics = list(SHORT_NAMES) if topic is None else [f"/{topic}"]
    out = []
    for m in LogReader(path).messages(topics):
        try:
            rec = m.json()
        except ValueError:
            continue
        out.append({"topic": SHORT_NAMES[m.topic], "wall": m.log_ns / 1e9, **rec})
    return out


@dataclass
class LoggedFrame:
    """One processed frame as logged. Images are None where the log holds none for this frame."""

    sequence: int
    timestamp: float  # capture time, monotonic s, as the loop used it
    intrinsics: Intrinsics | None
    record: dict  # the /frame record: timing, detections, stems, reasons, soil plane, ...
    targets: list = field(default_factory=list)  # /target records sent from this frame (not late replies)
    color: np.ndarray | None = None  # uint8 HxWx3 RGB
    depth: np.ndarray | None = None  # uint16 HxW, depth units
    labels: np.ndarray | None = None  # instance labels
    color_encoded: bytes | None = None  # the color exactly as logged (JPEG/PNG bytes)
    color_format: str | None = None

    @property
    def stems(self) -> list:
        return self.record.get("stems", [])

    def to_frame(self) -> Frame:
        """A types.Frame to feed the loop again (replay)."""
        if self.color is None or self.depth is None or self.intrinsics is None:
            raise LogError(f"frame {self.sequence}: the log holds no images for it")
        g, o = self.record.get("gravity"), self.record.get("odometry")
        return Frame(self.color, self.depth, self.intrinsics, self.timestamp, self.sequence,
                     None if g is None else tuple(g), None if o is None else tuple(o))


REORDER_FRAMES = 128  # a frame's records wait up to OUTCOME_WAIT_S (2 s, 60 frames at 30 fps) for its targets


def logged_frames(path, sequences: range | None = None, images: bool = True) -> Iterator[LoggedFrame]:
    """The processed frames of a log in sequence order (only those in `sequences`, if given). Images
    are decoded only for the frames yielded; `images=False` skips them altogether.

    The writer holds a frame with targets until their outcomes are known (up to 2 s), so the file
    has it after later frames without targets; up to `REORDER_FRAMES` frames (their encoded images
    only) are held here to give them back in the order they were captured."""
    reader = LogReader(path)
    topics = ["/frame", "/target"] + (list(IMAGE_TOPICS) if images else [])
    pending: dict[int, dict] = defaultdict(dict)
    targets: dict[int, list] = defaultdict(list)
    held: list = []  # heap of (sequence, arrival, record, encoded images, targets)
    for n, m in enumerate(reader.messages(topics)):
        if m.topic in IMAGE_TOPICS:
            pending[m.sequence][m.topic] = m
            continue
        try:
            rec = m.json()
        except ValueError:
            continue
        if m.topic == "/target":
            if not rec.get("late") and isinstance(rec.get("frame"), int):
                targets[rec["frame"]].append(rec)
            continue
        seq = int(rec.get("sequence", -1))
        imgs = pending.pop(seq & 0xFFFFFFFF, {})
        sent = targets.pop(seq, [])
        for old in [k for k in pending if k < (seq & 0xFFFFFFFF) - 1000]:
            del pending[old]  # images whose /frame record was lost
        if sequences is not None and seq not in sequences:
            continue
        heapq.heappush(held, (seq, n, rec, imgs, sent))
        if len(held) > REORDER_FRAMES:
            yield _logged_frame(reader, *heapq.heappop(held))
    while held:
        yield _logged_frame(reader, *heapq.heappop(held))


def _logged_frame(reader: LogReader, seq: int, _n: int, rec: dict, imgs: dict, sent: list) -> LoggedFrame:
    intr = None
    if rec.get("intrinsics"):
        try:
            intr = Intrinsics.from_dict(rec["intrinsics"], source=f"frame {seq} intrinsics")
        except UserError:
            intr = None
    lf = LoggedFrame(seq, float(rec.get("capture_t", 0.0)), intr, rec, sent)
    try:
        if "/camera/color" in imgs:
            msg = proto.decode("foxglove.CompressedImage", imgs["/camera/color"].data)
            lf.color_encoded, lf.color_format = bytes(msg.data), msg.format
            lf.color = imgs["/camera/color"].image()
        if "/camera/depth" in imgs:
            lf.depth = imgs["/camera/depth"].image()
        if "/camera/labels" in imgs:
            lf.labels = imgs["/camera/labels"].image()
    except Exception as err:  # noqa: BLE001 - a damaged image is that frame's problem, said plainly
        raise LogError(f"{reader.path}: frame {seq}: image cannot be decoded ({err})") from None
    return lf


def summary_line(reports: list[FileReport]) -> str:
    return "; ".join(r.line() for r in reports)


def total_bytes(path) -> int:
    return sum(os.path.getsize(f) for f in log_files(path))
