"""The producers: one frame of the loop (what it saw, modelled, chose and sent) -> the messages of
the per-frame topics. Run on the field log's writer thread, never on the loop's.

Everything here reads only immutable values the loop hands over (frozen stem models, instances,
detections, the frame's arrays, copied where a source may reuse them), so the loop can go on.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from ys3am_edge.fieldlog import proto
from ys3am_edge.fieldlog.topics import CAMERA_FRAME, FIELD_FRAME, ROBOT_FRAME


@dataclass
class FrameItem:
    """One processed frame as the loop hands it to the log (cheap to build: references and copies)."""

    log_ns: int  # wall clock when it was logged
    stamp_ns: int  # the capture time on the wall clock (the header stamp of every message of the frame)
    t: float  # monotonic when it was logged
    sequence: int
    capture_t: float  # monotonic capture time, as the loop used it
    intrinsics: object
    latency_ms: float = 0.0
    stage_ms: dict = field(default_factory=dict)
    detections: tuple = ()
    instances: tuple = ()
    labels: np.ndarray | None = None
    reasons: dict = field(default_factory=dict)  # instance label -> Reason
    skipped: dict = field(default_factory=dict)
    soil_plane: object = None
    outcomes: tuple = ()  # (CutTarget, outcome or None)
    gravity: object = None
    odometry: object = None
    hand_eye: tuple | None = None  # (R 3x3, t 3): p_robot = R p_cam + t
    frames_skipped: int = 0
    error: str | None = None
    color: np.ndarray | None = None  # None: images not logged for this frame
    depth: np.ndarray | None = None
    outlines: dict | None = None  # instance label -> mask outline (image points), made from `labels`
    statuses: dict = field(default_factory=dict)  # target_id -> what became of it, as far as known

    @property
    def handed_over(self) -> list:
        """The targets of this frame whose outcome the log has not seen yet (the loop hands targets
        to a sender thread; their outcomes arrive as /target records a step later)."""
        return [t.target_id for t, o in self.outcomes if o is None and t.target_id not in self.statuses]

    def take_outcomes(self) -> None:
        """Statuses of the targets whose outcome came with the frame (a loop that sends in line)."""
        for t, o in self.outcomes:
            if o is not None:
                self.statuses[t.target_id] = str(o.status)


# --- small geometry helpers --------------------------------------------------------------------
def _stamp(ns: int) -> dict:
    s, n = divmod(int(ns), 1_000_000_000)
    return {"sec": s, "nsec": n}


def _vec(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def quat_from_matrix(r) -> dict:
    """Unit quaternion (x, y, z, w) of a proper rotation matrix."""
    r = np.asarray(r, float)
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-12))
        q = [0.0, 0.0, 0.0, (r[k, j] - r[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
    n = math.sqrt(sum(c * c for c in q)) or 1.0
    return {"x": q[0] / n, "y": q[1] / n, "z": q[2] / n, "w": q[3] / n}


def quat_z_to(axis) -> dict:
    """The rotation that turns +z onto `axis` (Foxglove's cylinders stand along their z)."""
    a = np.asarray(axis, float)
    a = a / (np.linalg.norm(a) or 1.0)
    c = float(a[2])
    if c < -0.999999:
        return {"x": 1.0, "y": 0.0, "z": 0.0, "w": 0.0}
    v = np.cross([0.0, 0.0, 1.0], a)
    q = np.array([v[0], v[1], v[2], 1.0 + c])
    q /= np.linalg.norm(q)
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def _finite(v) -> bool:
    return v is not None and all(math.isfinite(float(x)) for x in v)


# --- status of each instance: what became of its cut point -------------------------------------
STATUS_COLORS = {  # RGBA 0..1; Foxglove scene spheres and image annotations
    "acked": (0.10, 0.85, 0.20, 1.0), "handed_over": (0.10, 0.75, 0.85, 1.0), "gave_up": (0.95, 0.85, 0.10, 1.0),
    "rejected": (0.90, 0.10, 0.10, 1.0), "not_sent": (0.25, 0.45, 1.00, 1.0), "skipped": (1.00, 0.55, 0.05, 1.0),
    "no_model": (0.60, 0.60, 0.60, 1.0),
}


def _outcomes_by_label(item: FrameItem) -> dict:
    out = {}
    for target, _ in item.outcomes:
        label = target.extras.get("stem_id") if isinstance(target.extras, dict) else None
        out[label] = (target, item.statuses.get(target.target_id, "handed_over"))
    return out


def instance_status(item: FrameItem, inst, by_label: dict) -> str:
    """acked / rejected / gave_up / not_sent (what the sender and controller said), handed_over
    (chosen, no outcome known), skipped (a selection reason), no_model (no usable stem)."""
    if inst.label in by_label:
        return by_label[inst.label][1]
    if inst.stem is None or not inst.stem.ok:
        return "no_model"
    return "skipped"


def _color(rgba) -> dict:
    return {"r": rgba[0], "g": rgba[1], "b": rgba[2], "a": rgba[3]}


# --- the messages -------------------------------------------------------------------------------
def _reason(item: FrameItem, label: int):
    r = item.reasons.get(label)
    return None if r is None else getattr(r, "value", str(r))


def stem_json(stem) -> dict:
    """StemModel.to_json() plus each section's axis (the scene and a replay need the direction)."""
    d = stem.to_json()
    for sec_json, sec in zip(d["sections"], stem.sections):
        sec_json["axis"] = [round(float(x), 6) for x in sec.axis] if _finite(sec.axis) else None
    return d


def frame_record(item: FrameItem, images: list[str]) -> dict:
    intr = item.intrinsics
    return {
        "t": round(item.t, 6), "sequence": item.sequence, "capture_t": round(item.capture_t, 6),
        "latency_ms": round(item.latency_ms, 3), "stage_ms": {k: round(v, 3) for k, v in item.stage_ms.items()},
        "detections": [{"box": [round(float(x), 1) for x in d.box_xyxy], "score": round(float(d.score), 3)}
                       for d in item.detections],
        "stems": [{**(stem_json(i.stem) if i.stem is not None else {"id": i.label, "status": "no_model"}),
                   "instance": i.to_json(), "reason": _reason(item, i.label)} for i in item.instances],
        "skipped": dict(item.skipped), "error": item.error,
        "soil_plane": None if item.soil_plane is None else [float(x) for x in item.soil_plane],
        "intrinsics": intr.to_dict() if intr is not None else None,
        "gravity": None if item.gravity is None else [float(x) for x in item.gravity],
        "odometry": None if item.odometry is None else [float(x) for x in item.odometry],
        "frames_skipped": int(item.frames_skipped), "images": images,
        # what the selector chose and the loop handed over (the outcomes are the /target records)
        "targets": [{"target_id": t.target_id, "stem_id": t.extras.get("stem_id"),
                     "track_id": t.extras.get("track_id"), "position_m": [round(float(x), 5) for x in t.position_m],
                     "approach": [round(float(x), 4) for x in t.approach], "radius_m": round(float(t.radius_m), 5),
                     "length_m": round(float(t.length_m), 4), "confidence": round(float(t.confidence), 3),
                     "status": item.statuses.get(t.target_id, "handed_over")} for t, _ in item.outcomes],
    }


def calibration(item: FrameItem) -> dict:
    i = item.intrinsics
    k = [i.fx, 0.0, i.ppx, 0.0, i.fy, i.ppy, 0.0, 0.0, 1.0]
    p = [i.fx, 0.0, i.ppx, 0.0, 0.0, i.fy, i.ppy, 0.0, 0.0, 0.0, 1.0, 0.0]
    # librealsense's Brown-Conrady order is k1 k2 p1 p2 k3, the same as ROS/Foxglove's plumb_bob
    model = "plumb_bob" if i.model in ("brown_conrady", "modified_brown_conrady") else \
        ("none" if i.model == "none" else i.model)
    return {"timestamp": _stamp(item.stamp_ns), "frame_id": CAMERA_FRAME, "width": i.width, "height": i.height,
            "distortion_model": model, "D": [float(c) for c in i.coeffs], "K": k,
            "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], "P": p}


def transforms(item: FrameItem) -> dict:
    ts = _stamp(item.stamp_ns)
    out = []
    if item.hand_eye is not None:
        r, t = item.hand_eye
        out.append({"timestamp": ts, "parent_frame_id": ROBOT_FRAME, "child_frame_id": CAMERA_FRAME,
                    "translation": _vec(t), "rotation": quat_from_matrix(r)})
    x, y, yaw = item.odometry if item.odometry is not None else (0.0, 0.0, 0.0)
    out.append({"timestamp": ts, "parent_frame_id": FIELD_FRAME, "child_frame_id": ROBOT_FRAME,
                "translation": {"x": float(x), "y": float(y), "z": 0.0},
                "rotation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}})
    return {"transforms": out}


def scene(item: FrameItem) -> dict:
    """All of the previous frame's entities deleted, then one entity per modelled stem: its
    sections as cylinders (green when the stem is ok, grey when rejected) and its cut point as a
    sphere in the color of what became of it (STATUS_COLORS)."""
    ts = _stamp(item.stamp_ns)
    by_label = _outcomes_by_label(item)
    entities = []
    for inst in item.instances:
        stem = inst.stem
        if stem is None:
            continue
        status = instance_status(item, inst, by_label)
        body = (0.35, 0.80, 0.35, 0.55) if stem.ok else (0.55, 0.55, 0.55, 0.35)
        cylinders = [{"pose": {"position": _vec(s.center_m), "orientation": quat_z_to(s.axis)},
                      "size": {"x": 2 * s.radius_m, "y": 2 * s.radius_m, "z": s.length_m},
                      "bottom_scale": 1.0, "top_scale": 1.0, "color": _color(body)}
                     for s in stem.sections if _finite(s.center_m) and _finite(s.axis)
                     and math.isfinite(s.radius_m) and math.isfinite(s.length_m)]
        spheres, texts = [], []
        if _finite(stem.cut_point_m):
            d = 2 * stem.cut_radius_m + 0.004 if math.isfinite(stem.cut_radius_m) else 0.012
            pose = {"position": _vec(stem.cut_point_m), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
            spheres.append({"pose": pose, "size": {"x": d, "y": d, "z": d}, "color": _color(STATUS_COLORS[status])})
            reason = _reason(item, inst.label)
            why = f" ({reason})" if status == "skipped" and reason else ""
            texts.append({"pose": pose, "billboard": True, "font_size": 12.0, "scale_invariant": True,
                          "color": _color((1.0, 1.0, 1.0, 1.0)), "text": f"{inst.label} {status}{why}"})
        entities.append({"timestamp": ts, "frame_id": CAMERA_FRAME, "id": f"stem-{inst.label}",
                         "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
                         "metadata": [{"key": "status", "value": status}, {"key": "stem_status", "value": stem.status},
                                      {"key": "reason", "value": str(_reason(item, inst.label) or "")}],
                         "spheres": spheres, "cylinders": cylinders, "texts": texts,
                         "arrows": [], "cubes": [], "lines": [], "triangles": [], "models": []})
    return {"deletions": [{"timestamp": ts, "type": 1, "id": ""}], "entities": entities}


def _outline(labels: np.ndarray, label: int, box) -> list[dict]:
    """The mask's outer outline (the largest one) as image points, from the label crop in its box."""
    h, w = labels.shape
    if box is not None:
        x0, y0 = max(int(box[0]) - 2, 0), max(int(box[1]) - 2, 0)
        x1, y1 = min(int(math.ceil(box[2])) + 2, w), min(int(math.ceil(box[3])) + 2, h)
    else:
        x0, y0, x1, y1 = 0, 0, w, h
    if x1 <= x0 or y1 <= y0:
        return []
    crop = (labels[y0:y1, x0:x1] == label).astype(np.uint8)
    contours, _ = cv2.findContours(crop, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    c = cv2.approxPolyDP(max(contours, key=cv2.contourArea), 1.0, True).reshape(-1, 2)
    return [{"x": float(u + x0), "y": float(v + y0)} for u, v in c]


def outlines(item: FrameItem) -> dict:
    """Each instance's mask outline, from the label image (then the image need not be kept)."""
    if item.labels is None:
        return {}
    return {inst.label: _outline(item.labels, inst.label, None if inst.detection is None else inst.detection.box_xyxy)
            for inst in item.instances}


def annotations(item: FrameItem) -> dict:
    ts = _stamp(item.stamp_ns)
    by_label = _outcomes_by_label(item)
    points, texts = [], []
    for inst in item.instances:
        status = instance_status(item, inst, by_label)
        rgba = STATUS_COLORS[status]
        det = inst.detection
        box = None if det is None else det.box_xyxy
        outline = (item.outlines or {}).get(inst.label, [])
        if len(outline) >= 3:
            points.append({"timestamp": ts, "type": 2, "points": outline, "outline_color": _color(rgba),
                           "outline_colors": [], "fill_color": _color((*rgba[:3], 0.25)), "thickness": 1.5})
        if box is not None:
            x0, y0, x1, y1 = (float(v) for v in box)
            corners = [{"x": x0, "y": y0}, {"x": x1, "y": y0}, {"x": x1, "y": y1}, {"x": x0, "y": y1}]
            points.append({"timestamp": ts, "type": 2, "points": corners, "outline_color": _color(rgba),
                           "outline_colors": [], "fill_color": _color((0.0, 0.0, 0.0, 0.0)), "thickness": 2.0})
            texts.append({"timestamp": ts, "position": {"x": x0, "y": max(y0 - 4.0, 10.0)},
                          "text": f"{inst.label}: {det.score:.2f} {status}", "font_size": 12.0,
                          "text_color": _color(rgba), "background_color": _color((0.0, 0.0, 0.0, 0.6))})
    return {"circles": [], "points": points, "texts": texts}


def color_message(item: FrameItem, fmt: str) -> bytes:
    """JPEG (quality 90) or PNG (lossless) of the RGB frame, as foxglove.CompressedImage."""
    bgr = cv2.cvtColor(item.color, cv2.COLOR_RGB2BGR)
    if fmt == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise ValueError("color image could not be encoded")
    return proto.compressed_image(item.stamp_ns, CAMERA_FRAME, buf.tobytes(), fmt)


def depth_message(item: FrameItem) -> bytes:
    d = np.ascontiguousarray(item.depth, dtype="<u2")
    h, w = d.shape
    return proto.raw_image(item.stamp_ns, CAMERA_FRAME, w, h, "16UC1", 2 * w, d.tobytes())


def labels_message(item: FrameItem) -> bytes:
    lab = item.labels
    if lab.max(initial=0) < 256:
        lab, enc, bpp = lab.astype(np.uint8), "mono8", 1
    else:
        lab, enc, bpp = np.ascontiguousarray(lab, dtype="<u2"), "mono16", 2
    h, w = lab.shape
    return proto.raw_image(item.stamp_ns, CAMERA_FRAME, w, h, enc, bpp * w, lab.tobytes())


# --- JSON ---------------------------------------------------------------------------------------
def _default(o):
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (bytes, bytearray)):
        return o.hex()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    return str(o)


def _clean(o):
    """NaN and infinities become null (JSON has neither; Foxglove would refuse the message)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (np.floating, np.integer, np.bool_, np.ndarray)):
        return _clean(_default(o))
    return o


def to_json_bytes(obj) -> bytes:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_default).encode()
    except ValueError:  # a NaN somewhere: clean the whole object once
        return json.dumps(_clean(obj), separators=(",", ":"), allow_nan=False, default=_default).encode()


def decode_bus(fields: dict) -> dict:
    """A bus record with the DBC's message name and physical signal values added, or the reason
    it is not a valid message of the protocol (`problem`: crc, dlc, unknown_id, ...)."""
    out = dict(fields)
    out.setdefault("name", None)
    out.setdefault("signals", None)
    out.setdefault("problem", None)
    try:
        from firmware_bridge.protocol import ProtocolError, WireFrame, database, decode

        data = bytes.fromhex(fields["data"]) if isinstance(fields.get("data"), str) else bytes(fields.get("data", b""))
        frame = WireFrame(int(fields["id"]), data, is_error=bool(fields.get("error", False)))
        try:
            out["name"] = decode(frame).name
        except ProtocolError as err:
            out["problem"] = err.kind
            return out
        phys = database().get_message_by_frame_id(frame.arbitration_id).decode(data, decode_choices=True,
                                                                                scaling=True)
        out["signals"] = {k: (v if isinstance(v, (int, float)) else str(v)) for k, v in phys.items() if k != "crc"}
    except Exception as err:  # noqa: BLE001 - a record that cannot be decoded is still logged raw
        out["problem"] = f"undecodable: {type(err).__name__}"
    return out
