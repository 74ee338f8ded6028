"""Field logs on disk (MCAP): what the harvester saw, decided and sent, for the people who read them
later (Foxglove, `ys3am-edge logs`, replay). topics.py lists every topic; writer.py writes, reader.py
reads (recovering unfinished files), retention.py keeps the disk from filling across runs."""

from ys3am_edge.fieldlog.reader import LogError, LoggedFrame, LogReader, logged_frames, read_records
from ys3am_edge.fieldlog.writer import FieldLog

__all__ = ["FieldLog", "LogError", "LogReader", "LoggedFrame", "logged_frames", "read_records"]
