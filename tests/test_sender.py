"""The target sender: the loop's hand-over never waits for the bus, and every safety rule is
checked when the target goes out, not when it was handed over (real client, controller simulator,
virtual CAN bus)."""

from __future__ import annotations

import threading
import time
import uuid

from firmware_bridge.client import ClientSettings, ControllerClient
from firmware_bridge.protocol import CUT_TARGET
from firmware_bridge.simulator import ControllerSimulator, SimulatorSettings
from firmware_bridge.transport import LinkSettings, open_link
from ys3am_edge.runtime.sender import TargetSender
from ys3am_edge.types import CutTarget


def _target(k: int = 1, age_s: float = 0.0, x: float = 0.0) -> CutTarget:
    return CutTarget(k, (x, 0.0, -0.5), (0.0, 0.0, -1.0), 0.006, 0.2, 0.9, time.monotonic() - age_s, 7)


class Gated:
    """A real client whose sends wait for `gate`: the test decides when the sender's thread sends."""

    def __init__(self, client):
        self.client = client
        self.gate = threading.Event()
        self.entered = threading.Event()

    def send_target(self, target):
        self.entered.set()
        assert self.gate.wait(10.0)
        return self.client.send_target(target)


def _rig(queue_size: int = 16, cycle_time_s: float = 0.02, **client_kw):
    ls = LinkSettings(interface="virtual", channel=f"sender-{uuid.uuid4().hex}")
    sim = ControllerSimulator(open_link(ls), SimulatorSettings(cycle_time_s=cycle_time_s,
                                                               queue_size=queue_size)).start()
    client = ControllerClient(open_link(ls), ClientSettings(**client_kw)).start()
    assert client.wait_link_up(2.0)
    on_bus = []
    client.link.add_tap(lambda d, f: on_bus.append(f) if d == "tx" and f.arbitration_id == CUT_TARGET else None)
    return sim, client, on_bus


def test_the_hand_over_returns_while_a_send_waits_and_refuses_when_full():
    sim, client, _ = _rig()
    gated = Gated(client)
    sender = TargetSender(gated, max_waiting=2)
    try:
        assert sender.submit(_target(1))
        assert gated.entered.wait(5.0)  # the sender's thread is inside a send that cannot finish
        assert sender.submit(_target(2)) and sender.submit(_target(3))  # returned at once: queued
        assert not sender.submit(_target(4)) and sender.refused == 1  # full: refused, not queued
        assert sender.take_outcomes() == [] and sender.waiting == 3
        gated.gate.set()
        assert sender.drain(5.0)
        got = sender.take_outcomes()
        assert [s.target.target_id for s in got] == [1, 2, 3] and all(s.outcome.acked for s in got)
        assert all(s.send_started >= s.handed_at for s in got)
    finally:
        sender.close()
        client.close()
        sim.close()


def test_an_estop_latched_after_the_hand_over_stops_the_target_at_the_moment_of_sending():
    sim, client, on_bus = _rig()
    gated = Gated(client)
    sender = TargetSender(gated)
    try:
        assert sender.submit(_target(1))
        assert gated.entered.wait(5.0)
        client.latch_estop("test: operator pressed the e-stop")
        gated.gate.set()
        assert sender.drain(5.0)
        (s,) = sender.take_outcomes()
        assert (s.outcome.status, s.outcome.reason) == ("not_sent", "estop") and on_bus == []
    finally:
        sender.close()
        client.close()
        sim.close()


def test_a_target_that_waited_too_long_goes_out_stale_that_is_not_at_all():
    sim, client, on_bus = _rig(max_target_age_s=0.25)
    gated = Gated(client)
    sender = TargetSender(gated)
    try:
        assert sender.submit(_target(1, age_s=0.2))  # fresh when handed over
        assert gated.entered.wait(5.0)
        time.sleep(0.1)  # it waits past its age limit (the condition under test, not a timing goal)
        gated.gate.set()
        assert sender.drain(5.0)
        (s,) = sender.take_outcomes()
        assert (s.outcome.status, s.outcome.reason) == ("not_sent", "stale") and on_bus == []
    finally:
        sender.close()
        client.close()
        sim.close()


def test_a_link_down_at_sending_and_a_target_out_of_reach_are_held_back():
    sim, client, on_bus = _rig()
    sender = TargetSender(client)
    try:
        assert sender.submit(_target(1, x=5.0))  # outside the workspace
        assert sender.drain(5.0)
        sim.set_fault("silent", True)
        deadline = time.monotonic() + 5.0
        while client.link_up and time.monotonic() < deadline:
            time.sleep(0.02)
        assert sender.submit(_target(2)) and sender.drain(5.0)
        got = [(s.outcome.status, s.outcome.reason) for s in sender.take_outcomes()]
        assert got == [("not_sent", "out_of_reach"), ("not_sent", "link_down")] and on_bus == []
    finally:
        sender.close()
        client.close()
        sim.close()


def test_after_a_busy_answer_the_waiting_targets_are_not_offered():
    # one cutting, one queued: the third is refused busy; the two behind it are not sent at all
    sim, client, on_bus = _rig(queue_size=1, cycle_time_s=30.0)
    gated = Gated(client)
    sender = TargetSender(gated, max_waiting=8)
    try:
        for k in range(1, 6):
            assert sender.submit(_target(k, x=0.01 * k))
        gated.gate.set()
        assert sender.drain(5.0)
        got = [(s.target.target_id, s.outcome.status, s.outcome.reason) for s in sender.take_outcomes()]
        assert [g[1] for g in got[:2]] == ["acked", "acked"]
        assert got[2][1:] == ("rejected", "busy")
        assert got[3:] == [(4, "not_sent", "controller_busy"), (5, "not_sent", "controller_busy")]
        assert sim.counters["accepted"] == 2
    finally:
        sender.close()
        client.close()
        sim.close()
