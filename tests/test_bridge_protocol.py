"""The wire format: CRCs, COBS, message round trips, all-or-nothing target assembly."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_bridge.integrity import CobsError, cobs_decode, cobs_encode, crc8_sae_j1850, crc16_ccitt_false
from firmware_bridge.protocol import (
    CONTROLLER_STATES,
    REJECT_REASONS,
    AliveCounters,
    ControllerStatus,
    CounterCheck,
    HostHeartbeat,
    ProtocolError,
    StopResume,
    TargetAssembler,
    TargetReply,
    WireFrame,
    WireTarget,
    database,
    decode,
    describe,
    encode_message,
    encode_target,
)
from firmware_bridge.transport import PacketSplitter, decode_packet, encode_packet


def test_crc_check_values():
    # The catalogue check values of both CRCs (reveng.sourceforge.io catalogue): b"123456789".
    assert crc8_sae_j1850(b"123456789") == 0x4B
    assert crc16_ccitt_false(b"123456789") == 0x29B1


@given(st.binary(max_size=600))
def test_cobs_round_trip_has_no_zero(data):
    enc = cobs_encode(data)
    assert 0 not in enc
    assert cobs_decode(enc) == data


def test_cobs_rejects_garbage():
    for bad in (b"", b"\x05ab", b"\x02\x00", b"\x00"):
        with pytest.raises(CobsError):
            cobs_decode(bad)


def test_dbc_is_the_documented_message_set():
    db = database()
    names = {m.name: (m.frame_id, m.length) for m in db.messages}
    assert names == {"STOP_RESUME": (0x080, 4), "CUT_TARGET": (0x100, 8), "TARGET_REPLY": (0x110, 8),
                     "CTRL_STATUS": (0x120, 8), "HOST_HEARTBEAT": (0x130, 4)}
    for m in db.messages:  # every message carries E2E protection in the same place
        assert (m.get_signal_by_name("crc").start, m.get_signal_by_name("crc").length) == (0, 8)
        assert (m.get_signal_by_name("counter").start, m.get_signal_by_name("counter").length) == (8, 4)
    ct = db.get_message_by_name("CUT_TARGET")
    assert ct.get_signal_by_name("pos_x").unit == "mm" and ct.get_signal_by_name("approach_az").unit == "mrad"


single = st.one_of(
    st.builds(StopResume, st.sampled_from(["stop", "resume"]), st.integers(0, 255)),
    st.builds(TargetReply, st.integers(0, 0xFFFF), st.booleans(), st.sampled_from(REJECT_REASONS),
              st.integers(0, 255)),
    st.builds(TargetReply, st.integers(0, 0xFFFF), st.just(False), st.just("none"), st.integers(0, 255),
              st.just(True)),
    st.builds(ControllerStatus, st.sampled_from(CONTROLLER_STATES), st.integers(0, 0xFFFF), st.integers(0, 255),
              st.integers(0, 255), st.integers(0, 0xFFFF)),
    st.builds(HostHeartbeat, st.sampled_from(["ok", "degraded", "stopping"]), st.integers(0, 0xFFFF)),
)


@given(single, st.integers(0, 15))
def test_single_frame_messages_round_trip(msg, counter):
    f = encode_message(msg, counter)
    d = decode(f)
    assert d.message == msg and d.counter == counter
    # the serial packet carries the identical frame
    assert decode_packet(encode_packet(f)[:-1]) == f


def unit_vectors():
    return st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
        lambda v: math.sqrt(sum(c * c for c in v)) > 0.1)


targets = st.builds(
    WireTarget, st.integers(0, 0xFFFF),
    st.tuples(st.floats(-3.2, 3.2), st.floats(-3.2, 3.2), st.floats(-3.2, 3.2)), unit_vectors(),
    st.floats(0, 0.025), st.floats(0, 0.6), st.floats(0, 1), st.floats(0, 60), st.booleans())


@given(targets, st.integers(0, 15))
def test_target_round_trip_within_wire_resolution(t, start):
    counters = AliveCounters()
    for _ in range(start):
        counters.take(0x100)
    frames = encode_target(t, counters)
    assert len(frames) == 5 and all(len(f.data) == 8 for f in frames)
    asm = TargetAssembler()
    results = [asm.feed(decode(f)) for f in frames]
    assert results[:4] == [None] * 4
    got = results[4]
    assert got.target_id == t.target_id
    assert all(abs(a - b) <= 0.5e-4 + 1e-12 for a, b in zip(got.position_m, t.position_m))  # 0.1 mm steps
    n = math.sqrt(sum(c * c for c in t.approach))
    cosang = sum(a * b / n for a, b in zip(got.approach, t.approach))
    assert cosang > math.cos(0.002)  # mrad steps
    assert abs(got.radius_m - t.radius_m) <= 0.5e-4 + 1e-12 and abs(got.length_m - t.length_m) <= 0.5e-4 + 1e-12
    assert abs(got.confidence - t.confidence) <= 0.0025 + 1e-12
    assert abs(got.valid_for_s - min(t.valid_for_s, 65.535)) <= 0.0005 + 1e-12
    # the dry-run flag: byte 1 bit 7 of every frame, set exactly when the target is a dry run
    assert got.dry_run == t.dry_run
    assert [bool(f.data[1] & 0x80) for f in frames] == [t.dry_run] * 5
    assert all(decode(f).message.dry_run == t.dry_run for f in frames)


def test_a_dry_run_reply_is_never_an_acceptance():
    with pytest.raises(ProtocolError, match="never an acceptance"):
        encode_message(TargetReply(1, True, "none", 0, dry_run=True), 0)
    d = decode(encode_message(TargetReply(1, False, "none", 3, dry_run=True), 0)).message
    assert (d.accepted, d.dry_run, d.reason) == (False, True, "none")
    assert describe(encode_message(TargetReply(1, False, "none", 3, dry_run=True), 0)).count("result=dry_run") == 1


def test_a_transfer_mixing_dry_run_and_live_parts_is_never_applied():
    t = WireTarget(42, (0.1, -0.05, -0.5), (0.0, 0.0, -1.0), 0.006, 0.2, 0.9, 0.2)
    for flipped in range(1, 5):  # one part of a live target flagged, and one part of a dry run not
        for dry in (False, True):
            frames = encode_target(WireTarget(**{**t.__dict__, "dry_run": dry}), AliveCounters())
            other = encode_target(WireTarget(**{**t.__dict__, "dry_run": not dry}), AliveCounters())
            frames[flipped] = other[flipped]
            asm = TargetAssembler()
            with pytest.raises(ProtocolError, match="malformed"):
                for f in frames:
                    asm.feed(decode(f))


def _frames():
    t = WireTarget(42, (0.1, -0.05, -0.5), (0.0, 0.0, -1.0), 0.006, 0.2, 0.9, 0.2)
    return encode_target(t, AliveCounters())


@pytest.mark.parametrize("mangle", ["drop_part", "swap_parts", "repeat_part", "other_id", "no_part0",
                                    "bad_payload_crc"])
def test_broken_target_sequences_are_never_applied(mangle):
    frames = _frames()
    if mangle == "drop_part":
        frames = frames[:2] + frames[3:]
    elif mangle == "swap_parts":
        frames[1], frames[2] = frames[2], frames[1]
    elif mangle == "repeat_part":
        frames = frames[:3] + [frames[2]] + frames[3:]
    elif mangle == "other_id":
        other = encode_target(WireTarget(43, (0.1, -0.05, -0.5), (0, 0, -1), 0.006, 0.2, 0.9, 0.2), AliveCounters())
        frames[2] = other[2]
    elif mangle == "no_part0":
        frames = frames[1:]
    elif mangle == "bad_payload_crc":
        # a commit built for different data (valid E2E CRC-8, wrong payload CRC-16)
        other = encode_target(WireTarget(42, (0.2, -0.05, -0.5), (0, 0, -1), 0.006, 0.2, 0.9, 0.2), AliveCounters())
        frames[4] = other[4]
    asm = TargetAssembler()
    applied, malformed = [], 0
    for f in frames:
        try:
            r = asm.feed(decode(f))
        except ProtocolError as err:
            assert err.kind == "malformed"
            malformed += 1
            continue
        if r is not None:
            applied.append(r)
    assert applied == [] and malformed == 1  # answered once: the rest of a broken transfer is dropped unanswered


def test_new_part0_abandons_an_unfinished_target():
    a, b = _frames(), encode_target(WireTarget(7, (0, 0, -0.4), (0, 0, -1), 0.005, 0.1, 1.0, 0.1), AliveCounters())
    asm = TargetAssembler()
    for f in a[:3] + b:
        r = asm.feed(decode(f))
    assert r.target_id == 7


def test_e2e_crc_covers_id_and_every_bit():
    f = encode_message(ControllerStatus("moving", 5, 0, 1, 2), 3)
    for byte in range(1, 8):
        for bit in range(8):
            data = bytearray(f.data)
            data[byte] ^= 1 << bit
            with pytest.raises(ProtocolError) as e:
                decode(WireFrame(f.arbitration_id, bytes(data)))
            assert e.value.kind == "crc"
    # the same bytes under another id of equal length fail: the id is part of the CRC
    with pytest.raises(ProtocolError):
        decode(WireFrame(0x110, f.data))


def test_counter_check_classifies():
    c = CounterCheck()
    assert [c.classify(1, n) for n in (3, 4, 4, 6, 7, 7, 8)] == ["new", "new", "duplicate", "gap", "new",
                                                                 "duplicate", "new"]
    assert c.classify(1, 15) == "gap" and c.classify(1, 0) == "new"


def test_packet_splitter_resynchronises_after_noise():
    frames = [encode_message(HostHeartbeat("ok", i), i & 15) for i in range(5)]
    stream = b"\x13\x37garbage\x00" + b"".join(encode_packet(f) for f in frames[:2]) + b"\xff" * 300 + b"\x00" \
        + b"".join(encode_packet(f) for f in frames[2:])
    sp = PacketSplitter()
    out = []
    for i in range(0, len(stream), 7):  # arrives in arbitrary chunks
        out += sp.feed(stream[i:i + 7])
    good = [x for x in out if isinstance(x, WireFrame)]
    bad = [x for x in out if isinstance(x, ProtocolError)]
    assert good == frames and len(bad) == 2


def test_describe_names_signals_with_units():
    line = describe(_frames()[0])
    assert "CUT_TARGET" in line and "pos_x=100mm" in line and "target_id=42" in line
    assert "!! crc" in describe(WireFrame(0x100, b"\x00" * 8))
    assert "bus-off" in describe(WireFrame(0x40, bytes(8), is_error=True))
