"""The e-stop that always holds (issue 11 item 2): the latch file, the resume rule, an e-stop at
start-up, mid-transfer, across a host restart and a controller restart, and the host heartbeat
that reports the loop's real state (stuck -> degraded, shutdown -> stopping)."""

from __future__ import annotations

import io
import json
import threading
import time
import uuid
from pathlib import Path

import pytest

import firmware_bridge.simulator as simulator_module
from firmware_bridge.client import ClientSettings, ControllerClient
from firmware_bridge.protocol import CUT_TARGET, HOST_HEARTBEAT, HostHeartbeat, WireFrame, decode, encode_message
from firmware_bridge.simulator import ControllerSimulator, Faults, SimulatorSettings
from firmware_bridge.transport import LinkSettings, open_link
from tests.configs import POOL_FRAMES
from ys3am_edge.cli import main
from ys3am_edge.config import load_config
from ys3am_edge.errors import UserError
from ys3am_edge.runtime import estop as estop_mod
from ys3am_edge.runtime.estop import Estop, clear_latch, read_latch, write_latch
from ys3am_edge.runtime.main import STUCK_AFTER_S, host_state, run


def wait_for(cond, timeout=3.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


class Target:
    def __init__(self):
        self.position_m, self.approach = (0.0, 0.0, -0.5), (0.0, 0.0, -1.0)
        self.radius_m, self.length_m, self.confidence = 0.006, 0.2, 0.9
        self.capture_time, self.target_id = time.monotonic(), 0


@pytest.fixture
def bus():
    ls = LinkSettings(channel=f"estop-{uuid.uuid4().hex}")
    made = []

    def sim(**faults):
        s = ControllerSimulator(open_link(ls), SimulatorSettings(cycle_time_s=0.02, queue_size=16),
                                Faults(**faults)).start()
        made.append(s)
        return s

    yield ls, sim
    for s in made:
        s.close()


# --- the latch file ---------------------------------------------------------------------------------
def test_latch_file_round_trip_and_operator_resume(tmp_path):
    p = tmp_path / "state" / "estop.latched"
    assert read_latch(p) is None and clear_latch(p) is None
    write_latch(p, "2026 controller reports e-stop\n")
    assert read_latch(p) == "2026 controller reports e-stop"
    assert not list(p.parent.glob(".*tmp"))  # the temporary file was renamed over the latch
    assert clear_latch(p) == "2026 controller reports e-stop" and not p.exists()


def test_latch_writes_are_fsynced_file_and_folder(tmp_path, monkeypatch):
    synced = []
    real = estop_mod.os.fsync
    monkeypatch.setattr(estop_mod.os, "fsync", lambda fd: (synced.append(estop_mod.os.fstat(fd).st_mode), real(fd)))
    write_latch(tmp_path / "estop.latched", "x\n")
    import stat

    assert [stat.S_ISREG(m) for m in synced] == [True, False]  # the file, then its folder


def test_a_latch_path_that_is_a_directory_is_one_line(tmp_path, capsys):
    d = tmp_path / "out" / "estop.latched"
    d.mkdir(parents=True)
    with pytest.raises(UserError, match="not a regular file"):
        read_latch(d)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[run]\noutput_dir = "{tmp_path / "out"}"\n')
    assert main(["bridge", "resume", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "not a regular file" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(UserError, match="not a regular file"):  # and the service refuses to start on it
        run(load_config(cfg), 1.0, out=io.StringIO())
    assert d.is_dir()


def test_a_latch_that_cannot_be_written_holds_and_is_never_resumed(tmp_path):
    blocker = tmp_path / "out"
    blocker.write_text("a file where the output folder should be")
    e = Estop(blocker / "estop.latched")
    e.seen("controller reports e-stop")
    assert e.latched and e.write_errors == 1
    for _ in range(3):
        assert not e.poll()  # the file "does not exist", but that is no resume: it was never written
    assert e.latched
    blocker.unlink()
    assert not e.poll() and (blocker / "estop.latched").exists()  # written at last, still latched
    clear_latch(blocker / "estop.latched")
    assert e.poll() and not e.latched


# --- the client with the e-stop attached --------------------------------------------------------------
def test_an_estop_at_start_up_is_latched_before_the_link_up_wait_returns(bus, tmp_path):
    ls, make_sim = bus
    make_sim(estop=True)  # pressed before the host starts
    e = Estop(tmp_path / "estop.latched")
    client = ControllerClient(open_link(ls), ClientSettings())
    e.attach(client)
    client.start()
    try:
        assert client.wait_link_up(2.0)
        assert client.estop_latched and e.latched and read_latch(e.path).endswith("controller reports e-stop")
        assert client.send_target(Target()).reason == "estop"
    finally:
        client.close()


def test_a_latch_from_an_earlier_run_holds_a_healthy_controller_back(bus, tmp_path):
    ls, make_sim = bus
    sim = make_sim()
    write_latch(tmp_path / "estop.latched", "yesterday: controller reports e-stop\n")
    e = Estop(tmp_path / "estop.latched")
    client = ControllerClient(open_link(ls), ClientSettings())
    e.attach(client)
    client.start()
    try:
        assert client.wait_link_up(2.0) and client.status.state == "idle"
        assert client.send_target(Target()).status == "not_sent" and sim.counters["accepted"] == 0
        assert not e.poll()
        clear_latch(e.path)  # `ys3am-edge bridge resume`
        assert e.poll()
        client.resume()
        assert client.send_target(Target()).acked
    finally:
        client.close()


def test_estop_mid_transfer_abandons_the_target(bus, tmp_path):
    ls, make_sim = bus
    sim = make_sim()
    e = Estop(tmp_path / "estop.latched")
    client = ControllerClient(open_link(ls), ClientSettings(ack_timeout_s=0.2))
    e.attach(client)
    client.start()
    sent_parts = []

    def press_after_part_1(direction, frame):
        if direction == "tx" and frame.arbitration_id == CUT_TARGET:
            sent_parts.append(decode(frame).message.part)
            if len(sent_parts) == 2:  # two of five parts are out: the button is pressed now
                sim.set_fault("estop", True)
                assert wait_for(lambda: client.estop_latched)

    try:
        assert client.wait_link_up(2.0)
        client.link.add_tap(press_after_part_1)
        o = client.send_target(Target())
        assert o.reason == "estop" and not o.acked
        assert sent_parts == [0, 1]  # the commit never went out
        assert sim.counters["accepted"] == 0 and e.latched
        # latched in memory at once; the latch file is written (fsync'ed) by the thread that saw the e-stop
        assert wait_for(e.path.exists)
    finally:
        client.close()


def test_a_controller_restart_does_not_clear_the_hosts_latch(bus, tmp_path):
    ls, make_sim = bus
    first = make_sim(estop=True)
    e = Estop(tmp_path / "estop.latched")
    client = ControllerClient(open_link(ls), ClientSettings())
    e.attach(client)
    client.start()
    try:
        assert wait_for(lambda: client.estop_latched)
        first.close()
        assert wait_for(lambda: not client.link_up)
        second = make_sim()  # the controller comes back up idle, its e-stop forgotten
        assert wait_for(lambda: client.link_up and client.status.state == "idle")
        assert client.send_target(Target()).reason == "estop" and second.counters["accepted"] == 0
    finally:
        client.close()


def test_a_restarted_host_is_heard_from_its_first_frame():
    """After the host was lost, the controller forgets the host's alive counters: a restarted host
    that happens to start on the counter its predecessor ended on is not dropped as a duplicate."""
    ls = LinkSettings(channel=f"restart-{uuid.uuid4().hex}")
    with ControllerSimulator(open_link(ls), SimulatorSettings(host_timeout_s=0.2)) as sim, open_link(ls) as host:
        host.send(encode_message(HostHeartbeat("ok", 1), 5))
        assert wait_for(lambda: sim.host_state == "ok")
        assert wait_for(lambda: sim.counters["host_lost"] == 1)
        host.send(encode_message(HostHeartbeat("degraded", 0), 5))  # the new process, counter 5 again
        assert wait_for(lambda: sim.host_state == "degraded")
        assert sim.counters["rx_duplicates"] == 0


# --- the host heartbeat -------------------------------------------------------------------------------
def test_host_state_rule():
    assert host_state(False, 0.1, False) == "ok"
    assert host_state(False, STUCK_AFTER_S + 0.1, False) == "degraded"
    assert host_state(False, 0.1, True) == "degraded"
    assert host_state(True, STUCK_AFTER_S + 5, True) == "stopping"


def test_the_heartbeat_carries_the_health_the_host_reports(bus):
    ls, make_sim = bus
    sim = make_sim()
    state = {"now": "ok"}
    client = ControllerClient(open_link(ls), ClientSettings())
    client.health = lambda: state["now"]
    client.start()
    try:
        assert wait_for(lambda: sim.host_state == "ok")
        state["now"] = "degraded"
        assert wait_for(lambda: sim.host_state == "degraded")
        state["now"] = "ok"
        assert wait_for(lambda: sim.host_state == "ok")
        client.health = lambda: 1 / 0  # a broken health check reads as trouble, never as ok
        assert wait_for(lambda: sim.host_state == "degraded") and client.counters["health_errors"] >= 1
        client.stopping()
        assert wait_for(lambda: sim.host_state == "stopping")
    finally:
        client.close()


# --- the whole service, in this process -------------------------------------------------------------
def _cfg(tmp_path: Path):
    f = tmp_path / "c.toml"
    f.write_text(f"""
[camera]
sim_pool_frames = {POOL_FRAMES}
[run]
output_dir = "{tmp_path / 'out'}"
[bridge]
can_channel = "estop-run-{uuid.uuid4().hex}"
[bridge.simulator]
cycle_time_s = 0.05
""")
    return f


def _run(cfg_file: Path, duration: float, capsys) -> tuple[dict, str]:
    summary = cfg_file.parent / f"s-{uuid.uuid4().hex}.json"
    assert run(load_config(cfg_file), duration, summary, out=io.StringIO()) == 0
    return json.loads(summary.read_text()), capsys.readouterr().err


def _heartbeats(fieldlog: str) -> list[str]:
    from ys3am_edge.fieldlog import read_records

    return [decode(WireFrame(HOST_HEARTBEAT, bytes.fromhex(r["data"]))).message.host_state
            for r in read_records(fieldlog, "bus") if r["dir"] == "tx" and r["id"] == HOST_HEARTBEAT]


def test_service_estop_at_start_up_then_host_restart_then_operator_resume(tmp_path, monkeypatch, capsys):
    cfg = _cfg(tmp_path)
    latch = tmp_path / "out" / "estop.latched"

    class Pressed(ControllerSimulator):  # the controller is e-stopped before the service starts
        def __init__(self, link, settings=None, faults=None):
            super().__init__(link, settings, Faults(estop=True))

    monkeypatch.setattr(simulator_module, "ControllerSimulator", Pressed)
    s, _ = _run(cfg, 2.0, capsys)
    assert latch.exists() and "controller reports e-stop" in latch.read_text()
    assert s["targets_sent"] == 0 and s["targets_held_back"] > 0 and s["estop_latched"]

    monkeypatch.undo()  # restart: the controller is healthy now, the host still holds
    s, err = _run(cfg, 2.0, capsys)
    assert "e-stop latched before this start" in err
    assert s["targets_sent"] == 0 and s["targets_held_back"] > 0 and latch.exists()

    assert main(["bridge", "resume", "--config", str(cfg)]) == 0  # the operator
    assert "e-stop latch cleared" in capsys.readouterr().out and not latch.exists()
    s, _ = _run(cfg, 2.0, capsys)
    assert s["targets_acked"] > 0 and not s["estop_latched"]
    beats = _heartbeats(s["fieldlog"])
    assert beats[-1] == "stopping" and beats.count("stopping") <= 3 and "ok" in beats


def test_service_heartbeat_says_degraded_while_the_loop_is_stuck(tmp_path, monkeypatch, capsys):
    import os
    import signal

    from ys3am_edge.runtime.loop import HarvestLoop

    cfg = _cfg(tmp_path)
    degraded_seen, recovered = threading.Event(), threading.Event()
    stuck_once = threading.Event()

    class Watching(ControllerSimulator):
        def _process(self, frame, now):
            super()._process(frame, now)
            if self.host_state == "degraded":
                degraded_seen.set()
            elif self.host_state == "ok" and degraded_seen.is_set():
                recovered.set()

    real_process = HarvestLoop.process

    def stuck_process(self, frame):
        if not stuck_once.is_set():
            stuck_once.set()
            degraded_seen.wait(STUCK_AFTER_S + 10.0)  # stuck until the controller has heard about it
        return real_process(self, frame)

    def stop_when_recovered():  # the operator's Ctrl-C, once the controller heard "ok" again
        recovered.wait(60.0)
        os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(simulator_module, "ControllerSimulator", Watching)
    monkeypatch.setattr(HarvestLoop, "process", stuck_process)
    stopper = threading.Thread(target=stop_when_recovered, daemon=True)
    stopper.start()
    s, _ = _run(cfg, 0.0, capsys)  # 0: until stopped
    stopper.join()
    assert stuck_once.is_set() and degraded_seen.is_set() and recovered.is_set()
    assert s["stopped_by"] == "SIGINT"
    beats = _heartbeats(s["fieldlog"])
    first_bad = beats.index("degraded")
    assert "ok" in beats[:first_bad] and "ok" in beats[first_bad:]  # ok, stuck, ok again once it moved
    assert beats[-1] == "stopping"
