"""Field logs on disk: what the harvester saw, decided and sent, for the people who read them later."""

from ys3am_edge.fieldlog.writer import FieldLog, read_records

__all__ = ["FieldLog", "read_records"]
