"""Write frames as a real RealSense recording: a librealsense `software_device` with a depth and a
color sensor, fed our frames and recorded by `rs.recorder` (pyrealsense2 2.59 writes .db3; older
versions .bag). The result plays back through RecordingSource like a file from a D435i. Used by the
tests and by `ys3am-edge sim record`."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np

from ys3am_edge.types import Frame, Intrinsics


def _rs_intrinsics(rs, it: Intrinsics):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = it.width, it.height, it.fx, it.fy, it.ppx, it.ppy
    i.model = getattr(rs.distortion, it.model)
    i.coeffs = list(it.coeffs)
    return i


def record_frames(frames, path: Path, fps: int = 30, depth_intrinsics: Intrinsics | None = None,
                  numbers=None) -> int:
    """Record an iterable of Frames (same intrinsics) to `path`; returns the number written.
    `depth_intrinsics` registers the depth stream with other intrinsics than color (as a D435i's
    unaligned depth is), so playback must align it. (A one-frame recording plays back empty:
    librealsense's syncer waits for a second frame before it releases the first pair.)
    `numbers`: the camera's frame number for each frame (default 1, 2, 3, ...; the timestamp is
    number / fps) — a test writes gaps or a wrong order with it, as a camera that dropped frames would."""
    import pyrealsense2 as rs

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()
    it = iter(frames)
    first = next(it, None)
    if first is None:
        raise ValueError("no frames to record")
    intr = first.intrinsics
    dev = rs.software_device()
    depth_sensor, color_sensor = dev.add_sensor("Depth"), dev.add_sensor("Color")
    streams = []
    for sensor, kind, uid, bpp, fmt, si in ((depth_sensor, rs.stream.depth, 0, 2, rs.format.z16,
                                             depth_intrinsics or intr),
                                            (color_sensor, rs.stream.color, 1, 3, rs.format.rgb8, intr)):
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp = kind, 0, uid, si.width, si.height, fps, bpp
        vs.fmt, vs.intrinsics = fmt, _rs_intrinsics(rs, si)
        streams.append(sensor.add_video_stream(vs))
    identity = rs.extrinsics()
    identity.rotation, identity.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
    streams[0].register_extrinsics_to(streams[1], identity)  # depth is already aligned to color
    depth_sensor.add_read_only_option(rs.option.depth_units, float(intr.depth_scale))
    dev.create_matcher(rs.matchers.dlr_c)
    recorder = rs.recorder(str(path), dev)
    sync = rs.syncer()
    for sensor, prof in zip((depth_sensor, color_sensor), streams):
        sensor.open(prof)
        sensor.start(sync)
    n = 0

    def push(frame: Frame, number: int) -> None:
        for sensor, prof, arr, bpp in ((depth_sensor, streams[0], frame.depth, 2),
                                       (color_sensor, streams[1], frame.color, 3)):
            f = rs.software_video_frame()
            f.pixels = np.ascontiguousarray(arr)
            f.bpp, f.stride = bpp, bpp * arr.shape[1]
            f.timestamp = number * 1000.0 / fps
            f.domain = rs.timestamp_domain.hardware_clock
            f.frame_number = number
            f.profile = prof.as_video_stream_profile()
            sensor.on_video_frame(f)
        sync.wait_for_frames(2000)

    numbers = iter(numbers) if numbers is not None else itertools.count(1)
    for number, frame in zip(numbers, [first, *it]):
        push(frame, number)
        n += 1
        # paced like a camera: the recorder writes on its own thread and drops what it cannot keep up with
        time.sleep(0.5 / fps)
    for sensor in (depth_sensor, color_sensor):
        sensor.stop()
        sensor.close()
    del recorder  # flushes and closes the file
    return n
