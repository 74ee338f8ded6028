"""Hardware-in-loop: the runtime client against the controller simulator on real python-can buses
(virtual in one process; udp_multicast across two processes in a private network namespace) and
on a real pty pair for serial. Every simulator fault, the e-stop latch, link loss and recovery."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_bridge.client import ClientSettings, ControllerClient, Workspace
from firmware_bridge.protocol import CTRL_STATUS, CUT_TARGET, STOP_RESUME, ProtocolError, TargetAssembler, decode
from firmware_bridge.ptycable import PtyCable
from firmware_bridge.simulator import ControllerSimulator, SimulatorSettings
from firmware_bridge.transport import LinkSettings, open_link


@dataclass
class Target:
    position_m: tuple = (0.0, 0.0, -0.5)
    approach: tuple = (0.0, 0.0, -1.0)
    radius_m: float = 0.006
    length_m: float = 0.2
    confidence: float = 0.9
    capture_time: float = 0.0
    target_id: int = 0


def fresh(**kw) -> Target:
    return Target(capture_time=time.monotonic(), **kw)


def wait_for(cond, timeout=2.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


SIM = SimulatorSettings(cycle_time_s=0.02, queue_size=16)


@pytest.fixture(params=["can", "serial"])
def rig(request):
    """(simulator, client) connected over a virtual CAN bus or a pty cable."""
    cable = None
    if request.param == "can":
        ls = LinkSettings(interface="virtual", channel=f"hil-{uuid.uuid4().hex}")
        host, ctrl = ls, ls
    else:
        cable = PtyCable()
        host = LinkSettings(transport="serial", serial_url=cable.ends[0])
        ctrl = LinkSettings(transport="serial", serial_url=cable.ends[1])
    sim = ControllerSimulator(open_link(ctrl), SIM).start()
    client = ControllerClient(open_link(host), ClientSettings(ack_timeout_s=0.08)).start()
    assert client.wait_link_up(2.0)
    yield sim, client
    client.close()
    sim.close()
    if cable is not None:
        cable.close()


def test_target_is_acknowledged_and_queued(rig):
    sim, client = rig
    o = client.send_target(fresh(position_m=(0.05, -0.02, -0.45)))
    # answered within the first try (how fast is `bench bridge`'s figure, not this test's)
    assert o.status == "acked" and o.attempts == 1 and client.counters["ack_timeouts"] == 0
    assert o.round_trip_s is not None and o.round_trip_s > 0
    got = sim.accepted[-1]
    assert got.target_id == o.wire_id
    assert all(abs(a - b) < 1e-4 for a, b in zip(got.position_m, (0.05, -0.02, -0.45)))
    assert 0 < got.valid_for_s <= 0.25


def test_dropped_replies_are_retried_and_the_arm_never_cuts_twice(rig):
    sim, client = rig
    # three 80 ms waits fit a 0.25 s target age with 10 ms to spare; on a loaded machine the third try
    # found the target stale. The age limit is not what this test is about: give it room.
    client.settings = ClientSettings(ack_timeout_s=0.08, max_target_age_s=1.0)
    sim.set_fault("drop", 1.0)
    o = client.send_target(fresh())
    assert o.status == "gave_up" and o.reason == "no_answer" and o.attempts == 3
    sim.set_fault("drop", 0.0)
    assert wait_for(lambda: client.link_up)
    assert sim.counters["accepted"] == 1 and sim.counters["repeated_targets"] == 2  # retries did not re-queue


def test_partly_dropped_replies_recover_with_retries(rig):
    sim, client = rig
    sim.set_fault("drop", 0.5)
    outcomes = [client.send_target(fresh()) for _ in range(12)]
    sim.set_fault("drop", 0.0)
    assert sum(o.attempts > 1 for o in outcomes) >= 1
    assert sum(o.acked for o in outcomes) >= 8
    assert sim.counters["accepted"] == len(outcomes)  # every target queued once, however often it was sent
    assert len({t.target_id for t in sim.accepted}) == len(outcomes)


@pytest.mark.parametrize("byte", [0, 1, 4, 7, -1])
def test_corrupt_crc_is_counted_and_retried(rig, byte):
    sim, client = rig
    sim.set_fault("corrupt_byte", byte)  # any position: the CRC-8 catches a change anywhere in the frame
    sim.set_fault("corrupt_crc", 1.0)
    o = client.send_target(fresh())
    assert o.status in ("gave_up", "not_sent") and client.counters["rx_crc"] >= 1
    sim.set_fault("corrupt_crc", 0.0)
    assert wait_for(lambda: client.link_up)
    assert client.send_target(fresh()).acked


def test_duplicated_replies_are_ignored(rig):
    sim, client = rig
    sim.set_fault("duplicate", 1.0)
    outcomes = [client.send_target(fresh()) for _ in range(4)]
    assert all(o.acked and o.attempts == 1 for o in outcomes)
    assert wait_for(lambda: client.counters["rx_duplicates"] + client.counters["rx_unexpected_replies"] >= 3)


def test_reordered_frames_are_survived(rig):
    sim, client = rig
    sim.set_fault("reorder", True)
    outcomes = [client.send_target(fresh()) for _ in range(6)]
    assert all(o.status == "acked" for o in outcomes)  # swapped status/reply frames do not confuse it


def test_late_reply_for_an_old_target_is_ignored(rig):
    sim, client = rig
    sim.set_fault("delay_s", 0.12)  # slower than one try's timeout: the reply to try 1 arrives during try 2
    o = client.send_target(fresh())
    sim.set_fault("delay_s", 0.0)
    assert o.attempts >= 2
    assert o.status in ("acked", "gave_up", "rejected")
    assert wait_for(lambda: client.counters["rx_unexpected_replies"] >= 1)  # the late answers were not taken


def test_controller_rejects_what_it_got_too_late(rig):
    sim, client = rig
    sim.set_fault("delay_s", 0.2)
    client.settings = ClientSettings(ack_timeout_s=0.4, retries=0, max_target_age_s=0.25)
    o = client.send_target(Target(capture_time=time.monotonic() - 0.1))  # 0.15 s left, arrives after 0.2 s
    assert (o.status, o.reason) == ("rejected", "stale")


@pytest.mark.parametrize("reason", ["busy", "unreachable", "malformed"])
def test_rejections_carry_the_reason(rig, reason):
    sim, client = rig
    sim.set_fault("reject", reason)
    o = client.send_target(fresh())
    if reason == "malformed":  # the host retries a garbled transfer, then gives up
        assert (o.status, o.attempts) == ("gave_up", 3)
    else:
        assert (o.status, o.reason, o.attempts) == ("rejected", reason, 1)


def test_controller_workspace_is_checked_too(rig):
    sim, client = rig
    sim.settings = SimulatorSettings(workspace=Workspace(-0.1, 0.1, -0.1, 0.1, -0.6, -0.3), cycle_time_s=0.02)
    assert client.send_target(fresh(position_m=(0.2, 0.0, -0.5))).reason == "unreachable"


def test_estop_latches_until_resume(rig):
    sim, client = rig
    sim.set_fault("estop", True)
    assert wait_for(lambda: client.estop_latched)
    assert client.send_target(fresh()).reason == "estop"
    after = []
    client.link.add_tap(lambda d, f: after.append(decode(f).message.state)
                        if d == "rx" and f.arbitration_id == CTRL_STATUS else None)
    sim.set_fault("estop", False)  # button released: the controller stays e-stopped until resumed
    assert wait_for(lambda: len(after) >= 4)  # status reports after the release ...
    assert set(after) == {"estop"} and client.estop_latched  # ... all still e-stopped
    assert client.send_target(fresh()).status == "not_sent"
    client.resume()
    assert wait_for(lambda: client.status.state == "idle")
    assert not client.estop_latched
    assert client.send_target(fresh()).acked


def test_silent_controller_takes_the_link_down_and_back(rig):
    sim, client = rig
    sim.set_fault("silent", True)
    assert wait_for(lambda: not client.link_up, 1.5)
    o = client.send_target(fresh())
    assert (o.status, o.reason, o.attempts) == ("not_sent", "link_down", 0)
    sim.set_fault("silent", False)
    assert wait_for(lambda: client.link_up, 1.5)
    assert client.send_target(fresh()).acked
    kinds = [e[1] for e in client.events]
    assert kinds.count("link_down") == 1 and kinds.count("link_up") == 2


def test_bus_off_is_reported_and_recovered(rig):
    sim, client = rig
    sim.set_fault("bus_off", True)
    assert wait_for(lambda: client.counters["bus_off"] == 1)
    assert not client.link_up
    assert any(e[1] == "bus_off" for e in client.events)
    assert client.send_target(fresh()).reason == "link_down"
    sim.set_fault("bus_off", False)
    assert wait_for(lambda: client.link_up, 1.5)
    assert client.send_target(fresh()).acked


def test_stop_aborts_and_clears_the_queue(rig):
    sim, client = rig
    sim.settings = SimulatorSettings(cycle_time_s=5.0, queue_size=8)
    for _ in range(3):
        assert client.send_target(fresh()).acked
    assert wait_for(lambda: client.status.queue_depth == 2 and client.status.state == "moving")
    client.stop()
    assert wait_for(lambda: client.status.state == "idle" and client.status.queue_depth == 0)
    assert sim.counters["stops"] == 1


def test_finished_cuts_are_reported_in_queue_order_and_an_estop_reports_the_rest_aborted(rig):
    """The status's cuts_done counter steps once per finished cut, oldest accepted first; an e-stop
    clears the controller's queue, so what it held is reported aborted, never done."""
    sim, client = rig
    ids = [client.send_target(fresh()).wire_id for _ in range(3)]
    assert client.wait_cuts_reported(2.0)
    assert client.take_cuts_done() == ids and client.take_cuts_aborted() == []
    sim.settings = SimulatorSettings(cycle_time_s=5.0, queue_size=8)
    held = [client.send_target(fresh()).wire_id for _ in range(2)]
    assert not client.wait_cuts_reported(0.1)
    sim.set_fault("estop", True)
    assert wait_for(lambda: client.estop_latched)
    assert client.wait_cuts_reported(1.0)
    assert client.take_cuts_aborted() == held and client.take_cuts_done() == []


def test_the_cut_counter_wraps_and_a_count_beyond_what_was_queued_is_ignored():
    """cuts_done is 16 bits: a step across 0xFFFF -> 0 is still one cut each. A controller that counts
    more cuts than it had accepted targets (a restarted controller, a foreign one) names no target: the
    extra steps are dropped, never put on a later target. A fault clears the queue: aborted."""
    from firmware_bridge.protocol import ControllerStatus

    client = ControllerClient(open_link(LinkSettings(interface="virtual", channel=f"cuts-{uuid.uuid4().hex}")))
    try:
        for wire_id in (11, 12, 12, 13):  # 12 twice: a retry's acceptance under the same id, queued once
            client._queued_for_cut(wire_id)
        for done in (0xFFFE, 0xFFFF, 0x0001):  # the first status sets the count; +1, then +2 across the wrap
            client._count_cuts(ControllerStatus("idle", 0, 0, 0, done))
        assert client.take_cuts_done() == [11, 12, 13] and client.wait_cuts_reported(0.0)
        client._count_cuts(ControllerStatus("idle", 0, 0, 0, 0x0009))  # 8 more with nothing queued
        client._queued_for_cut(14)
        assert client.take_cuts_done() == [] and not client.wait_cuts_reported(0.0)
        client._count_cuts(ControllerStatus("fault", 0, 1, 0, 0x0009))
        assert client.take_cuts_aborted() == [14] and client.take_cuts_done() == []
    finally:
        client.link.close()


def test_controller_aborts_when_the_host_goes_quiet(rig):
    sim, client = rig
    sim.settings = SimulatorSettings(cycle_time_s=5.0, queue_size=8, host_timeout_s=0.3)
    assert client.send_target(fresh()).acked
    client._running = False  # the host process hangs: no more heartbeats
    client._thread.join()
    assert wait_for(lambda: sim.counters["host_lost"] == 1, 1.5)
    assert sim.state == "idle"


def test_queue_full_answers_busy(rig):
    sim, client = rig
    sim.settings = SimulatorSettings(cycle_time_s=5.0, queue_size=2)
    results = [client.send_target(fresh()).status for _ in range(4)]
    assert results == ["acked", "acked", "acked", "rejected"]  # one cutting, two queued, one refused


# --- dry run ---------------------------------------------------------------------------------------
def test_a_dry_run_target_is_answered_and_never_cut(rig):
    sim, client = rig
    client.settings = ClientSettings(ack_timeout_s=0.08, dry_run=True)
    outcomes = [client.send_target(fresh()) for _ in range(3)]
    assert [(o.status, o.reason, o.attempts) for o in outcomes] == [("dry_run", "none", 1)] * 3
    assert [t.target_id for t in sim.dry_run] == [o.wire_id for o in outcomes] and all(t.dry_run for t in sim.dry_run)
    assert sim.accepted == [] and sim.counters["accepted"] == 0
    states = []
    client.link.add_tap(lambda d, f: states.append(decode(f).message)
                        if d == "rx" and f.arbitration_id == CTRL_STATUS else None)
    assert wait_for(lambda: len(states) >= 3)  # a cycle is 0.02 s: three reports, and still nothing moved
    assert all(st.state == "idle" and st.queue_depth == 0 and st.cuts_done == 0 for st in states)
    # what the controller would have refused, it still refuses: the bench test shows its verdicts
    sim.settings = SimulatorSettings(workspace=Workspace(-0.1, 0.1, -0.1, 0.1, -0.6, -0.3), cycle_time_s=0.02)
    o = client.send_target(fresh(position_m=(0.2, 0.0, -0.5)))
    assert (o.status, o.reason, sim.counters["dry_run_targets"]) == ("rejected", "unreachable", 3)


class _FlagBlindSimulator(ControllerSimulator):
    """A controller that ignores the dry-run flag: what the host must catch."""

    def _judge(self, t, received, now):
        from dataclasses import replace

        return super()._judge(replace(t, dry_run=False), received, now)


def test_a_controller_that_queues_a_dry_run_target_is_stopped_and_refused():
    ls = LinkSettings(interface="virtual", channel=f"blind-{uuid.uuid4().hex}")
    with _FlagBlindSimulator(open_link(ls), SimulatorSettings(cycle_time_s=5.0)) as sim, \
            ControllerClient(open_link(ls), ClientSettings(ack_timeout_s=0.2, dry_run=True)) as client:
        assert client.wait_link_up(2.0)
        sent = []
        client.link.add_tap(lambda d, f: sent.append(f.arbitration_id) if d == "tx" else None)
        o = client.send_target(fresh())
        assert (o.status, o.reason) == ("acked", "dry_run_ignored")
        assert client.refused is not None and "does not honour the dry-run flag" in client.refused
        assert wait_for(lambda: sim.counters["stops"] == 1)  # STOP went out: its queue is cleared
        assert wait_for(lambda: client.status.queue_depth == 0 and client.status.current_target == 0)
        n = len(sent)
        assert STOP_RESUME in sent[:n]
        assert (client.send_target(fresh()).status, client.send_target(fresh()).reason) == ("not_sent", "interlock")
        client.resume()  # an operator's resume clears an e-stop, never a safety refusal
        assert client.send_target(fresh()).reason == "interlock"
        assert CUT_TARGET not in sent[n:]
        assert client.counters["interlock_refusals"] == 1


# --- the safety property ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def can_rig():
    ls = LinkSettings(interface="virtual", channel=f"prop-{uuid.uuid4().hex}")
    sim = ControllerSimulator(open_link(ls), SimulatorSettings(cycle_time_s=0.001, queue_size=255)).start()
    client = ControllerClient(open_link(ls), ClientSettings(ack_timeout_s=0.05, retries=1)).start()
    assert client.wait_link_up(2.0)
    on_bus = []
    client.link.add_tap(lambda d, f: on_bus.append(f) if d == "tx" and f.arbitration_id == CUT_TARGET else None)
    yield sim, client, on_bus
    client.close()
    sim.close()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.tuples(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.floats(-1.0, 0.0)), st.floats(0.0, 0.5),
       st.booleans())
def test_no_stale_or_unreachable_target_ever_reaches_the_bus(can_rig, pos, age, drop):
    sim, client, on_bus = can_rig
    sim.set_fault("drop", 1.0 if drop else 0.0)  # silence forces retries, each one re-checked
    ws, max_age = client.settings.workspace, client.settings.max_target_age_s
    on_bus.clear()
    capture = time.monotonic() - age
    o = client.send_target(Target(position_m=pos, capture_time=capture))
    sim.set_fault("drop", 0.0)
    asm = TargetAssembler()
    sent = []
    for f in on_bus:
        assert f.timestamp - capture <= max_age + 0.005, "a stale target frame went out"
        try:
            t = asm.feed(decode(f))
        except ProtocolError:
            continue
        if t is not None:
            sent.append(t)
    for t in sent:
        assert ws.contains(tuple(round(c, 4) for c in t.position_m)) or ws.contains(pos)
        assert t.valid_for_s > 0
    if not ws.contains(pos) or age > max_age:
        assert o.status == "not_sent" and on_bus == []
    assert len(sent) == o.attempts


# --- across processes ------------------------------------------------------------------------
CAN_NETNS = os.geteuid() == 0 and shutil.which("unshare") and shutil.which("ip")


@pytest.mark.skipif(not CAN_NETNS, reason="needs root, unshare and ip (iproute2) for a private network namespace")
def test_two_processes_over_udp_multicast_in_a_private_netns(tmp_path):
    """The simulator and `bridge send` as two OS processes on python-can's udp_multicast bus, inside
    `unshare -n` so the multicast never leaves a loopback-only namespace."""
    exe = [sys.executable, "-m", "ys3am_edge.cli", "bridge"]
    link = "--interface udp_multicast --channel 239.74.163.2"
    script = f"""
set -e
ip link set lo up multicast on
ip route add 224.0.0.0/4 dev lo
{' '.join(exe)} sim-controller {link} --cycle-time 0.05 --duration 20 > {tmp_path}/sim.log 2>&1 &
sim=$!
{' '.join(exe)} monitor {link} --count 1 --duration 15 > {tmp_path}/first.log 2>&1   # returns once it talks
{' '.join(exe)} send {link} --x 0.05 --y 0.0 --z -0.5 > {tmp_path}/send.log 2>&1
rc=$?
{' '.join(exe)} send {link} --x 2.0 --y 0.0 --z -0.5 > {tmp_path}/far.log 2>&1 || echo far=$? >> {tmp_path}/far.log
kill -TERM $sim
wait $sim
exit $rc
"""
    r = subprocess.run(["unshare", "-n", "sh", "-c", script], capture_output=True, text=True, timeout=60)
    send_log = (tmp_path / "send.log").read_text()
    assert r.returncode == 0, (r.stderr, send_log, (tmp_path / "sim.log").read_text())
    assert ": acked" in send_log
    far = (tmp_path / "far.log").read_text()
    assert "not_sent (out_of_reach)" in far and "far=1" in far
    assert "accepted 1" in (tmp_path / "sim.log").read_text()


def test_corrupt_byte_is_a_byte_position_or_random():
    from firmware_bridge.simulator import parse_fault

    assert parse_fault("corrupt_byte=5") == ("corrupt_byte", 5) and parse_fault("corrupt_byte=-1")[1] == -1
    for bad in ("corrupt_byte=8", "corrupt_byte=-2", "corrupt_byte=x"):
        with pytest.raises(ValueError, match="corrupt_byte"):
            parse_fault(bad)
    sim = ControllerSimulator(open_link(LinkSettings(channel=f"cb-{uuid.uuid4().hex}")))
    try:
        with pytest.raises(ValueError, match="byte position"):
            sim.set_fault("corrupt_byte", 8)
    finally:
        sim.close()
