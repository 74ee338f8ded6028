"""A field log played like a recording (`camera.source = "mcap"`): every logged frame that has its
color and depth, in order, then EndOfStream.

Each frame is stamped when it is read, as a recording's are: the logged capture times come from
another process's monotonic clock, and a target's age is measured on this one. A frame logged
without images (`run.log_images = "every_n"` or `"none"`, or a paused log) cannot be processed
again and is counted in `frames_without_images`, not silently skipped.
"""

from __future__ import annotations

import time
from pathlib import Path

from ys3am_edge.camera.base import EndOfStream, FrameSource
from ys3am_edge.errors import UserError
from ys3am_edge.types import Frame


class FieldLogSource(FrameSource):
    name = "mcap"
    realtime = False

    def __init__(self, path, sequences: range | None = None, **kw):
        super().__init__(**kw)
        self.path = Path(path)
        if not self.path.exists():
            raise UserError(f"field log {self.path}: no such file or folder")
        self.sequences = sequences
        self.frames_without_images = 0
        self.logged: dict[int, object] = {}  # sequence -> LoggedFrame (without its images), for comparisons
        self._it = None

    def _open(self) -> None:
        from ys3am_edge.fieldlog.reader import logged_frames

        if self._it is None:
            self._it = logged_frames(self.path, self.sequences)

    def _read_raw(self, timeout: float) -> Frame | None:
        for lf in self._it:
            if lf.color is None or lf.depth is None or lf.intrinsics is None:
                self.frames_without_images += 1
                continue
            f = lf.to_frame()
            lf.color = lf.depth = lf.labels = lf.color_encoded = None  # keep only the records
            self.logged[f.sequence] = lf
            return Frame(f.color, f.depth, f.intrinsics, time.monotonic(), f.sequence, f.gravity, f.odometry)
        raise EndOfStream
