"""Foxglove's image messages as protobuf, built in code (no .proto files, no protoc).

Why protobuf for images and JSON for everything else: Foxglove's JSON encoding carries `bytes`
fields as base64, a third larger and a pass over every byte of every frame; protobuf carries them
as they are. The small structured topics stay JSON (readable with `jq`, no schema compiler).

Field names and numbers are Foxglove's published ones (`foxglove.CompressedImage`,
`foxglove.RawImage`); the schema record of each channel is the serialized FileDescriptorSet, which
is what Foxglove reads to decode them. `google.protobuf` comes with onnxruntime.
"""

from __future__ import annotations

from functools import cache

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

_F = descriptor_pb2.FieldDescriptorProto

# name -> [(field, number, type, type_name)] ; type_name only for message fields
_MESSAGES = {
    "CompressedImage": [("timestamp", 1, _F.TYPE_MESSAGE, ".google.protobuf.Timestamp"),
                        ("frame_id", 4, _F.TYPE_STRING, None),
                        ("data", 2, _F.TYPE_BYTES, None),
                        ("format", 3, _F.TYPE_STRING, None)],
    "RawImage": [("timestamp", 1, _F.TYPE_MESSAGE, ".google.protobuf.Timestamp"),
                 ("frame_id", 7, _F.TYPE_STRING, None),
                 ("width", 2, _F.TYPE_FIXED32, None),
                 ("height", 3, _F.TYPE_FIXED32, None),
                 ("encoding", 4, _F.TYPE_STRING, None),
                 ("step", 5, _F.TYPE_FIXED32, None),
                 ("data", 6, _F.TYPE_BYTES, None)],
}


def _file(name: str) -> descriptor_pb2.FileDescriptorProto:
    f = descriptor_pb2.FileDescriptorProto(name=f"foxglove/{name}.proto", package="foxglove", syntax="proto3",
                                           dependency=["google/protobuf/timestamp.proto"])
    m = f.message_type.add(name=name)
    for field, number, typ, type_name in _MESSAGES[name]:
        fd = m.field.add(name=field, number=number, type=typ, label=_F.LABEL_OPTIONAL, json_name=field)
        if type_name:
            fd.type_name = type_name
    return f


@cache
def _pool_and_sets() -> tuple[descriptor_pool.DescriptorPool, dict[str, bytes]]:
    pool = descriptor_pool.DescriptorPool()
    ts = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts)
    pool.Add(ts)
    sets = {}
    for name in _MESSAGES:
        f = _file(name)
        pool.Add(f)
        sets[f"foxglove.{name}"] = descriptor_pb2.FileDescriptorSet(file=[ts, f]).SerializeToString()
    return pool, sets


def schema_data(schema_name: str) -> bytes:
    """The FileDescriptorSet (serialized) that a channel's schema record holds."""
    return _pool_and_sets()[1][schema_name]


@cache
def message_class(schema_name: str):
    pool, _ = _pool_and_sets()
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def _stamp(msg, wall_ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(wall_ns), 1_000_000_000)


def compressed_image(wall_ns: int, frame_id: str, data: bytes, fmt: str) -> bytes:
    m = message_class("foxglove.CompressedImage")(frame_id=frame_id, data=data, format=fmt)
    _stamp(m, wall_ns)
    return m.SerializeToString()


def raw_image(wall_ns: int, frame_id: str, width: int, height: int, encoding: str, step: int, data: bytes) -> bytes:
    m = message_class("foxglove.RawImage")(frame_id=frame_id, width=width, height=height, encoding=encoding,
                                            step=step, data=data)
    _stamp(m, wall_ns)
    return m.SerializeToString()


def decode(schema_name: str, data: bytes):
    """A message of one of the schemas above, parsed (raises on bytes that are not one)."""
    return message_class(schema_name).FromString(data)
