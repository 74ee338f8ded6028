"""The harvest loop with the shipped models, real ONNX Runtime sessions, the controller simulator on a
virtual CAN bus, a recording made by the test through real librealsense, and faults."""

from __future__ import annotations

import time
import uuid
from dataclasses import replace

import numpy as np
import pytest

from firmware_bridge.client import ClientSettings, ControllerClient
from firmware_bridge.protocol import CUT_TARGET
from firmware_bridge.simulator import ControllerSimulator, SimulatorSettings
from firmware_bridge.transport import LinkSettings, open_link
from ys3am_edge.camera.base import EndOfStream, FrameSource
from ys3am_edge.config import Config
from ys3am_edge.fieldlog import FieldLog, LogReader, read_records
from ys3am_edge.geometry.stem import params_from_config
from ys3am_edge.harvest.handeye import HandEye
from ys3am_edge.harvest.select import Grade, SelectionRules, TargetSelector
from ys3am_edge.runtime.bridge import workspace
from ys3am_edge.runtime.loop import HarvestLoop
from ys3am_edge.runtime.perception import Perception
from ys3am_edge.types import Frame

CFG = Config()


@pytest.fixture(scope="module")
def perception():
    return Perception.from_config(CFG.models)


@pytest.fixture(scope="module")
def sim_frames(frames):
    return [Frame(f.color, f.depth, f.intrinsics, 0.0, k) for k, f in enumerate(frames)]


class ListSource(FrameSource):
    """Frames from a list, each stamped with the time it is read; then the end."""

    name = "list"
    realtime = False

    def __init__(self, frames):
        super().__init__(frame_timeout_s=0.1)
        self.frames = list(frames)

    def _open(self):
        pass

    def _read_raw(self, timeout):
        if not self.frames:
            raise EndOfStream
        f = self.frames.pop(0)
        return Frame(f.color, f.depth, f.intrinsics, time.monotonic(), f.sequence)


@pytest.fixture
def bus():
    ls = LinkSettings(channel=f"loop-{uuid.uuid4().hex}")
    sim = ControllerSimulator(open_link(ls), SimulatorSettings(cycle_time_s=0.01, queue_size=64)).start()
    client = ControllerClient(open_link(ls), ClientSettings()).start()
    assert client.wait_link_up(2.0)
    yield sim, client
    client.close()
    sim.close()


def make_loop(source, perception, client, fieldlog=None, max_targets=4, confirm_frames=1):
    # every length cut; each test frame is its own scene, so one frame confirms a spear unless asked
    rules = replace(SelectionRules.from_config(CFG.harvest), grade=Grade("custom", 0.0, 1.0, 0.0),
                    confirm_frames=confirm_frames)
    selector = TargetSelector(rules, HandEye.from_config(CFG.hand_eye), workspace(CFG.bridge))
    return HarvestLoop(source, perception, params_from_config(CFG), selector, client, fieldlog,
                       max_targets_per_frame=max_targets)


def run_to_end(loop):
    results = []
    while True:
        try:
            r = loop.step()
        except EndOfStream:
            loop.drain(3.0)  # the outcomes of the last targets handed over
            return results
        if r is not None:
            results.append(r)


def test_loop_detects_models_and_sends_targets_that_are_acknowledged(perception, sim_frames, bus, tmp_path):
    sim, client = bus
    log = FieldLog(tmp_path, images="every_n", images_every=2)
    loop = make_loop(ListSource(sim_frames), perception, client, log)
    results = run_to_end(loop)
    assert client.wait_cuts_reported(2.0)  # the controller has cut all it accepted ...
    loop.take_cuts()  # ... and the loop has heard of it
    log.close()
    assert len(results) == len(sim_frames) and all(r.error is None for r in results)
    assert sum(r.detections for r in results) >= len(sim_frames)  # the shipped detector finds spears
    assert loop.stems_ok > 0 and loop.targets_acked > 0
    assert sim.counters["accepted"] == loop.targets_acked
    s = loop.summary(1.0)
    assert set(s) >= {"frames", "frames_skipped", "fps", "latency_ms", "stage_ms", "stems", "targets_sent",
                      "targets_acked", "targets_rejected", "errors"}
    assert s["stage_ms"]["detect"]["p50"] > 0 and s["latency_ms"]["p95"] >= s["latency_ms"]["p50"]
    # the field log has every frame, every target and the images of every 2nd frame
    recs = read_records(log.dir)
    assert sum(r["topic"] == "frame" for r in recs) == len(sim_frames)
    assert sum(r["topic"] == "target" for r in recs) == loop.targets_sent
    colors = [m.sequence for m in LogReader(log.dir).messages(["/camera/color"])]
    assert colors == list(range(0, len(sim_frames), 2))
    # each finished cut the controller reported is an event, with the target it was
    done = [e for e in read_records(log.dir, "event") if e["kind"] == "cut_done"]
    assert len(done) == s["cuts_done"] > 0
    assert {e["target_id"] for e in done} <= {r["target_id"] for r in recs if r["topic"] == "target"}


def test_targets_in_the_robot_frame_are_inside_the_workspace(perception, sim_frames, bus):
    sim, client = bus
    loop = make_loop(ListSource(sim_frames), perception, client)
    run_to_end(loop)
    ws = workspace(CFG.bridge)
    assert sim.accepted and all(ws.contains(tuple(round(c, 3) for c in t.position_m)) for t in sim.accepted)


def test_the_same_spear_is_not_sent_twice(perception, sim_frames, bus):
    sim, client = bus
    dry = run_to_end(make_loop(ListSource(sim_frames), perception, None))
    frame = sim_frames[next(k for k, r in enumerate(dry) if r.targets > 0)]
    # a harvester standing still (no odometry: field frame = robot frame) over the same spears for
    # 40 frames: confirmed after 3 frames, sent then, never again
    loop = make_loop(ListSource([replace(frame, sequence=k) for k in range(40)]), perception, client,
                     confirm_frames=3)
    results = run_to_end(loop)
    assert results[0].targets == 0 and results[1].targets == 0  # seen, not yet confirmed
    assert results[2].targets > 0
    sent = [t.extras["track_id"] for r in results for t, _ in r.outcomes]
    assert len(sent) == len(set(sent)) == loop.targets_acked  # each spear once, all acknowledged
    assert all(r.targets == 0 for r in results[10:])  # already accepted: remembered
    assert results[-1].choice.skipped.get("already_sent") == len(sent)
    # the controller reported each cut finished; the same frame still shows every spear standing at
    # its cut point, so no cut is verified (the sent tracks keep the wide angle)
    s = loop.summary(1.0)
    assert s["cuts_done"] == loop.targets_acked and s["cuts_aborted"] == 0
    assert s["cuts_not_verified"] == loop.targets_acked and s["cuts_verified"] == 0


def test_link_down_mid_run_holds_targets_back_and_never_queues_them(perception, sim_frames, bus):
    sim, client = bus
    on_bus = []
    client.link.add_tap(lambda d, f: on_bus.append(f) if d == "tx" and f.arbitration_id == CUT_TARGET else None)
    sim.set_fault("silent", True)
    assert _wait(lambda: not client.link_up)
    loop = make_loop(ListSource(sim_frames[:3]), perception, client)
    run_to_end(loop)
    assert loop.stats.counts["targets_held_back"] > 0 and loop.targets_sent == 0 and on_bus == []
    sim.set_fault("silent", False)
    assert _wait(lambda: client.link_up)
    # after recovery only new frames produce targets: the held ones were not kept for later
    loop2 = make_loop(ListSource(sim_frames[3:4]), perception, client)
    results = run_to_end(loop2)
    assert all(t.frame_sequence == 3 for t, _ in results[0].outcomes)


def test_a_failing_stage_skips_the_frame_with_a_reason(sim_frames, bus):
    sim, client = bus

    class Broken:
        def detect(self, rgb):
            raise RuntimeError("onnxruntime session died")

        def segment(self, rgb, dets):
            return np.zeros(rgb.shape[:2], np.uint16)

    loop = make_loop(ListSource(sim_frames[:2]), Broken(), client)
    results = run_to_end(loop)
    assert [r.error for r in results] == ["stage:detect:RuntimeError"] * 2
    assert loop.errors == {"stage:detect:RuntimeError": 2}


def test_a_recording_made_here_plays_through_the_same_loop(perception, sim_frames, bus, tmp_path):
    """Replay regression: frames -> software_device -> rs.recorder -> .db3 -> RecordingSource -> loop
    gives the same spears and cut points as the frames themselves."""
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 needs libusb-1.0-0")
    from ys3am_edge.camera.realsense import RecordingSource
    from ys3am_edge.camera.record import record_frames

    sim, client = bus
    path = tmp_path / "field.db3"
    record_frames(sim_frames[:3], path)
    src = RecordingSource(CFG.camera, str(path))
    played = []

    class Tap(FrameSource):  # the recording source, remembering which frames came through
        name = "tap"
        realtime = False

        def read(self):
            f = src.read()
            if f is not None:
                played.append(next(k for k in range(3) if np.array_equal(sim_frames[k].depth, f.depth)))
            return f

    replayed = run_to_end(make_loop(Tap(), perception, None))
    # librealsense's recorder may drop a frame on a loaded machine; whatever plays must be in order
    # and give the same spears as the frame itself
    assert len(replayed) >= 2 and played == sorted(played)
    direct = run_to_end(make_loop(ListSource([sim_frames[k] for k in played]), perception, None))
    for a, b in zip(replayed, direct):
        assert (a.detections, a.stems_ok) == (b.detections, b.stems_ok)


def _wait(cond, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not cond():
        time.sleep(0.01)
    return cond()


def test_a_flaky_camera_does_not_stop_the_loop(perception, sim_frames):
    """Timeouts, exceptions and all-zero depth from the camera: the loop keeps stepping (returning
    None for the bad moments) and processes every good frame."""
    from ys3am_edge.camera.base import LatestFrame

    class Flaky(FrameSource):
        name = "flaky"

        def __init__(self):
            super().__init__(frame_timeout_s=0.02, backoff_initial_s=0.0, backoff_max_s=0.0)
            self.n = 0

        def _open(self):
            pass

        def _read_raw(self, timeout):
            self.n += 1
            time.sleep(0.005)
            kind = self.n % 4
            f = sim_frames[self.n % len(sim_frames)]
            if kind == 1:
                raise TimeoutError()
            if kind == 2:
                raise RuntimeError("USB error")
            if kind == 3:
                return Frame(f.color, np.zeros_like(f.depth), f.intrinsics, time.monotonic(), self.n)
            return Frame(f.color, f.depth, f.intrinsics, time.monotonic(), self.n)

    frames = LatestFrame(Flaky())
    loop = make_loop(frames, perception, None)
    t0 = time.monotonic()
    done = 0
    while time.monotonic() - t0 < 1.5:
        r = loop.step(timeout=0.05)
        done += r is not None
    frames.close()
    st = frames.source.stats
    assert done >= 3 and st.timeouts >= 3 and st.invalid_frames >= 3 and st.errors >= 9 and st.reconnects >= 3
    assert loop.errors == {}  # the camera's trouble is the source's to count, not a stage error


def test_a_dead_capture_thread_is_fatal_for_the_loop(perception):
    from ys3am_edge.camera.base import CaptureDied, LatestFrame

    class Buggy(FrameSource):
        name = "buggy"

        def _open(self):
            pass

        def read(self):  # a bug below the base class's handling
            raise KeyboardInterrupt("not a camera problem")

    frames = LatestFrame(Buggy())
    loop = make_loop(frames, perception, None)
    with pytest.raises(CaptureDied, match="capture thread died"):
        for _ in range(5):
            loop.step(timeout=0.2)


def test_a_full_controller_is_not_offered_targets_every_frame(perception, sim_frames):
    ls = LinkSettings(channel=f"busy-{uuid.uuid4().hex}")
    sim = ControllerSimulator(open_link(ls), SimulatorSettings(cycle_time_s=30.0, queue_size=1)).start()
    client = ControllerClient(open_link(ls), ClientSettings()).start()
    try:
        assert client.wait_link_up(2.0)
        frames = [replace(f, sequence=k) for k, f in enumerate(sim_frames * 3)]
        loop = make_loop(ListSource(frames), perception, client)
        run_to_end(loop)
        assert loop.targets_acked == 2  # one cutting, one queued
        assert loop.targets_rejected <= 2  # a busy answer, then it waits for the queue to move
        assert loop.summary(1.0)["frames_waiting_for_controller"] >= len(frames) - 6
    finally:
        client.close()
        sim.close()


def test_the_pipelined_loop_makes_the_same_stems_and_targets_and_ends_with_the_recording(perception, sim_frames):
    def run(pipeline):
        rules = replace(SelectionRules.from_config(CFG.harvest), grade=Grade("custom", 0.0, 1.0, 0.0), confirm_frames=1)
        loop = HarvestLoop(ListSource(sim_frames), perception, params_from_config(CFG),
                           TargetSelector(rules, HandEye.from_config(CFG.hand_eye), workspace(CFG.bridge)),
                           None, pipeline=pipeline)
        try:
            results = run_to_end(loop)  # EndOfStream comes through the perception worker too
        finally:
            loop.close()
        return [(r.sequence, r.detections, r.stems_ok, [t.position_m for t, _ in r.outcomes]) for r in results]

    plain, piped = run(False), run(True)
    assert len(plain) == len(sim_frames) and piped == plain


def test_the_service_takes_its_start_up_objects_out_of_the_collector(perception, bus):
    """`build.freeze_start_up` (the service, before its loop) freezes what was built (modules,
    sessions, the bus): a full collection mid-frame then scans only what the loop allocated since.
    The loop built after it stays collectable, and what was garbage already is not frozen."""
    import gc
    import weakref

    from ys3am_edge.runtime import build

    gc.unfreeze()
    assert gc.get_freeze_count() == 0
    earlier = build.harvest_loop(CFG, None, perception, bus[1])
    earlier.close()
    gone = weakref.ref(earlier)
    del earlier  # garbage (in cycles) when the service freezes
    try:
        build.freeze_start_up()
        assert gone() is None
        assert gc.get_freeze_count() > 1000
        assert len(gc.get_objects()) < gc.get_freeze_count()
        loop = build.harvest_loop(CFG, None, perception, bus[1])
        first = weakref.ref(loop)
        loop.close()
        del loop
        gc.collect()
        assert first() is None  # the loop itself was not frozen
    finally:
        gc.unfreeze()
