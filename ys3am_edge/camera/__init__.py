"""Frame sources: the D435i live, RealSense recordings, field logs, the simulator. `open_source(cfg)` picks one."""

from __future__ import annotations

from ys3am_edge.camera.base import EndOfStream, FrameSource, LatestFrame, SourceError, SourceStats
from ys3am_edge.errors import UserError

__all__ = ["EndOfStream", "FrameSource", "LatestFrame", "SourceError", "SourceStats", "open_source"]

def open_source(cfg) -> FrameSource:
    """The source `cfg.camera.source` names, configured from the [camera] table."""
    c = cfg.camera
    common = dict(frame_timeout_s=c.frame_timeout_s, backoff_initial_s=c.reconnect_backoff_s,
                  backoff_max_s=c.reconnect_backoff_max_s, reset_after=c.hardware_reset_after)
    if c.source == "sim":
        from ys3am_edge.camera.simulated import SimulatedSource

        return SimulatedSource(cfg, **common)
    if c.source == "realsense":
        from ys3am_edge.camera.realsense import RealSenseSource

        return RealSenseSource(c, **common)
    if c.source == "mcap":
        from ys3am_edge.camera.fieldlog_source import FieldLogSource

        if not c.recording_path:
            raise UserError("camera.source = 'mcap' needs camera.recording_path: the field log to play")
        return FieldLogSource(c.recording_path, **common)
    from ys3am_edge.camera.realsense import RecordingSource

    return RecordingSource(c, **common)
