"""Host-side fault injection (issue 11 item 7): the host's own CUT_TARGET frames dropped, corrupted
at any byte, duplicated or reordered on their way to the controller simulator, end to end over a
python-can virtual bus. The controller must never apply a broken transfer, and the host must see
what the protocol says: a duplicate is ignored (accepted once), anything out of sequence is
answered `malformed` once and retried, a lost commit is never answered and retried after
`ack_timeout_s`."""

from __future__ import annotations

import time
import uuid

import pytest

from firmware_bridge.client import ClientSettings, ControllerClient
from firmware_bridge.faults import FaultyLink, FrameFault, corrupt
from firmware_bridge.protocol import CUT_TARGET, WireFrame
from firmware_bridge.simulator import ControllerSimulator, SimulatorSettings
from firmware_bridge.tools import TestTarget as HandTarget  # (not collected as a test class)
from firmware_bridge.transport import LinkSettings, open_link

ACK_TIMEOUT_S = 0.2


def _run(faults: list[FrameFault]):
    """One target through a FaultyLink host -> simulator; (outcome, simulator counters, client counters,
    CUT_TARGET frames as they went on the bus, the simulator's accepted targets)."""
    ls = LinkSettings(interface="virtual", channel=f"hostfault-{uuid.uuid4().hex}")
    link = FaultyLink(open_link(ls), faults)
    on_bus = []
    link.inner.add_tap(lambda d, f: on_bus.append(f) if d == "tx" and f.arbitration_id == CUT_TARGET else None)
    with ControllerSimulator(open_link(ls), SimulatorSettings(cycle_time_s=5.0)) as sim, \
            ControllerClient(link, ClientSettings(ack_timeout_s=ACK_TIMEOUT_S, max_target_age_s=2.0)) as client:
        assert client.wait_link_up(2.0)
        o = client.send_target(HandTarget((0.0, 0.0, -0.5), capture_time=time.monotonic()))
        return o, dict(sim.counters), dict(client.counters), on_bus, list(sim.accepted), link


@pytest.mark.parametrize("part", [0, 1, 2, 3])
def test_a_dropped_data_part_is_answered_malformed_once_and_retried(part):
    o, sim, client, on_bus, accepted, link = _run([FrameFault("drop", part=part)])
    assert link.counters["fault_drop"] == 1 and len(on_bus) == 4 + 5  # 4 of try 1 reached the bus, then 5
    assert (o.status, o.attempts) == ("acked", 2)
    assert sim["rx_malformed_targets"] == 1 and sim["accepted"] == 1 and [t.target_id for t in accepted] == [o.wire_id]
    assert client.get("ack_timeouts", 0) == 0  # the controller said so at once: no waiting for silence


def test_a_dropped_commit_is_never_answered_and_retried_after_the_timeout():
    o, sim, client, on_bus, accepted, _ = _run([FrameFault("drop", part=4)])
    assert (o.status, o.attempts) == ("acked", 2)
    assert client["ack_timeouts"] == 1 and sim.get("rx_malformed_targets", 0) == 0  # nothing to answer
    assert sim["accepted"] == 1 and len(accepted) == 1


@pytest.mark.parametrize("byte", range(8))
@pytest.mark.parametrize("part", [0, 2, 4])
def test_a_corrupted_byte_anywhere_is_dropped_by_the_crc(part, byte):
    o, sim, client, on_bus, accepted, link = _run([FrameFault("corrupt", part=part, byte=byte, mask=0x10)])
    assert link.counters["fault_corrupt"] == 1
    assert sim["rx_crc"] == 1  # the frame was dropped, whichever byte changed
    assert (o.status, o.attempts) == ("acked", 2) and sim["accepted"] == 1 and len(accepted) == 1
    if part == 4:  # a lost commit: silence, then the retry
        assert client["ack_timeouts"] == 1 and sim.get("rx_malformed_targets", 0) == 0
    else:  # the next part is out of sequence: one malformed answer, then the retry
        assert sim["rx_malformed_targets"] == 1 and client.get("ack_timeouts", 0) == 0


@pytest.mark.parametrize("part", [0, 2, 4])
def test_a_duplicated_part_is_ignored_and_the_target_applied_once(part):
    o, sim, client, on_bus, accepted, link = _run([FrameFault("duplicate", part=part)])
    assert link.counters["fault_duplicate"] == 1 and len(on_bus) == 6
    assert (o.status, o.attempts) == ("acked", 1)
    assert sim["rx_duplicates"] == 1 and sim["accepted"] == 1 and len(accepted) == 1
    assert sim.get("rx_malformed_targets", 0) == 0


@pytest.mark.parametrize("part", [0, 1, 2, 3])
def test_reordered_parts_are_answered_malformed_once_and_retried(part):
    o, sim, client, on_bus, accepted, link = _run([FrameFault("reorder", part=part)])
    assert link.counters["fault_reorder"] == 1
    first = [(f.data[1] >> 4) & 0x7 for f in on_bus[:5]]
    assert first == [p for p in range(5) if p != part][:part] + [part + 1, part] + list(range(part + 2, 5))
    assert sim["accepted"] == 1 and len(accepted) == 1  # applied once, from a retry
    if part == 0:  # part 1 first (malformed), then part 0 starts a sequence that part 2 breaks (malformed)
        assert sim["rx_malformed_targets"] == 2 and o.status == "acked" and o.attempts in (2, 3)
    else:
        assert sim["rx_malformed_targets"] == 1 and (o.status, o.attempts) == ("acked", 2)


def test_every_part_corrupted_every_time_is_never_applied():
    o, sim, client, on_bus, accepted, _ = _run([FrameFault("corrupt", byte=3, times=0)])
    assert o.status == "gave_up" and o.attempts == 3
    assert sim["rx_crc"] == 15 and accepted == [] and sim.get("accepted", 0) == 0


def test_corrupt_changes_exactly_the_chosen_byte():
    f = WireFrame(CUT_TARGET, bytes(range(8)))
    for byte in range(8):
        d = corrupt(f, byte, 0xA5).data
        assert [i for i in range(8) if d[i] != f.data[i]] == [byte] and d[byte] == byte ^ 0xA5
    with pytest.raises(ValueError, match="outside"):
        corrupt(f, 8, 1)
    with pytest.raises(ValueError, match="unknown host fault"):
        FrameFault("scramble")
