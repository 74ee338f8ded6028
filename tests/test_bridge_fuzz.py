"""Fuzz both decoders: every input is decoded or rejected with ProtocolError, nothing else escapes.

The default suite feeds 60 000 random CAN frames and 60 000 random serial packets (plus hypothesis
cases); `YS3AM_FUZZ_FRAMES=N` sets the count per decoder, and `.ci/run` does a longer run when
its budget allows (`pytest -m longfuzz`).
"""

from __future__ import annotations

import os
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.protocol import (
    AliveCounters,
    ProtocolError,
    TargetAssembler,
    WireFrame,
    WireTarget,
    database,
    decode,
    encode_target,
)
from firmware_bridge.transport import PacketSplitter, decode_packet, encode_packet

KNOWN_IDS = [m.frame_id for m in database().messages]
VALID = encode_target(WireTarget(9, (0.1, 0.0, -0.5), (0, 0, -1), 0.006, 0.2, 0.8, 0.2), AliveCounters())


def _random_frame(rng: random.Random) -> WireFrame:
    kind = rng.random()
    if kind < 0.3:  # a valid frame with bits flipped
        f = rng.choice(VALID)
        data = bytearray(f.data)
        for _ in range(rng.randint(1, 4)):
            data[rng.randrange(8)] ^= 1 << rng.randrange(8)
        return WireFrame(f.arbitration_id, bytes(data))
    ident = rng.choice(KNOWN_IDS) if kind < 0.85 else rng.randrange(0x800)
    length = {m.frame_id: m.length for m in database().messages}.get(ident, 8)
    n = length if rng.random() < 0.7 else rng.randrange(0, 65)
    data = bytearray(rng.randbytes(n))
    if kind < 0.7 and n >= 2:  # a valid E2E CRC over random content: reaches the signal decoding
        from firmware_bridge.protocol import _e2e_crc
        data[0] = _e2e_crc(ident, bytes(data[1:]))
    return WireFrame(ident, bytes(data), is_error=rng.random() < 0.01)


def fuzz_can(n: int, seed: int) -> dict:
    rng = random.Random(seed)
    asm = TargetAssembler()
    outcome = {"decoded": 0, "rejected": 0, "targets": 0, "broken_sequences": 0}
    for _ in range(n):
        f = _random_frame(rng)
        try:
            d = decode(f)
        except ProtocolError:
            outcome["rejected"] += 1
            continue
        outcome["decoded"] += 1
        if d.name == "CUT_TARGET":
            try:
                if asm.feed(d) is not None:
                    outcome["targets"] += 1
            except ProtocolError:
                outcome["broken_sequences"] += 1
    return outcome


def fuzz_serial(n: int, seed: int) -> dict:
    rng = random.Random(seed)
    sp = PacketSplitter()
    outcome = {"frames": 0, "errors": 0}
    valid = [encode_packet(f) for f in VALID]
    for _ in range(n):
        kind = rng.random()
        if kind < 0.4:
            chunk = bytearray(rng.choice(valid))
            for _ in range(rng.randint(0, 3)):
                chunk[rng.randrange(len(chunk))] = rng.randrange(256)
        else:
            chunk = bytearray(rng.randbytes(rng.randrange(1, 40)))
            if kind < 0.8:
                chunk.append(0)
        try:
            decode_packet(bytes(chunk).split(b"\x00")[0])
        except ProtocolError:
            pass
        for item in sp.feed(bytes(chunk)):
            outcome["frames" if isinstance(item, WireFrame) else "errors"] += 1
    return outcome


N = int(os.environ.get("YS3AM_FUZZ_FRAMES", "60000"))


def test_fuzz_can_decoder():
    r = fuzz_can(N, seed=1)
    assert r["decoded"] + r["rejected"] == N
    assert r["decoded"] > N // 20 and r["rejected"] > N // 10  # both paths really exercised


def test_fuzz_serial_decoder():
    r = fuzz_serial(N, seed=2)
    assert r["frames"] > 0 and r["errors"] > 0


@pytest.mark.longfuzz
def test_fuzz_long_run():
    n = int(os.environ.get("YS3AM_LONG_FUZZ_FRAMES", "1000000"))
    r = fuzz_can(n, seed=11)
    assert r["decoded"] + r["rejected"] == n
    s = fuzz_serial(n, seed=12)
    assert s["frames"] > 0


@settings(max_examples=1500, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=64), st.booleans())
def test_hypothesis_can_decoder_total(ident, data, err):
    try:
        decode(WireFrame(ident, data, is_error=err))
    except ProtocolError:
        pass


@settings(max_examples=1500, deadline=None)
@given(st.binary(max_size=300))
def test_hypothesis_serial_decoder_total(data):
    try:
        decode_packet(data)
    except ProtocolError:
        pass
    for item in PacketSplitter().feed(data):
        assert isinstance(item, (WireFrame, ProtocolError))
