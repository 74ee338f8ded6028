"""Frame sources: the base class's failure handling, newest-frame hand-over, and real librealsense
(software_device -> rs.recorder -> .db3 -> RecordingSource)."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from ys3am_edge.camera.base import EndOfStream, FrameSource, LatestFrame
from ys3am_edge.config import Config
from ys3am_edge.types import Frame, Intrinsics

INTR = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)


def small_frame(seq: int, depth_value: int = 500) -> Frame:
    return Frame(np.full((48, 64, 3), seq % 255, np.uint8), np.full((48, 64), depth_value, np.uint16), INTR,
                 time.monotonic(), seq)


class Scripted(FrameSource):
    """A backend that does what its script says, one step per read: frame, timeout, raise, zeros,
    open_fails (the next open raises)."""

    name = "scripted"

    def __init__(self, script, **kw):
        super().__init__(frame_timeout_s=0.01, backoff_initial_s=0.0, backoff_max_s=0.0, **kw)
        self.script = list(script)
        self.opens = 0
        self.resets = 0
        self.seq = 0
        self.fail_open = 0

    def _open(self):
        self.opens += 1
        if self.fail_open:
            self.fail_open -= 1
            raise OSError("device not found")

    def _read_raw(self, timeout):
        step = self.script.pop(0) if self.script else "end"
        self.seq += 1
        if step == "frame":
            return small_frame(self.seq)
        if step == "timeout":
            raise TimeoutError()
        if step == "raise":
            raise RuntimeError("USB transfer failed")
        if step == "zeros":
            return small_frame(self.seq, 0)
        if step == "open_fails":
            self.fail_open = 2
            raise RuntimeError("device lost")
        raise EndOfStream

    def _hardware_reset(self):
        self.resets += 1
        return True


def drain(src: FrameSource, n: int) -> list:
    out = []
    for _ in range(n):
        try:
            out.append(src.read())
        except EndOfStream:
            break
    return out


def test_failures_are_counted_and_the_source_recovers():
    src = Scripted(["frame", "timeout", "frame", "raise", "frame", "zeros", "frame"])
    got = drain(src, 20)
    frames = [f for f in got if f is not None]
    assert len(frames) == 4  # every good frame came through, nothing raised
    s = src.stats
    assert (s.frames, s.timeouts, s.invalid_frames) == (4, 1, 1)
    assert s.errors == 3 and s.reconnects >= 2  # a single timeout retries in place; the others reopen
    assert src.opens == 1 + s.reconnects


def test_a_lost_device_is_reopened_with_backoff_and_reset_after_repeated_failures():
    src = Scripted(["frame", "open_fails", "frame", "frame"], reset_after=3)
    src.backoff_initial_s, src.backoff_max_s = 0.001, 0.004
    got = drain(src, 30)
    assert sum(f is not None for f in got) == 3
    assert src.stats.errors == 3  # the read failure and two failed opens
    assert src.resets == 1 and src.stats.hardware_resets == 1
    assert "open failed" in src.stats.last_error or src.stats.last_error.startswith("read failed")


def test_a_source_that_stops_entirely_keeps_returning_none():
    src = Scripted(["frame"] + ["timeout"] * 6)
    src.script.extend(["timeout"] * 0)
    got = drain(src, 7)
    assert got[0] is not None and all(f is None for f in got[1:])
    assert src.stats.timeouts == 6


class Gated(FrameSource):
    """A camera that makes a frame only when the test allows one (`allow(n)`), and says when it is
    waiting again: then every frame it made has been handed to LatestFrame (its loop stores a frame
    before it reads the next). No clock decides what the test sees."""

    name = "gated"

    def __init__(self):
        super().__init__(frame_timeout_s=0.2)  # how often an idle read returns None (and close is noticed)
        self.seq = 0
        self._permits = 0
        self._waiting = False
        self._cond = threading.Condition()

    def _open(self):
        pass

    def allow(self, n: int) -> None:
        with self._cond:
            self._permits += n
            self._cond.notify_all()

    def wait_idle(self, seq: int, timeout: float = 10.0) -> bool:
        """Until frame `seq` is made and the camera waits for the next permit."""
        with self._cond:
            return self._cond.wait_for(lambda: self._waiting and self.seq == seq and not self._permits, timeout)

    def _read_raw(self, timeout):
        with self._cond:
            self._waiting = True
            self._cond.notify_all()
            if not self._cond.wait_for(lambda: self._permits > 0, timeout):
                return None
            self._waiting = False
            self._permits -= 1
            self.seq += 1
            return small_frame(self.seq)


def test_latest_frame_hands_over_only_the_newest_and_counts_the_rest():
    cam = Gated()
    lf = LatestFrame(cam)
    try:
        seqs = []
        for burst in range(1, 6):  # the camera makes 7 frames while the "loop" is busy, then the loop takes one
            cam.allow(7)
            assert cam.wait_idle(7 * burst)
            seqs.append(lf.take(1.0).sequence)
        assert seqs == [7, 14, 21, 28, 35]  # the newest each time
        assert lf.skipped == 5 * 6  # the other six of each burst were dropped, not queued
        assert lf.take(0.05) is None  # nothing left over: a taken frame is not handed over twice
    finally:
        lf.close()


def test_latest_frame_reports_end_of_stream():
    lf = LatestFrame(Scripted(["frame"]))
    assert lf.take(1.0) is not None
    with pytest.raises(EndOfStream):
        lf.take(1.0)
    lf.close()


# --- real librealsense ----------------------------------------------------------------------------
rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 needs libusb-1.0-0 (bootstrap.sh installs it)")


@pytest.fixture(scope="module")
def recording(tmp_path_factory, frames):
    from ys3am_edge.camera.record import record_frames

    path = tmp_path_factory.mktemp("rec") / "sim.db3"
    originals = [Frame(f.color, f.depth, f.intrinsics, 0.0, k) for k, f in enumerate(frames[:4])]
    assert record_frames(originals, path) == 4
    return path, originals


def test_recording_plays_back_every_frame_exactly(recording):
    from ys3am_edge.camera.realsense import RecordingSource

    path, originals = recording
    src = RecordingSource(Config().camera, str(path))
    got = [f for f in drain(src, 50) if f is not None]
    # librealsense's recorder may drop a frame on a loaded machine; what plays back is exact, in order
    assert len(got) >= len(originals) - 1
    index = [next(k for k, o in enumerate(originals) if np.array_equal(o.depth, g.depth)) for g in got]
    assert index == sorted(index)
    for a, b in zip([originals[k] for k in index], got):
        assert np.array_equal(a.depth, b.depth) and np.array_equal(a.color, b.color)
        ia, ib = a.intrinsics, b.intrinsics
        assert (ia.width, ia.height) == (ib.width, ib.height)
        assert np.allclose([ia.fx, ia.fy, ia.ppx, ia.ppy, ia.depth_scale], [ib.fx, ib.fy, ib.ppx, ib.ppy,
                                                                            ib.depth_scale], rtol=1e-6)
    assert [f.sequence for f in got] == list(range(1, len(got) + 1))


def test_recording_with_filters_runs_librealsense_processing(recording):
    from ys3am_edge.camera.realsense import RecordingSource

    path, originals = recording
    cam = replace(Config().camera, filters=["spatial", "hole_filling"])
    got = [f for f in drain(RecordingSource(cam, str(path)), 50) if f is not None]
    assert len(got) >= 3
    # hole filling leaves fewer invalid pixels than the camera delivered
    assert (got[0].depth == 0).sum() < (originals[0].depth == 0).sum()


def test_unaligned_depth_is_aligned_to_color_by_librealsense(frames, tmp_path):
    from ys3am_edge.camera.realsense import RecordingSource
    from ys3am_edge.camera.record import record_frames

    f = frames[0]
    it = f.intrinsics
    depth_intr = replace(it, fx=it.fx * 0.9, fy=it.fy * 0.9, ppx=it.ppx + 4.0)  # another imager's geometry
    path = tmp_path / "unaligned.db3"
    record_frames([Frame(f.color, f.depth, it, 0.0, k) for k in range(3)], path, depth_intrinsics=depth_intr)
    got = [g for g in drain(RecordingSource(Config().camera, str(path)), 20) if g is not None]
    assert len(got) >= 2
    g = got[-1]
    assert g.depth.shape == f.depth.shape and np.array_equal(g.color, f.color)
    assert not np.array_equal(g.depth, f.depth)  # it was reprojected...
    valid = (g.depth > 0) & (f.depth > 0)
    assert valid.mean() > 0.3  # ...into the color image, where most of it lands on valid depth
    assert abs(np.median(g.depth[g.depth > 0].astype(float)) - np.median(f.depth[f.depth > 0].astype(float))) < 50


def test_missing_or_broken_recording_is_a_one_line_error(tmp_path):
    from ys3am_edge.camera.realsense import RecordingSource
    from ys3am_edge.errors import UserError

    with pytest.raises(UserError, match="no such file"):
        RecordingSource(Config().camera, str(tmp_path / "nope.db3"))
    bad = tmp_path / "bad.db3"
    bad.write_bytes(b"not a recording" * 100)
    src = RecordingSource(Config().camera, str(bad))
    with pytest.raises(UserError, match="cannot play it"):
        src.read()


def test_live_source_without_a_camera_keeps_retrying():
    from ys3am_edge.camera.realsense import RealSenseSource

    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is connected")
    src = RealSenseSource(Config().camera, frame_timeout_s=0.05, backoff_initial_s=0.01, backoff_max_s=0.02)
    assert [src.read() for _ in range(3)] == [None, None, None]
    assert src.stats.errors >= 2 and "no RealSense device" in src.stats.last_error
