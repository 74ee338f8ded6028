"""The MCAP field log: every topic with a schema, one color/depth/scene per frame, the image policy,
what Foxglove's panels read (scene, annotations, calibration), bus frames decoded by name, and a
loop that never waits (a full queue drops and counts).

`synthetic()` builds one small frame with stems, a target and its outcome, with no models; the
crash and disk tests use it too."""

from __future__ import annotations

import json
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from mcap.reader import make_reader

from ys3am_edge.fieldlog import FieldLog, LogReader, logged_frames, read_records
from ys3am_edge.fieldlog.topics import TOPICS
from ys3am_edge.harvest.gates import Reason
from ys3am_edge.harvest.instance import Instance, MaskShape
from ys3am_edge.types import CutTarget, Detection, Frame, Intrinsics, Section, StemModel


def intrinsics(w: int = 64, h: int = 48) -> Intrinsics:
    return Intrinsics(w, h, w * 0.95, w * 0.95, w / 2, h / 2, "brown_conrady", (0.01, -0.02, 0.0, 0.0, 0.001), 0.001)


def synthetic(seq: int, rng, size=(48, 64), status: str = "acked", timestamp: float | None = None):
    """(frame, result, detections, instances, labels, choice) of one frame with two spears: stem 1
    becomes a target with outcome `status`, stem 2 is skipped (too short)."""
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w]
    color = np.stack([xx * 200 // w, yy * 200 // h, np.full((h, w), 90)], axis=2)
    color = (color + rng.integers(0, 20, (h, w, 3))).astype(np.uint8)  # smooth, as a camera's images are
    depth = rng.integers(300, 1200, (h, w)).astype(np.uint16)
    depth[0, :5] = 0
    labels = np.zeros((h, w), np.uint16)
    dets, instances = [], []
    for k in range(2):
        x0 = 8 + k * (w // 2)
        labels[h // 5: 4 * h // 5, x0: x0 + 4] = k + 1
        det = Detection((x0 - 1.0, h / 5 - 1, x0 + 5.0, 4 * h / 5 + 1), 0.9 - 0.2 * k)
        sections = (Section((0.01 * k, 0.05, 0.5), 0.006, 0.04, (0.0, -1.0, 0.0)),
                    Section((0.01 * k, 0.01, 0.5), 0.005, 0.04, (0.0, -0.99, 0.141)))
        stem = StemModel(k + 1, "ok", (0.01 * k, -0.01, 0.5), (0.01 * k, 0.07, 0.5), True, sections, 0.001, 0.08,
                         (0.01 * k, 0.06, 0.5), (0.0, 0.0, 1.0), 0.006, 0.002, 0.0)
        dets.append(det)
        instances.append(Instance(k + 1, det, MaskShape(int((labels == k + 1).sum()), 1.0, 0.0), stem))
    ts = time.monotonic() if timestamp is None else timestamp
    frame = Frame(color, depth, intrinsics(w, h), ts, seq, (0.0, 0.7, 0.7), (0.1 * seq, 0.0, 0.0))
    target = CutTarget(seq + 1, (0.4, 0.05 * (seq % 5), -0.3), (0.0, 0.0, -1.0), 0.006, 0.18, 0.9, ts, seq, 0.002,
                       {"stem_id": 1, "track_id": seq + 1})
    outcome = SimpleNamespace(status=status, reason="none", wire_id=seq + 100)
    result = SimpleNamespace(latency_ms=40.0 + seq, stage_ms={"detect": 10.0, "segment": 5.0, "geometry": 8.0},
                             outcomes=[(target, outcome)], error=None)
    choice = SimpleNamespace(reasons={2: Reason.TOO_SHORT_TO_HARVEST}, skipped={"too_short_to_harvest": 1})
    return frame, result, dets, instances, labels, choice


def log_frames(log: FieldLog, seqs, rng, targets: bool = True, pace_s: float = 0.0) -> None:
    """Frames through the log the way the loop hands them over (targets logged before the frame),
    `pace_s` apart (a loop makes about 10 a second here; all at once, some are dropped: never blocked)."""
    for s in seqs:
        time.sleep(pace_s)
        frame, result, dets, inst, labels, choice = synthetic(s, rng)
        if targets:
            t = result.outcomes[0][0]
            log.record("target", source="sim", source_kind="synthetic", target_id=t.target_id, wire_id=s + 100,
                       frame=s, position_m=list(t.position_m), approach=list(t.approach), radius_m=t.radius_m,
                       length_m=t.length_m, confidence=t.confidence, status="acked", reason="none", attempts=1,
                       rtt_ms=2.0)
        log.frame(frame, result, dets, inst, labels, choice, None, None, 0)


def only_file(log: FieldLog) -> Path:
    files = sorted(log.dir.glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


def test_one_mcap_with_a_schema_on_every_channel_and_each_topic_once_per_frame(tmp_path):
    rng = np.random.default_rng(1)
    log = FieldLog(tmp_path, flush_s=0.2)
    log.write_json("run.json", {"version": "test", "config": "x = 1"})
    log_frames(log, range(12), rng)
    log.record("event", kind="link_up", detail="controller status idle")
    log.record("summary", frames=12)
    log.close(timeout=10)
    path = only_file(log)
    with open(path, "rb") as f:  # mcap's own reader: the file is complete (summary section, indexes)
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None and summary.statistics.chunk_count >= 1
        by_topic = {ch.topic: (summary.schemas[ch.schema_id], summary.statistics.channel_message_counts.get(cid, 0))
                    for cid, ch in summary.channels.items()}
        assert [m.name for m in r.iter_metadata()] == ["run"]
    assert set(by_topic) == {t.name for t in TOPICS}
    for t in TOPICS:
        schema, _ = by_topic[t.name]
        assert schema.name == t.schema and schema.data and schema.encoding in ("jsonschema", "protobuf")
        if schema.encoding == "jsonschema":
            assert json.loads(schema.data)["title"] == t.schema
    for topic in ("/camera/color", "/camera/depth", "/camera/labels", "/scene", "/camera/annotations", "/tf",
                  "/camera/calibration", "/frame"):
        assert by_topic[topic][1] == 12, topic
    assert by_topic["/target"][1] == 12 and by_topic["/event"][1] == 1 and by_topic["/summary"][1] == 1
    assert json.loads((log.dir / "run.json").read_text())["version"] == "test"
    assert LogReader(log.dir).run_info()["config"] == "x = 1"
    st = log.status()
    assert st["frames"] == st["frames_with_images"] == 12 and st["writer_cpu_ms_per_frame"] > 0
    assert log.problems() == {} and log.dropped == 0


def test_a_frame_held_for_its_outcome_is_given_back_in_capture_order(tmp_path):
    """Frame 0's target is still on its way when frames 1 and 2 (no pending target) are logged: the
    writer holds frame 0's records until the outcome comes, so the file has them last; the reader
    gives the frames back in capture order (a replay tracks spears across them)."""
    from types import SimpleNamespace

    log = FieldLog(tmp_path)
    frames = [synthetic(s, np.random.default_rng(200 + s)) for s in range(3)]
    frame, result, dets, inst, labels, choice = frames[0]
    target = result.outcomes[0][0]
    held = SimpleNamespace(**{**vars(result), "outcomes": [(target, None)]})  # handed over, no outcome yet
    log.frame(frame, held, dets, inst, labels, choice, None, None, 0)
    for frame, result, dets, inst, labels, choice in frames[1:]:
        log.frame(frame, result, dets, inst, labels, choice, None, None, 0)
    time.sleep(0.3)
    log.record("target", target_id=target.target_id, frame=0, status="acked")
    log.close(timeout=10)
    in_file = [m.json()["sequence"] for m in LogReader(log.dir).messages(["/frame"])]
    assert in_file == [1, 2, 0]  # the case this test is about
    got = list(logged_frames(log.dir))
    assert [g.sequence for g in got] == [0, 1, 2]
    assert [t["status"] for t in got[0].targets] == ["acked"] and all(g.color is not None for g in got)


def test_logged_frames_give_back_what_the_loop_saw(tmp_path):
    log = FieldLog(tmp_path)
    sent = [synthetic(s, np.random.default_rng(100 + s)) for s in range(3)]
    for frame, result, dets, inst, labels, choice in sent:
        log.record("target", target_id=result.outcomes[0][0].target_id, frame=frame.sequence, status="acked")
        log.frame(frame, result, dets, inst, labels, choice, (0.0, -1.0, 0.0, 0.3), None, 5)
    log.record("target", target_id=1, frame=0, status="rejected", late=True)  # a late reply: not the frame's
    log.close(timeout=10)
    got = list(logged_frames(log.dir))
    assert [g.sequence for g in got] == [0, 1, 2]
    for g, (frame, _result, _dets, _inst, labels, _choice) in zip(got, sent):
        assert g.timestamp == pytest.approx(frame.timestamp, abs=1e-6)
        assert g.intrinsics == frame.intrinsics
        assert np.array_equal(g.depth, frame.depth) and g.depth.dtype == np.uint16  # lossless
        assert np.array_equal(g.labels, labels)
        assert g.color.shape == frame.color.shape and g.color_format == "jpeg"
        assert [t["target_id"] for t in g.targets] == [frame.sequence + 1]
        assert [s["id"] for s in g.stems] == [1, 2] and g.stems[1]["reason"] == "too_short_to_harvest"
        assert g.stems[0]["sections"][0]["axis"] == [0.0, -1.0, 0.0]
        assert g.record["soil_plane"] == [0.0, -1.0, 0.0, 0.3] and g.record["frames_skipped"] == 5
        assert g.record["odometry"] == pytest.approx(list(frame.odometry))
        f2 = g.to_frame()
        assert f2.sequence == frame.sequence and f2.gravity == frame.gravity
    assert np.abs(got[0].color.astype(int) - sent[0][0].color.astype(int)).mean() < 8  # JPEG, quality 90


def test_a_lossless_log_gives_the_color_back_exactly(tmp_path):
    log = FieldLog(tmp_path, color_format="png")
    frame, result, dets, inst, labels, choice = synthetic(0, np.random.default_rng(3))
    log.frame(frame, result, dets, inst, labels, choice)
    log.close(timeout=10)
    (g,) = logged_frames(log.dir)
    assert g.color_format == "png" and np.array_equal(g.color, frame.color)


def test_scene_annotations_calibration_and_transforms_say_what_happened(tmp_path):
    from ys3am_edge.harvest.handeye import HandEye

    log = FieldLog(tmp_path)
    frame, result, dets, inst, labels, choice = synthetic(7, np.random.default_rng(4), status="rejected")
    he = HandEye(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), np.array([0.3, 0.0, 0.5]))
    log.frame(frame, result, dets, inst, labels, choice, None, he, 0)
    log.close(timeout=10)
    msgs = {m.topic: m.json() for m in LogReader(log.dir).messages(["/scene", "/camera/annotations", "/tf",
                                                                      "/camera/calibration"])}
    scene = msgs["/scene"]
    assert scene["deletions"][0]["type"] == 1  # the previous frame's entities go
    e1, e2 = scene["entities"]
    assert len(e1["cylinders"]) == 2 and len(e1["spheres"]) == 1  # one cylinder per section, one cut point
    assert e1["cylinders"][0]["size"]["z"] == pytest.approx(0.04) and e1["cylinders"][0]["size"]["x"] == 0.012
    q = e1["cylinders"][0]["pose"]["orientation"]  # +z turned onto the section axis (0, -1, 0)
    assert (q["x"], q["y"], q["z"]) == pytest.approx((0.7071, 0.0, 0.0), abs=1e-3)
    status = {e["id"]: {kv["key"]: kv["value"] for kv in e["metadata"]}["status"] for e in scene["entities"]}
    assert status == {"stem-1": "rejected", "stem-2": "skipped"}
    assert e1["spheres"][0]["color"] != e2["spheres"][0]["color"]
    ann = msgs["/camera/annotations"]
    loops = [p for p in ann["points"] if p["type"] == 2]
    assert len(loops) == 4  # a mask outline and a box per instance
    outline = loops[0]["points"]
    us = [p["x"] for p in outline]
    assert min(us) >= 7 and max(us) <= 12  # the mask of stem 1 is columns 8..11
    assert ann["texts"][0]["text"].startswith("1: 0.90 rejected")
    cal = msgs["/camera/calibration"]
    assert cal["K"] == [frame.intrinsics.fx, 0.0, 32.0, 0.0, frame.intrinsics.fy, 24.0, 0.0, 0.0, 1.0]
    assert cal["distortion_model"] == "plumb_bob" and len(cal["D"]) == 5 and len(cal["P"]) == 12
    tf = {(t["parent_frame_id"], t["child_frame_id"]): t for t in msgs["/tf"]["transforms"]}
    cam = tf[("robot_base", "camera_color_optical_frame")]
    assert cam["translation"] == {"x": 0.3, "y": 0.0, "z": 0.5}
    assert tf[("field", "robot_base")]["translation"]["x"] == pytest.approx(0.7)  # odometry x of frame 7


@pytest.mark.parametrize("policy, every, expect", [("all", 30, [0, 1, 3, 4, 9, 10, 11]),
                                                   ("every_n", 3, [0, 3, 9]),
                                                   ("every_n", 0, []), ("none", 30, [])])
def test_image_policy_counts_processed_frames_not_sequence_multiples(tmp_path, policy, every, expect):
    log = FieldLog(tmp_path, images=policy, images_every=every)
    log_frames(log, [0, 1, 3, 4, 9, 10, 11], np.random.default_rng(5), targets=False)
    log.close(timeout=10)
    assert [m.sequence for m in LogReader(log.dir).messages(["/camera/color"])] == expect
    assert len(read_records(log.dir, "frame")) == 7  # the records of every frame, images or not


def test_bus_frames_are_decoded_by_name(tmp_path):
    from firmware_bridge.protocol import HostHeartbeat, encode_message

    frame = encode_message(HostHeartbeat("degraded", 12), 3)
    log = FieldLog(tmp_path)
    log.record("bus", dir="tx", id=frame.arbitration_id, data=frame.data.hex(), error=False)
    log.record("bus", dir="rx", id=0x7FF, data="00", error=False)
    log.close(timeout=10)
    ok, unknown = read_records(log.dir, "bus")
    assert ok["name"] == "HOST_HEARTBEAT" and ok["signals"]["host_state"] == "degraded" and ok["problem"] is None
    assert ok["data"] == frame.data.hex() and ok["dir"] == "tx"
    assert unknown["name"] is None and unknown["problem"] == "unknown_id"


def test_a_slow_disk_never_blocks_the_loop_it_drops_and_counts(tmp_path):
    class Slow:
        def __init__(self, path):
            self.f = open(path, "xb", buffering=0)

        def write(self, b):
            time.sleep(0.05)
            return self.f.write(b)

        def __getattr__(self, name):
            return getattr(self.f, name)

    log = FieldLog(tmp_path, queue_size=8, opener=Slow, flush_s=0.01)
    rng = np.random.default_rng(6)
    t0 = time.perf_counter()
    log_frames(log, range(40), rng)
    for k in range(200):
        log.record("event", kind="test", detail=str(k))
    spent = time.perf_counter() - t0
    log.close(timeout=10)
    assert spent < 2.0  # 40 frames and 240 records handed over while each write takes 50 ms
    assert log.dropped > 0 and log.problems()["fieldlog_queue_full"] > 0
    assert log.status()["loop_ms_per_frame"] is not None


def test_an_unknown_topic_is_a_programming_error(tmp_path):
    log = FieldLog(tmp_path)
    with pytest.raises(ValueError, match="no topic 'images'"):
        log.record("images", x=1)
    log.close()
    with pytest.raises(ValueError, match="images must be one of"):
        FieldLog(tmp_path, images="some")


def test_the_registry_table_names_every_topic():
    from ys3am_edge.fieldlog.topics import table

    text = table()
    assert all(f"`{t.name}`" in text for t in TOPICS)
    assert {t.priority for t in TOPICS} == {"keep", "record", "image"}
    doc = (Path(__file__).resolve().parents[1] / "docs" / "fieldlog.md").read_text()
    assert all(f"`{t.name}`" in doc for t in TOPICS)  # the docs list the topics the code logs


def test_a_long_run_rolls_over_to_complete_files_read_as_one_log(tmp_path, monkeypatch):
    from ys3am_edge.fieldlog import writer

    monkeypatch.setattr(writer, "ROLL_BYTES", 30_000)
    log = FieldLog(tmp_path, chunk_bytes=8_000)
    log.write_json("run.json", {"version": "roll"})
    log_frames(log, range(12), np.random.default_rng(7), pace_s=0.01)
    log.close(timeout=10)
    files = sorted(log.dir.glob("*.mcap"))
    assert len(files) >= 3
    reader = LogReader(log.dir)
    seqs = [m.json()["sequence"] for m in reader.messages(["/frame"])]
    assert seqs == list(range(12)) and all(r.finished for r in reader.reports)
    for f in files:  # each file stands alone: schemas and the run's metadata in every one
        with open(f, "rb") as fh:
            r = make_reader(fh)
            assert [m.name for m in r.iter_metadata()] == ["run"] and len(r.get_summary().channels) == len(TOPICS)
