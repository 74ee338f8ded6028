"""Commissioning tools behind `ys3am-edge bridge ...` and the bridge benchmark.

- `monitor`: decodes live traffic with the DBC, one line per frame (candump with names and values);
- `send_one`: sends one test target, waits for the answer, says what happened;
- `run_sim_controller`: the controller simulator in the foreground, one status line per second;
- `bench_bridge`: target -> acknowledgement round trip and bus load.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, replace

import numpy as np

from firmware_bridge.client import ClientSettings, ControllerClient
from firmware_bridge.protocol import WireFrame, describe
from firmware_bridge.simulator import ControllerSimulator, Faults, SimulatorSettings
from firmware_bridge.transport import Link, LinkSettings, open_link


def frame_bits(frame: WireFrame, fd: bool = False) -> int:
    """Bits one classic CAN frame with an 11-bit id takes on the bus, worst-case bit stuffing
    included: 34 + 8n stuffable bits (SOF to CRC) plus their stuff bits, then 13 fixed bits
    (CRC delimiter, ACK, EOF, intermission). 8 data bytes: 135 bits."""
    n = len(frame.data)
    return 47 + 8 * n + (33 + 8 * n) // 4


def monitor(link: Link, duration_s: float | None = None, count: int | None = None, out=None) -> int:
    """Print every frame seen until `duration_s` or `count`; returns the number of frames."""
    out = out or sys.stdout
    seen = 0
    t0 = time.monotonic()
    end = None if duration_s is None else t0 + duration_s
    while (end is None or time.monotonic() < end) and (count is None or seen < count):
        frame = link.recv(0.1)
        if frame is None:
            continue
        seen += 1
        shown = WireFrame(frame.arbitration_id, frame.data, frame.timestamp - t0, frame.is_error)
        out.write(describe(shown) + "\n")
        out.flush()
    return seen


@dataclass(frozen=True)
class TestTarget:
    """A target typed in by hand (robot frame, SI units), captured now."""

    position_m: tuple[float, float, float]
    approach: tuple[float, float, float] = (0.0, 0.0, -1.0)
    radius_m: float = 0.006
    length_m: float = 0.20
    confidence: float = 1.0
    capture_time: float = 0.0
    target_id: int = 0


def send_one(link: Link, settings: ClientSettings, target: TestTarget, link_wait_s: float = 2.0,
             out=None) -> int:
    """Exit status 0 when the controller accepted the target, 1 otherwise (the reason is printed)."""
    out = out or sys.stdout
    with ControllerClient(link, settings) as client:
        if not client.wait_link_up(link_wait_s):
            out.write(f"no controller status on {link.name} within {link_wait_s:g} s: link down, nothing sent\n")
            return 1
        st = client.status
        out.write(f"controller: {st.state}, queue {st.queue_depth}, cuts done {st.cuts_done}\n")
        o = client.send_target(replace(target, capture_time=time.monotonic()))
        rtt = f" in {o.round_trip_s * 1000:.2f} ms" if o.round_trip_s is not None else ""
        out.write(f"target {o.wire_id}: {o.status} ({o.detail}) after {o.attempts} attempt(s){rtt}\n")
        return 0 if o.acked or o.status == "dry_run" else 1


def run_sim_controller(link: Link, settings: SimulatorSettings, faults: Faults, duration_s: float | None,
                       out=None) -> dict:
    """Run the simulator in the foreground, printing one status line per second; its counters and
    the frames its link received and sent at the end."""
    out = out or sys.stdout
    sim = ControllerSimulator(link, settings, faults)
    sim.start()
    t0 = time.monotonic()
    try:
        while sim._thread.is_alive() and (duration_s is None or time.monotonic() - t0 < duration_s):
            time.sleep(min(1.0, duration_s - (time.monotonic() - t0)) if duration_s else 1.0)
            c = sim.counters
            out.write(f"[{time.monotonic() - t0:7.1f} s] {sim.state:<8} accepted {c['accepted']} "
                      f"rejected {sum(v for k, v in c.items() if k.startswith('rejected_'))} "
                      f"cuts {sim._cuts} rx {link.counters['rx']} tx {link.counters['tx']}\n")
            out.flush()
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
    return {**sim.counters, "frames_received": link.counters["rx"], "frames_sent": link.counters["tx"]}


def bench_bridge(targets: int = 1000, load_seconds: float = 5.0, rate_hz: float = 10.0,
                 bitrate: int = 500_000, channel: str = "ys3am-bench") -> dict:
    """Round trip (send the five frames of a target -> its acceptance) on python-can's virtual bus,
    client and simulator in one process on two threads; then bus load at `rate_hz` targets/s plus
    both heartbeats and the controller's status on every change, from the bits of every frame seen
    on the bus."""
    ls = LinkSettings(interface="virtual", channel=channel)
    sim_settings = SimulatorSettings(cycle_time_s=1e-5, queue_size=255)  # the arm never the bottleneck
    bits: list[tuple[float, int]] = []
    with ControllerSimulator(open_link(ls), sim_settings) as sim, ControllerClient(open_link(ls)) as client:
        client.link.add_tap(lambda d, f: bits.append((f.timestamp, frame_bits(f))))
        if not client.wait_link_up(2.0):
            raise RuntimeError("simulator did not come up")
        rtts = []
        for _ in range(targets):
            o = client.send_target(TestTarget((0.0, 0.0, -0.5), capture_time=time.monotonic()))
            if o.round_trip_s is not None and o.acked:
                rtts.append(o.round_trip_s * 1000.0)
        # Load phase: the arm keeps pace with the targets (one cut per target period), so its status
        # changes (idle -> moving -> cutting -> done) add frames as they would on the machine.
        sim.settings = SimulatorSettings(cycle_time_s=0.9 / rate_hz, queue_size=255)
        bits.clear()
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < load_seconds:
            due = t0 + n / rate_hz
            time.sleep(max(0.0, due - time.monotonic()))
            client.send_target(TestTarget((0.0, 0.0, -0.5), capture_time=time.monotonic()))
            n += 1
        elapsed = time.monotonic() - t0
        window = [b for ts, b in bits if t0 <= ts <= t0 + elapsed]
    r = np.array(rtts)
    bps = sum(window) / elapsed
    return {"targets": targets, "acked": len(rtts), "rtt_ms_p50": float(np.percentile(r, 50)),
            "rtt_ms_p99": float(np.percentile(r, 99)), "rtt_ms_max": float(r.max()),
            "load_targets_per_s": n / elapsed, "load_frames_per_s": len(window) / elapsed,
            "load_bits_per_s": bps, "bus_load_pct": 100.0 * bps / bitrate, "bitrate": bitrate}
