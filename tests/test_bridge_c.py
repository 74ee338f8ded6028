"""The firmware side: C generated from the DBC builds with -Wall -Werror and agrees with Python bit for bit."""

from __future__ import annotations

import random
import shutil
import subprocess

import pytest

from firmware_bridge.gen_c import C_DIR, generate, without_stamp
from firmware_bridge.protocol import (
    CONTROLLER_STATES,
    REJECT_REASONS,
    AliveCounters,
    ControllerStatus,
    HostHeartbeat,
    ProtocolError,
    StopResume,
    TargetReply,
    WireFrame,
    WireTarget,
    database,
    decode,
    encode_message,
    encode_target,
)

GCC = shutil.which("gcc")
needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc not installed (bootstrap.sh test installs it when root)")


def test_committed_c_matches_the_dbc(tmp_path):
    for p in generate(tmp_path):
        assert without_stamp(p.read_text()) == without_stamp((C_DIR / p.name).read_text()), \
            f"{p.name} is stale: run python -m firmware_bridge.gen_c"


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    if GCC is None:
        pytest.skip("gcc not installed (bootstrap.sh test installs it when root)")
    exe = tmp_path_factory.mktemp("c") / "check_frames"
    srcs = [str(C_DIR / n) for n in ("check_frames.c", "ys3am.c", "ys3am_e2e.c")]
    r = subprocess.run([GCC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-o", str(exe), *srcs],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return exe


def _python_line(f: WireFrame) -> str:
    """What the C harness must print for frame f, computed with the Python codec."""
    try:
        decode(f)
        status = "ok"
    except ProtocolError as err:
        status = "crc" if err.kind == "crc" else "ok"
    msg = database().get_message_by_frame_id(f.arbitration_id)
    raw = msg.decode(f.data, decode_choices=False, scaling=False)
    head = ["counter", "crc", "dry_run", "part", "target_id"] if msg.name == "CUT_TARGET" else []
    rest = sorted(k for k in raw if k not in head)
    parts = [f"{k}={raw[k]}" for k in head] + [f"{k}={raw[k]}" for k in rest]
    if msg.name == "STOP_RESUME":
        parts = [f"{k}={raw[k]}" for k in ("command", "counter", "crc", "reason")]
    return f"{f.arbitration_id:03X} {status} " + " ".join(parts) + f" repacked={f.data.hex().upper()}"


def _frames(seed: int, n: int) -> tuple[list[WireFrame], list[WireTarget]]:
    rng = random.Random(seed)
    counters = AliveCounters()
    frames, targets = [], []
    for _ in range(n):
        t = WireTarget(rng.randrange(0x10000), tuple(rng.uniform(-3.2, 3.2) for _ in range(3)),
                       (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-1, -0.1)), rng.uniform(0, 0.025),
                       rng.uniform(0, 0.6), rng.random(), rng.uniform(0, 1), rng.random() < 0.5)
        targets.append(t)
        frames += encode_target(t, counters)
        c = rng.randrange(16)
        frames.append(encode_message(rng.choice([
            StopResume(rng.choice(["stop", "resume"]), rng.randrange(256)),
            TargetReply(rng.randrange(0x10000), rng.random() < 0.5, rng.choice(REJECT_REASONS), rng.randrange(256)),
            TargetReply(rng.randrange(0x10000), False, "none", rng.randrange(256), dry_run=True),
            ControllerStatus(rng.choice(CONTROLLER_STATES), rng.randrange(0x10000), rng.randrange(256),
                             rng.randrange(256), rng.randrange(0x10000)),
            HostHeartbeat(rng.choice(["ok", "degraded", "stopping"]), rng.randrange(0x10000))]), c))
    return frames, targets


@needs_gcc
def test_c_and_python_agree_bit_for_bit(harness):
    frames, targets = _frames(seed=5, n=300)
    # and frames the C side must reject: one bit flipped outside the CRC byte
    rng = random.Random(6)
    corrupted = []
    for f in frames[:200]:
        d = bytearray(f.data)
        d[rng.randrange(1, len(d))] ^= 1 << rng.randrange(8)
        corrupted.append(WireFrame(f.arbitration_id, bytes(d)))
    stdin = "".join(f"{f.arbitration_id:X} {f.data.hex()}\n" for f in frames)
    out = subprocess.run([str(harness)], input=stdin, capture_output=True, text=True, check=True).stdout.splitlines()
    frame_lines = [ln for ln in out if not ln.startswith("TARGET")]
    target_lines = [ln for ln in out if ln.startswith("TARGET")]
    assert frame_lines == [_python_line(f) for f in frames]
    expected_targets = []
    for t in targets:
        fs = encode_target(t, AliveCounters())
        s = {}
        for f in fs[:4]:
            s.update(database().get_message_by_frame_id(f.arbitration_id).decode(f.data, scaling=False,
                                                                                 decode_choices=False))
        expected_targets.append(
            f"TARGET target_id={t.target_id} pos_x={s['pos_x']} pos_y={s['pos_y']} pos_z={s['pos_z']} "
            f"radius={s['radius']} confidence={s['confidence']} approach_az={s['approach_az']} "
            f"approach_el={s['approach_el']} length={s['length']} valid_for={s['valid_for']} "
            f"dry_run={int(t.dry_run)}")
    assert target_lines == expected_targets

    stdin = "".join(f"{f.arbitration_id:X} {f.data.hex()}\n" for f in corrupted)
    out = subprocess.run([str(harness)], input=stdin, capture_output=True, text=True, check=True).stdout.splitlines()
    assert [ln.split()[1] for ln in out if not ln.startswith("TARGET")] == ["crc"] * len(corrupted)
    assert not any(ln.startswith("TARGET target_id") for ln in out)  # nothing corrupted is ever applied


@needs_gcc
def test_c_assembler_rejects_broken_sequences(harness):
    fs = encode_target(WireTarget(5, (0.1, 0.2, -0.4), (0, 0, -1), 0.006, 0.2, 0.9, 0.2), AliveCounters())
    broken = fs[:2] + fs[3:]  # part 2 lost
    stdin = "".join(f"{f.arbitration_id:X} {f.data.hex()}\n" for f in broken)
    out = subprocess.run([str(harness)], input=stdin, capture_output=True, text=True, check=True).stdout
    assert "TARGET malformed target_id=5" in out and "TARGET target_id" not in out
    assert out.count("TARGET malformed") == 1  # answered once: the rest of the transfer is dropped unanswered


def _c_targets(harness, frames) -> list[str]:
    stdin = "".join(f"{f.arbitration_id:X} {f.data.hex()}\n" for f in frames)
    out = subprocess.run([str(harness)], input=stdin, capture_output=True, text=True, check=True).stdout
    return [ln for ln in out.splitlines() if ln.startswith("TARGET")]


@needs_gcc
def test_c_assembler_keeps_the_dry_run_flag_and_refuses_a_mixed_transfer(harness):
    t = WireTarget(9, (0.1, 0.2, -0.4), (0, 0, -1), 0.006, 0.2, 0.9, 0.2, dry_run=True)
    assert _c_targets(harness, encode_target(t, AliveCounters()))[0].endswith("dry_run=1")
    # one live part among dry-run ones (each frame sealed correctly): never applied, either way
    live = encode_target(WireTarget(9, (0.1, 0.2, -0.4), (0, 0, -1), 0.006, 0.2, 0.9, 0.2), AliveCounters())
    mixed = encode_target(t, AliveCounters())
    mixed[2] = live[2]
    assert _c_targets(harness, mixed) == ["TARGET malformed target_id=9"]
