"""Every topic of the field log, in one place: topic -> schema -> producer -> what happens to it when
the disk is short (openpilot's `services.py` idea: one registry, nothing logged that is not in it).

Priorities, from dropped-last to dropped-first:
  keep    targets, events, the summary: never dropped while there is memory; on a full disk held
          in memory (bounded) and written when space returns.
  record  per-frame structured records (timing, stems, scene, annotations, calibration, transforms,
          bus frames): dropped while the disk is full, kept while only images are paused.
  image   color, depth, instance labels: the bulk; paused first (per-run cap, disk nearly full).

Schemas: Foxglove's well-known ones where one fits (so Foxglove's panels show them), our own
`ys3am.*` JSON schemas for the rest. Images are protobuf (proto.py: no base64), the rest JSON.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from ys3am_edge.fieldlog import proto

CAMERA_FRAME = "camera_color_optical_frame"  # realsense-ros' name, REP-103 optical frame
ROBOT_FRAME = "robot_base"
FIELD_FRAME = "field"


@dataclass(frozen=True)
class Topic:
    name: str
    schema: str
    encoding: str  # "json" or "protobuf" (the MCAP message encoding)
    priority: str  # keep | record | image
    producer: str
    description: str


TOPICS: tuple[Topic, ...] = (
    Topic("/camera/color", "foxglove.CompressedImage", "protobuf", "image", "FieldLog.frame (loop, per frame)",
          "color as captured, JPEG (or PNG when the log is made lossless)"),
    Topic("/camera/depth", "foxglove.RawImage", "protobuf", "image", "FieldLog.frame",
          "depth aligned to color, 16UC1 in depth units (raw, the zstd chunk compresses it)"),
    Topic("/camera/labels", "foxglove.RawImage", "protobuf", "image", "FieldLog.frame",
          "instance labels the segmenter wrote (mono8 or mono16; 0 background, k = instance k)"),
    Topic("/camera/calibration", "foxglove.CameraCalibration", "json", "record", "FieldLog.frame",
          "pinhole intrinsics of the color stream (the depth scale is in /frame)"),
    Topic("/camera/annotations", "foxglove.ImageAnnotations", "json", "record", "FieldLog.frame",
          "detection boxes, mask outlines, score and status per instance"),
    Topic("/tf", "foxglove.FrameTransforms", "json", "record", "FieldLog.frame",
          "robot_base <- camera (hand-eye) and field <- robot_base (odometry; identity without it)"),
    Topic("/scene", "foxglove.SceneUpdate", "json", "record", "FieldLog.frame",
          "one cylinder per section, one sphere per cut point, colored by what became of it"),
    Topic("/frame", "ys3am.Frame", "json", "record", "FieldLog.frame",
          "timing per stage, detections, stems, reasons, soil plane, intrinsics with depth scale"),
    Topic("/bus", "ys3am.BusFrame", "json", "record", "FieldLog.record('bus') (link tap)",
          "every CAN/serial frame in and out, raw and decoded by the DBC's names"),
    Topic("/target", "ys3am.Target", "json", "keep", "FieldLog.record('target') (loop)",
          "what was sent and what became of it (the last record of a wire_id is its outcome)"),
    Topic("/event", "ys3am.Event", "json", "keep", "FieldLog.record('event') (loop, link, camera, log)",
          "camera, link, e-stop, errors, field-log pauses, retention"),
    Topic("/log", "foxglove.Log", "json", "keep", "FieldLog.record('event')",
          "the same events for Foxglove's Log panel"),
    Topic("/summary", "ys3am.Summary", "json", "keep", "FieldLog.record('summary') (run, at the end)",
          "the run's summary, as `run --summary-json` writes it"),
)
BY_NAME = {t.name: t for t in TOPICS}
# FieldLog.record(kind, ...) -> the topics it goes to
RECORD_TOPICS = {"target": ("/target",), "event": ("/event", "/log"), "bus": ("/bus",), "summary": ("/summary",)}
PRIORITY_RANK = {"keep": 0, "record": 1, "image": 2}
RUN_METADATA = "run"  # the MCAP metadata record holding run.json (as {"json": ...})


# --- JSON schemas ------------------------------------------------------------------------------
def _obj(props: dict, required: tuple = (), title: str | None = None) -> dict:
    o = {"type": "object", "properties": props}
    if required:
        o["required"] = list(required)
    if title:
        o["title"] = title
    return o


def _arr(items: dict) -> dict:
    return {"type": "array", "items": items}


NUM, INT, STR, BOOL = {"type": "number"}, {"type": "integer"}, {"type": "string"}, {"type": "boolean"}
ANY = {}
NULLNUM = {"type": ["number", "null"]}
TIME = _obj({"sec": INT, "nsec": INT}, ("sec", "nsec"))
VEC3 = _obj({"x": NUM, "y": NUM, "z": NUM})
QUAT = _obj({"x": NUM, "y": NUM, "z": NUM, "w": NUM})
POSE = _obj({"position": VEC3, "orientation": QUAT})
COLOR = _obj({"r": NUM, "g": NUM, "b": NUM, "a": NUM})
POINT2 = _obj({"x": NUM, "y": NUM})
KV = _arr(_obj({"key": STR, "value": STR}))

_JSON_SCHEMAS = {
    "foxglove.CameraCalibration": _obj({
        "timestamp": TIME, "frame_id": STR, "width": INT, "height": INT, "distortion_model": STR,
        "D": _arr(NUM), "K": _arr(NUM), "R": _arr(NUM), "P": _arr(NUM)}),
    "foxglove.FrameTransforms": _obj({"transforms": _arr(_obj({
        "timestamp": TIME, "parent_frame_id": STR, "child_frame_id": STR, "translation": VEC3,
        "rotation": QUAT}))}),
    "foxglove.SceneUpdate": _obj({
        "deletions": _arr(_obj({"timestamp": TIME, "type": {"type": "integer", "description": "0 MATCHING_ID, 1 ALL"},
                                "id": STR})),
        "entities": _arr(_obj({
            "timestamp": TIME, "frame_id": STR, "id": STR, "lifetime": TIME, "frame_locked": BOOL, "metadata": KV,
            "spheres": _arr(_obj({"pose": POSE, "size": VEC3, "color": COLOR})),
            "cylinders": _arr(_obj({"pose": POSE, "size": VEC3, "bottom_scale": NUM, "top_scale": NUM,
                                    "color": COLOR})),
            "texts": _arr(_obj({"pose": POSE, "billboard": BOOL, "font_size": NUM, "scale_invariant": BOOL,
                                "color": COLOR, "text": STR})),
            "arrows": _arr(ANY), "cubes": _arr(ANY), "lines": _arr(ANY), "triangles": _arr(ANY),
            "models": _arr(ANY)}))}),
    "foxglove.ImageAnnotations": _obj({
        "circles": _arr(_obj({"timestamp": TIME, "position": POINT2, "diameter": NUM, "thickness": NUM,
                              "fill_color": COLOR, "outline_color": COLOR})),
        "points": _arr(_obj({"timestamp": TIME,
                             "type": {"type": "integer",
                                      "description": "0 UNKNOWN, 1 POINTS, 2 LINE_LOOP, 3 LINE_STRIP, 4 LINE_LIST"},
                             "points": _arr(POINT2), "outline_color": COLOR, "outline_colors": _arr(COLOR),
                             "fill_color": COLOR, "thickness": NUM})),
        "texts": _arr(_obj({"timestamp": TIME, "position": POINT2, "text": STR, "font_size": NUM,
                            "text_color": COLOR, "background_color": COLOR}))}),
    "foxglove.Log": _obj({"timestamp": TIME,
                          "level": {"type": "integer", "description": "1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},
                          "message": STR, "name": STR, "file": STR, "line": INT}),
    "ys3am.Frame": _obj({
        "t": NUM, "sequence": INT, "capture_t": {"type": "number", "description": "monotonic s (host clock)"},
        "latency_ms": NUM, "stage_ms": {"type": "object", "additionalProperties": NUM},
        "detections": _arr(_obj({"box": _arr(NUM), "score": NUM})),
        "stems": _arr({"type": "object", "description": "StemModel.to_json() + section axes + instance + reason"}),
        "skipped": {"type": "object", "additionalProperties": INT}, "soil_plane": {"type": ["array", "null"]},
        "intrinsics": {"type": "object", "description": "RealSense fields + depth_scale (types.Intrinsics)"},
        "gravity": {"type": ["array", "null"]}, "odometry": {"type": ["array", "null"],
                                                              "description": "field_from_robot x, y, yaw"},
        "frames_skipped": INT, "images": _arr(STR)}, ("sequence", "capture_t")),
    "ys3am.Target": _obj({
        "t": NUM, "source": STR, "source_kind": STR, "target_id": INT, "wire_id": {"type": ["integer", "null"]},
        "frame": INT, "position_m": _arr(NUM), "approach": _arr(NUM), "radius_m": NUM, "length_m": NUM,
        "confidence": NUM, "status": STR, "reason": {"type": ["string", "null"]},
        "attempts": {"type": ["integer", "null"]}, "rtt_ms": NULLNUM, "late": BOOL, "after_give_up_ms": NUM},
        ("target_id", "status")),
    "ys3am.BusFrame": _obj({"t": NUM, "dir": STR, "id": INT, "data": {"type": "string", "description": "hex"},
                            "error": BOOL, "name": {"type": ["string", "null"]},
                            "signals": {"type": ["object", "null"]}, "problem": {"type": ["string", "null"]}},
                           ("dir", "id", "data")),
    "ys3am.Event": _obj({"t": NUM, "kind": STR, "detail": ANY}, ("kind",)),
    "ys3am.Summary": {"type": "object", "description": "the run's summary (runtime/main.py)"},
}


def schema_record(schema_name: str) -> tuple[str, bytes]:
    """(schema encoding, schema data) for a channel's schema record."""
    if schema_name in _JSON_SCHEMAS:
        body = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": schema_name,
                **_JSON_SCHEMAS[schema_name]}
        return "jsonschema", json.dumps(body, separators=(",", ":")).encode()
    return "protobuf", proto.schema_data(schema_name)


def table() -> str:
    """The registry as a Markdown table (docs/fieldlog.md quotes it)."""
    lines = ["| topic | schema | encoding | priority | producer | what |", "|---|---|---|---|---|---|"]
    lines += [f"| `{t.name}` | `{t.schema}` | {t.encoding} | {t.priority} | {t.producer} | {t.description} |"
              for t in TOPICS]
    return "\n".join(lines)
