"""A target the controller accepted after the client gave up on it (a 0.2 s bus delay, issue 11 "Why"
point 9) is logged as accepted, not left as `gave_up`."""

from __future__ import annotations

import threading
import time
import uuid

from firmware_bridge.client import ClientSettings, ControllerClient
from firmware_bridge.simulator import ControllerSimulator, SimulatorSettings
from firmware_bridge.transport import LinkSettings, open_link
from ys3am_edge.types import CutTarget


def _rig(delay_s: float):
    ls = LinkSettings(interface="virtual", channel=f"late-{uuid.uuid4().hex}")
    sim = ControllerSimulator(open_link(ls), SimulatorSettings(cycle_time_s=0.02, queue_size=16)).start()
    # one try, 50 ms for its answer; the target stays valid for 1 s so the delayed controller takes it
    client = ControllerClient(open_link(ls), ClientSettings(ack_timeout_s=0.05, retries=0,
                                                            max_target_age_s=1.0)).start()
    assert client.wait_link_up(2.0)
    sim.set_fault("delay_s", delay_s)
    late = threading.Event()
    client.add_event_hook(lambda kind, detail: late.set() if kind == "late_reply" else None)
    return sim, client, late


def _target(k: int = 1) -> CutTarget:
    return CutTarget(k, (0.0, 0.0, -0.5), (0.0, 0.0, -1.0), 0.006, 0.2, 0.9, time.monotonic(), 7)


def test_the_client_keeps_the_controllers_late_acceptance():
    sim, client, late = _rig(0.2)
    try:
        o = client.send_target(_target())
        assert (o.status, o.reason, o.attempts) == ("gave_up", "no_answer", 1)
        assert late.wait(5.0)
        got = client.take_late_replies()
        assert [(g.wire_id, g.accepted, g.reason) for g in got] == [(o.wire_id, True, "none")]
        assert got[0].after_s > 0 and client.counters["late_replies_accepted"] == 1
        assert client.counters["rx_unexpected_replies"] == 0 and client.take_late_replies() == []
        assert sim.accepted[-1].target_id == o.wire_id  # the controller did queue it
    finally:
        client.close()
        sim.close()


def test_the_field_log_says_accepted_after_a_late_reply(tmp_path):
    from ys3am_edge.fieldlog import FieldLog, read_records
    from ys3am_edge.runtime.loop import HarvestLoop

    class Selector:
        def accepted(self, target):
            pass

        def released(self, target):
            raise AssertionError("a target sent and unanswered is not released")

    sim, client, late = _rig(0.2)
    flog = FieldLog(tmp_path / "log")
    try:
        loop = HarvestLoop(None, None, None, Selector(), client, flog, source=("sim", "synthetic"))
        assert loop.sender.submit(_target(42))  # the loop hands over; the sender's thread waits
        assert loop.sender.drain(5.0)
        (sent,) = loop.collect_outcomes()
        o = sent.outcome
        assert o.status == "gave_up" and loop.targets_acked == 0
        assert late.wait(5.0)
        s = loop.summary(1.0)  # takes the late replies, as every loop step does
        assert s["targets_acked"] == 1 and s["targets_late_acked"] == 1
    finally:
        loop.close()
        client.close()
        sim.close()
        flog.close()
    targets = [r for r in read_records(flog.dir, "target") if r["target_id"] == 42]
    assert [t["status"] for t in targets] == ["gave_up", "acked"]  # the last record is what happened
    assert targets[-1]["late"] is True and targets[-1]["wire_id"] == o.wire_id and targets[-1]["source_kind"] == \
        "synthetic"


def test_a_reply_within_the_timeout_is_no_late_reply():
    sim, client, late = _rig(0.0)
    try:
        o = client.send_target(_target())
        assert o.status == "acked" and client.take_late_replies() == []
        assert client.counters["late_replies_accepted"] == 0
    finally:
        client.close()
        sim.close()
