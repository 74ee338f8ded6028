"""RealSense sources through pyrealsense2: the live D435i and recordings (.bag / .db3).

Both deliver the same Frame: color RGB8, depth Z16 aligned to color with `rs.align`, intrinsics
and depth scale read from the device (or the file), optional librealsense post-processing on depth
before alignment, and (live, D435i) the gravity direction from the accelerometer in the color
optical frame. The live source reconnects through the base class; after `hardware_reset_after`
failures in a row it hardware-resets the camera. Recordings play non-real-time, so every frame is
processed in order (deterministic replay), and end with EndOfStream. A recording is played once:
a playback that fails mid-file ends it (it is never restarted from the top, which would replay
frames), and `RecordingSource.integrity` counts what played against what the file holds
(camera/integrity.py).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from ys3am_edge.camera.base import EndOfStream, FrameSource, SourceError
from ys3am_edge.camera.integrity import RecordingIntegrity
from ys3am_edge.errors import UserError
from ys3am_edge.types import Frame, Intrinsics

_MODELS = {"none": "none", "brown_conrady": "brown_conrady", "inverse_brown_conrady": "inverse_brown_conrady",
           "modified_brown_conrady": "modified_brown_conrady"}


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as err:
        raise SourceError(f"pyrealsense2 is not importable ({err}); it needs the system package libusb-1.0-0") \
            from None
    return rs


def intrinsics_of(profile, depth_scale: float) -> Intrinsics:
    """Our Intrinsics from an rs.video_stream_profile."""
    i = profile.as_video_stream_profile().get_intrinsics()
    model = str(i.model).split(".")[-1]
    return Intrinsics(int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.ppx), float(i.ppy),
                      _MODELS.get(model, "none"), tuple(float(c) for c in i.coeffs), float(depth_scale))


def make_filters(rs, names: list[str]) -> list:
    table = {"spatial": rs.spatial_filter, "temporal": rs.temporal_filter, "hole_filling": rs.hole_filling_filter}
    return [table[n]() for n in names]


def already_aligned(depth_profile, color_profile) -> bool:
    """Depth that already is in the color camera's geometry (same intrinsics, identity extrinsics),
    as in an aligned recording: `rs.align` would only add resampling artefacts."""
    d = depth_profile.as_video_stream_profile().get_intrinsics()
    c = color_profile.as_video_stream_profile().get_intrinsics()
    same = (d.width, d.height) == (c.width, c.height) and all(
        abs(a - b) < 1e-3 for a, b in ((d.fx, c.fx), (d.fy, c.fy), (d.ppx, c.ppx), (d.ppy, c.ppy)))
    try:
        ext = depth_profile.get_extrinsics_to(color_profile)
    except RuntimeError:  # no extrinsics registered (a software-device recording): nothing to align by
        return bool(same)
    identity = np.allclose(np.array(ext.rotation).reshape(3, 3), np.eye(3), atol=1e-6) and \
        np.allclose(ext.translation, 0.0, atol=1e-6)
    return bool(same and identity)


def capture_time(rs, fs, arrived: float) -> float:
    """The frame's capture time on the host monotonic clock. With the global or system time domain
    (librealsense's default for the D435i) the frame's own timestamp says how long ago the exposure
    was, so the age checks downstream include USB transfer and queueing; with the hardware clock
    only the arrival time is known."""
    domain = fs.get_frame_timestamp_domain()
    if domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
        age = time.time() - fs.get_timestamp() / 1000.0
        if 0.0 <= age < 2.0:  # a clock that disagrees more than that is not trusted
            return arrived - age
    return arrived


class _Converter:
    """frameset -> Frame: filters on depth, align to color, copy out of librealsense's buffers."""

    def __init__(self, rs, filters: list, intr: Intrinsics, align: bool = True):
        self.rs = rs
        self.filters = filters
        self.align = rs.align(rs.stream.color) if align else None
        self.intr = intr

    @classmethod
    def for_pipeline(cls, rs, profile, filter_names: list[str]) -> _Converter:
        """The converter a started pipeline needs: color intrinsics and depth scale from the device
        (or file), alignment unless the depth is already in the color geometry."""
        scale = profile.get_device().first_depth_sensor().get_depth_scale()
        color = profile.get_stream(rs.stream.color)
        align = not already_aligned(profile.get_stream(rs.stream.depth), color)
        return cls(rs, make_filters(rs, filter_names), intrinsics_of(color, scale), align)

    def __call__(self, fs, sequence: int, gravity=None, live: bool = True) -> Frame | None:
        arrived = time.monotonic()
        captured = capture_time(self.rs, fs, arrived) if live else arrived
        for f in self.filters:
            fs = f.process(fs).as_frameset()
        if self.align is not None:
            fs = self.align.process(fs)
        depth, color = fs.get_depth_frame(), fs.get_color_frame()
        if not depth or not color:
            return None
        d = np.array(depth.get_data(), dtype=np.uint16, copy=True)
        c = np.array(color.get_data(), dtype=np.uint8, copy=True)
        if c.shape != (self.intr.height, self.intr.width, 3) or d.shape != c.shape[:2]:
            raise SourceError(f"unexpected frame shapes color {c.shape} depth {d.shape}")
        return Frame(c, d, self.intr, captured, sequence, gravity)


class RealSenseSource(FrameSource):
    name = "realsense"
    realtime = True

    def __init__(self, cam, **kw):
        super().__init__(**kw)
        self.cam = cam
        self.width, self.height = (int(x) for x in cam.resolution.split("x"))
        self._pipe = None
        self._imu = None
        self._device = None
        self._gravity = None
        self._seq = 0
        self.firmware = ""

    def _open(self) -> None:
        try:
            self._open_device()
        except BaseException:
            self._close()  # a half-opened device must not keep its pipelines running
            raise

    def _open_device(self) -> None:
        rs = _rs()
        devices = list(rs.context().query_devices())
        if not devices:
            raise SourceError("no RealSense device connected")
        dev = next((d for d in devices if not self.cam.serial
                    or d.get_info(rs.camera_info.serial_number) == self.cam.serial), None)
        if dev is None:
            raise SourceError(f"no RealSense device with serial {self.cam.serial}")
        serial = dev.get_info(rs.camera_info.serial_number)
        self.firmware = dev.get_info(rs.camera_info.firmware_version)
        self._device = dev
        cfg = rs.config()
        cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.cam.fps)
        cfg.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.cam.fps)
        pipe = rs.pipeline()
        profile = pipe.start(cfg)
        self._pipe = pipe
        self._convert = _Converter.for_pipeline(rs, profile, self.cam.filters)
        if self.cam.use_imu:
            self._start_imu(rs, serial, profile.get_stream(rs.stream.color))

    def _start_imu(self, rs, serial: str, color_profile) -> None:
        """Accelerometer on its own pipeline (its rate differs from the video's); the latest sample,
        rotated into the color optical frame, is the gravity direction (pointing down)."""
        cfg = rs.config()
        cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.accel)
        lock = threading.Lock()
        try:
            imu = rs.pipeline()
            prof = imu.start(cfg, lambda f: self._on_accel(f, lock))
        except RuntimeError:
            return  # a D435 without IMU: gravity stays unknown
        ext = prof.get_stream(rs.stream.accel).get_extrinsics_to(color_profile)
        self._imu_rotation = np.array(ext.rotation, float).reshape(3, 3).T  # librealsense: column-major
        self._imu = imu

    def _on_accel(self, frame, lock) -> None:
        m = frame.as_motion_frame().get_motion_data()
        a = np.array([m.x, m.y, m.z])
        n = np.linalg.norm(a)
        if n > 1.0 and hasattr(self, "_imu_rotation"):
            g = self._imu_rotation @ (-a / n)  # the accelerometer reads the reaction to gravity
            with lock:
                self._gravity = tuple(float(x) for x in g)

    def _read_raw(self, timeout: float) -> Frame | None:
        ok, fs = self._pipe.try_wait_for_frames(int(timeout * 1000))
        if not ok:
            raise TimeoutError()
        self._seq += 1
        return self._convert(fs, self._seq, self._gravity)

    def _close(self) -> None:
        for p in (self._imu, self._pipe):
            if p is not None:
                try:
                    p.stop()
                except RuntimeError:
                    pass
        self._imu = self._pipe = None

    def _hardware_reset(self) -> bool:
        if self._device is None:
            return False
        self._device.hardware_reset()
        time.sleep(2.0)  # the camera re-enumerates on USB
        return True


class RecordingSource(FrameSource):
    """A .bag / .db3 recording, played non-real-time: every frame in order, then EndOfStream."""

    name = "recording"
    realtime = False

    def __init__(self, cam, path: str | None = None, **kw):
        super().__init__(**kw)
        self.path = Path(path or cam.recording_path)
        if not str(self.path) or not self.path.is_file():
            raise UserError(f"camera.recording_path {str(self.path)!r}: no such file")
        self.cam = cam
        self._pipe = None
        self._ended = False
        self._started = False
        self._seq = 0
        self.integrity = RecordingIntegrity.for_file(self.path)

    def _open(self) -> None:
        if self._ended:
            raise EndOfStream
        if self._started:  # the base class reopens after a failure: a file would restart from its top
            self.integrity.read_failures += 1
            self._end()
        rs = _rs()
        try:
            cfg = rs.config()
            cfg.enable_device_from_file(str(self.path), repeat_playback=False)
            cfg.enable_stream(rs.stream.depth)
            cfg.enable_stream(rs.stream.color)
            pipe = rs.pipeline()
            profile = pipe.start(cfg)
            self._playback = profile.get_device().as_playback()
            self._playback.set_real_time(False)
            self._convert = _Converter.for_pipeline(rs, profile, self.cam.filters)
        except RuntimeError as err:  # a file cannot be reconnected: this is final
            damaged = f"damaged: {self.integrity.file_problem}; " if self.integrity.file_problem else ""
            raise UserError(f"recording {self.path}: {damaged}librealsense cannot play it ({err})") from None
        self._pipe = pipe
        self._started = True

    def _end(self):
        self._ended = True
        self.integrity.ended = True
        raise EndOfStream

    def read(self) -> Frame | None:
        try:
            return super().read()
        except EndOfStream:
            self._ended = True
            raise

    def _read_raw(self, timeout: float) -> Frame | None:
        ok, fs = self._pipe.try_wait_for_frames(int(timeout * 1000))
        if not ok:
            if str(self._playback.current_status()).endswith("stopped"):
                self._end()
            raise TimeoutError()
        color, depth = fs.get_color_frame(), fs.get_depth_frame()
        if color and depth:
            self.integrity.see((color.get_frame_number(), color.get_timestamp()),
                               (depth.get_frame_number(), depth.get_timestamp()))
        self._seq += 1
        return self._convert(fs, self._seq, live=False)

    def _close(self) -> None:
        if self._pipe is not None:
            try:
                self._pipe.stop()
            except RuntimeError:
                pass
            self._pipe = None
