"""The safety interlock (issue 11 item 1): nothing synthetic or replayed reaches a real controller
(except as a dry run, every target flagged), the controller simulator never opens a hardware
interface and never shares a bus with another controller, at start or later. Every combination of
source x controller x bus x dry run, the bus probe in one process, a controller that joins later on
one bus, and a second controller process on a shared udp_multicast bus in a private network
namespace."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from firmware_bridge.client import ControllerClient
from firmware_bridge.protocol import CUT_TARGET, STOP_RESUME, HostHeartbeat, decode, encode_message
from firmware_bridge.ptycable import PtyCable
from firmware_bridge.simulator import ControllerSimulator, SimulatorSettings
from firmware_bridge.tools import TestTarget as HandTarget  # (not collected as a test class)
from firmware_bridge.transport import Link, LinkError, LinkSettings, hardware_reason, open_link
from tests.configs import POOL_FRAMES
from ys3am_edge.cli import main
from ys3am_edge.config import parse_config
from ys3am_edge.errors import UserError
from ys3am_edge.runtime import interlock
from ys3am_edge.runtime.bridge import client_settings

BUSES = {
    "virtual": {"transport": "can", "can_interface": "virtual", "can_channel": "x"},
    "udp_multicast": {"transport": "can", "can_interface": "udp_multicast", "can_channel": "239.74.163.9"},
    "socketcan": {"transport": "can", "can_interface": "socketcan", "can_channel": "can0"},
    "pcan": {"transport": "can", "can_interface": "pcan", "can_channel": "PCAN_USBBUS1"},
    "serial": {"transport": "serial", "serial_url": "/dev/ttyACM0"},
}
# The specification, written out: (source, simulate_controller, bus, dry_run) -> what must happen.
# "real": allowed, real controller; "sim": allowed, simulator, private by construction;
# "sim+probe": allowed, simulator, after listening for other nodes; "R:<words>": refused, saying so.
# A dry run changes one thing: a real controller with a non-live source, every target flagged.
EXPECTED = {}
for bus in BUSES:
    for dry in (False, True):
        EXPECTED[("realsense", False, bus, dry)] = "real"
        for src in ("sim", "recording"):
            EXPECTED[(src, False, bus, dry)] = "real" if dry else "R:not a live camera"
        for src in ("realsense", "sim", "recording"):
            EXPECTED[(src, True, bus, dry)] = {"virtual": "sim", "udp_multicast": "sim+probe",
                                               "socketcan": "R:never opens a hardware interface",
                                               "pcan": "R:never opens a hardware interface",
                                               "serial": "R:never opens a serial port"}[bus]


def _cfg(source, simulate, bus, dry_run=False):
    cam = {"source": source}
    if source == "recording":
        cam["recording_path"] = "/somewhere/field.db3"
    return {"camera": cam, "bridge": {"simulate_controller": simulate, "dry_run": dry_run, **BUSES[bus]}}


@pytest.mark.parametrize("source, simulate, bus, dry_run", sorted(EXPECTED))
def test_every_combination_of_source_controller_bus_and_dry_run(source, simulate, bus, dry_run):
    want = EXPECTED[(source, simulate, bus, dry_run)]
    data = _cfg(source, simulate, bus, dry_run)
    if want.startswith("R:"):
        with pytest.raises(UserError) as err:  # the config itself is refused, as `config check` does
            parse_config(data)
        msg = str(err.value)
        assert "safety interlock" in msg and want[2:] in msg and "\n" not in msg
        # and `run` with a config built in code (no file) refuses it the same way, before anything opens
        from ys3am_edge.config import Config, _build

        with pytest.raises(UserError, match=want[2:]):
            interlock.decide(_build(Config, data, ""))
        return
    d = interlock.decide(parse_config(data))
    assert d.controller == ("real" if want == "real" else "simulated")
    assert d.probe == (want == "sim+probe")
    assert d.source_kind == {"realsense": "live", "recording": "replay", "sim": "synthetic"}[source]
    assert d.dry_run == dry_run and ("DRY RUN" in d.line()) == dry_run


def test_dry_run_is_off_by_default():
    assert parse_config({}).bridge.dry_run is False
    with pytest.raises(UserError, match="not a live camera"):
        parse_config({"bridge": {"simulate_controller": False}})


@pytest.mark.parametrize("dry_run", [True, False])
def test_a_dry_run_config_flags_every_target_the_client_sends_and_only_then(dry_run):
    """The bench test: the interlock lets a sim source reach a "real" controller (here the simulator
    on its own bus, standing in for it) only with dry_run, and then every CUT_TARGET frame carries the
    flag and nothing is queued; without dry_run not one frame carries it."""
    cfg = parse_config(_cfg("sim", False, "virtual", dry_run)) if dry_run else parse_config(_cfg("realsense", False,
                                                                                                   "virtual"))
    assert interlock.decide(cfg).controller == "real"
    ls = LinkSettings(channel=f"dry-{uuid.uuid4().hex}")
    flags = []
    with ControllerSimulator(open_link(ls), SimulatorSettings(cycle_time_s=0.02)) as sim, \
            ControllerClient(open_link(ls), client_settings(cfg.bridge)) as client:
        client.link.add_tap(lambda d, f: flags.append(decode(f).message.dry_run)
                            if d == "tx" and f.arbitration_id == CUT_TARGET else None)
        assert client.wait_link_up(2.0)
        outcomes = [client.send_target(_target(time.monotonic())) for _ in range(4)]
    assert len(flags) == 5 * 4 and set(flags) == {dry_run}
    if dry_run:
        assert {o.status for o in outcomes} == {"dry_run"} and sim.accepted == [] and len(sim.dry_run) == 4
    else:
        assert {o.status for o in outcomes} == {"acked"} and len(sim.accepted) == 4 and sim.dry_run == []


def _target(capture_time: float) -> HandTarget:
    return HandTarget((0.0, 0.0, -0.5), capture_time=capture_time)


# --- a controller that joins the bus after the start-up check ----------------------------------------
SHARED = interlock.Decision("sim", "synthetic", "simulated", "can:udp_multicast:x", probe=True)


def _watched_pair(ch: str):
    """The in-process simulator and its client as `run` builds them on a shared bus: watched."""
    client = ControllerClient(open_link(LinkSettings(channel=ch)))
    refused = threading.Event()
    client.add_event_hook(lambda kind, detail: refused.set() if kind == "interlock_refused" else None)
    sim = ControllerSimulator(interlock.watch_for_other_controllers(SHARED, open_link(LinkSettings(channel=ch)),
                                                                    client), SimulatorSettings(cycle_time_s=0.02))
    return sim.start(), client.start(), refused


def test_our_own_simulator_is_never_taken_for_another_controller():
    sim, client, refused = _watched_pair(f"own-{uuid.uuid4().hex}")
    try:
        assert client.wait_link_up(2.0)
        outcomes = [client.send_target(_target(time.monotonic())) for _ in range(5)]
        heard = client.link.counters["rx"]
        deadline = time.monotonic() + 30
        while client.link.counters["rx"] < heard + 20 and time.monotonic() < deadline:  # 20 more of its frames
            time.sleep(0.01)
        assert client.link.counters["rx"] >= heard + 20
    finally:
        client.close()
        sim.close()
    assert all(o.acked for o in outcomes) and not refused.is_set() and client.refused is None
    assert client.counters["rx_foreign_controller"] == 0


def test_a_controller_that_joins_later_stops_every_target_at_once():
    ch = f"late-{uuid.uuid4().hex}"
    sim, client, refused = _watched_pair(ch)
    sent = []
    client.link.add_tap(lambda d, f: sent.append(f.arbitration_id) if d == "tx" else None)
    late = None
    try:
        assert client.wait_link_up(2.0)
        assert client.send_target(_target(time.monotonic())).acked
        late = ControllerSimulator(open_link(LinkSettings(channel=ch)), SimulatorSettings()).start()
        assert refused.wait(5.0)
        n = len(sent)
        outcomes = [client.send_target(_target(time.monotonic())) for _ in range(3)]
        deadline = time.monotonic() + 10
        while late.counters["stops"] < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        if late is not None:
            late.close()
        client.close()
        sim.close()
    assert "another controller joined" in client.refused and "CTRL_STATUS" in client.refused
    assert [(o.status, o.reason, o.attempts) for o in outcomes] == [("not_sent", "interlock", 0)] * 3
    assert CUT_TARGET not in sent[n:] and STOP_RESUME in sent  # nothing more went out, STOP did
    assert late.counters["stops"] == 1 and late.accepted == []  # the newcomer was told to stop
    assert client.counters["interlock_refusals"] == 1 and client.counters["event_interlock_refused"] == 1


def test_the_probe_hears_another_controller_and_a_quiet_bus_passes():
    ch = f"probe-{uuid.uuid4().hex}"
    with open_link(LinkSettings(channel=ch)) as quiet:
        assert interlock.foreign_traffic(quiet, 0.3) is None
    with ControllerSimulator(open_link(LinkSettings(channel=ch)), SimulatorSettings()):
        with open_link(LinkSettings(channel=ch)) as link:
            found = interlock.foreign_traffic(link, 2.0)
    assert found is not None and "another controller" in found and "CTRL_STATUS" in found


def test_the_probe_hears_another_host_too():
    ch = f"probe-{uuid.uuid4().hex}"
    with open_link(LinkSettings(channel=ch)) as other, open_link(LinkSettings(channel=ch)) as link:
        other.send(encode_message(HostHeartbeat("ok", 1), 0))
        found = interlock.foreign_traffic(link, 2.0)
    assert found is not None and "another node" in found and "HOST_HEARTBEAT" in found


def test_check_bus_is_private_refuses_in_one_line():
    ch = f"probe-{uuid.uuid4().hex}"
    decision = interlock.Decision("sim", "synthetic", "simulated", "can:udp_multicast:x", probe=True)
    with ControllerSimulator(open_link(LinkSettings(channel=ch)), SimulatorSettings()):
        with open_link(LinkSettings(channel=ch)) as link:
            with pytest.raises(UserError) as err:
                interlock.check_bus_is_private(link, decision, 2.0)
    assert "another controller" in str(err.value) and "\n" not in str(err.value)


def test_what_counts_as_hardware():
    assert hardware_reason(LinkSettings(interface="virtual")) is None
    assert hardware_reason(LinkSettings(interface="udp_multicast")) is None
    assert hardware_reason(LinkSettings(transport="serial", serial_url="loop://")) is None
    cable = PtyCable()
    try:
        assert hardware_reason(LinkSettings(transport="serial", serial_url=cable.ends[1])) is None
    finally:
        cable.close()
    for ls in (LinkSettings(interface="socketcan", channel="can0"), LinkSettings(interface="pcan"),
               LinkSettings(interface="slcan", channel="/dev/ttyACM0"),
               LinkSettings(transport="serial", serial_url="/dev/ttyUSB0"),
               LinkSettings(transport="serial", serial_url="socket://10.0.0.2:7000")):
        assert hardware_reason(ls) is not None, ls


class _UnknownLink(Link):
    closed = False

    def _close_raw(self):
        _UnknownLink.closed = True


def test_the_simulator_refuses_a_link_that_may_be_hardware():
    link = _UnknownLink("some adapter")
    with pytest.raises(LinkError, match="never opens a hardware interface"):
        ControllerSimulator(link)
    assert _UnknownLink.closed


def test_sim_controller_command_refuses_a_hardware_interface():
    for args in (["--interface", "socketcan", "--channel", "can0"],
                 ["--transport", "serial", "--serial-url", "/dev/ttyUSB0"]):
        r = subprocess.run([sys.executable, "-m", "ys3am_edge.cli", "bridge", "sim-controller", *args, "--duration",
                            "1"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "never opens a hardware interface" in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_doctor_fails_a_non_live_source_with_a_real_controller(tmp_path, capsys):
    f = tmp_path / "c.toml"
    f.write_text("[bridge]\nsimulate_controller = false\n")  # the default source is the simulator
    assert main(["doctor", "--config", str(f)]) == 1
    out = capsys.readouterr().out
    assert "[FAIL] config" in out and "not a live camera" in out


# --- a second controller process on a shared bus ----------------------------------------------------
CAN_NETNS = os.geteuid() == 0 and shutil.which("unshare") and shutil.which("ip")
REPO = Path(__file__).resolve().parents[1]


def _run_config(tmp_path: Path, name: str, source_sim_controller: bool) -> Path:
    f = tmp_path / f"{name}.toml"
    f.write_text(f"""
[camera]
sim_pool_frames = {POOL_FRAMES}
[run]
output_dir = "{tmp_path / name}"
[bridge]
can_interface = "udp_multicast"
can_channel = "239.74.163.2"
simulate_controller = {'true' if source_sim_controller else 'false'}
[bridge.simulator]
cycle_time_s = 0.05
""")
    return f


@pytest.mark.skipif(not CAN_NETNS, reason="needs root, unshare and ip (iproute2) for a private network namespace")
def test_a_second_controller_on_a_shared_bus_gets_nothing(tmp_path):
    """`bridge sim-controller` plays the real controller in a second process on udp_multicast. `run`
    with the simulated camera is refused both ways: with a real controller (the config), and with the
    in-process simulator (the other controller's heartbeat is heard) — and the other controller
    received nothing at all."""
    cli = f"{sys.executable} -m ys3am_edge.cli"
    link = "--interface udp_multicast --channel 239.74.163.2"
    real = _run_config(tmp_path, "real", False)
    simulated = _run_config(tmp_path, "simulated", True)
    script = f"""
ip link set lo up multicast on
ip route add 224.0.0.0/4 dev lo
{cli} bridge monitor {link} --duration 300 > {tmp_path}/witness.log 2>&1 &
witness=$!
{cli} bridge sim-controller {link} --cycle-time 0.05 --duration 300 > {tmp_path}/ctrl.log 2>&1 &
ctrl=$!
{cli} bridge monitor {link} --count 1 --duration 20 > {tmp_path}/first.log 2>&1   # returns once the controller talks
{cli} run --config {real} --duration 3 > {tmp_path}/real.out 2> {tmp_path}/real.err
echo $? > {tmp_path}/real.rc
{cli} run --config {simulated} --duration 3 > {tmp_path}/sim.out 2> {tmp_path}/sim.err
echo $? > {tmp_path}/sim.rc
kill -TERM $ctrl $witness
wait
"""
    subprocess.run(["unshare", "-n", "sh", "-c", script], capture_output=True, text=True, timeout=240, cwd=REPO)
    assert "CTRL_STATUS" in (tmp_path / "first.log").read_text()
    real_err = (tmp_path / "real.err").read_text()
    assert (tmp_path / "real.rc").read_text().strip() == "2", real_err
    assert len(real_err.strip().splitlines()) == 1 and "not a live camera" in real_err
    sim_err = (tmp_path / "sim.err").read_text()
    assert (tmp_path / "sim.rc").read_text().strip() == "2", sim_err
    last = sim_err.strip().splitlines()[-1]
    assert "another controller" in last and "CTRL_STATUS" in last and "Traceback" not in sim_err
    # the witness on the bus heard the controller all along, and never a host: not one heartbeat, no target
    witness = (tmp_path / "witness.log").read_text().splitlines()
    assert sum("CTRL_STATUS" in ln for ln in witness) >= 10
    assert not [ln for ln in witness if any(n in ln for n in ("HOST_HEARTBEAT", "CUT_TARGET", "STOP_RESUME"))]
    summary = next(ln for ln in (tmp_path / "ctrl.log").read_text().splitlines() if ln.startswith("summary:"))
    assert "accepted" not in summary


@pytest.mark.skipif(not CAN_NETNS, reason="needs root, unshare and ip (iproute2) for a private network namespace")
def test_a_controller_process_that_joins_a_running_bus_stops_the_run(tmp_path):
    """`run` with the in-process simulator on udp_multicast passes the start-up check alone and has
    targets acknowledged (its own simulator is not taken for another controller); then `bridge
    sim-controller` joins as a second process. The run refuses from its first heartbeat on: one
    line, STOP to the bus, no target after it, exit 1; the newcomer was told to stop."""
    cfg = _run_config(tmp_path, "joined", True)
    summary = tmp_path / "s.json"
    cli = f"{sys.executable} -m ys3am_edge.cli"
    link = "--interface udp_multicast --channel 239.74.163.2"
    script = f"""
ip link set lo up multicast on
ip route add 224.0.0.0/4 dev lo
{cli} run --config {cfg} --duration 30 --summary-json {summary} > {tmp_path}/run.out 2> {tmp_path}/run.err &
run=$!
i=0
until grep -Eq "acked [1-9]" {tmp_path}/run.out || [ $i -ge 1200 ]; do sleep 0.1; i=$((i+1)); done
{cli} bridge sim-controller {link} --cycle-time 0.05 --duration 300 > {tmp_path}/ctrl.log 2>&1 &
ctrl=$!
i=0
until grep -q "safety interlock:" {tmp_path}/run.err || [ $i -ge 300 ]; do sleep 0.1; i=$((i+1)); done
kill -TERM $run
wait $run
echo $? > {tmp_path}/run.rc
kill -TERM $ctrl
wait
"""
    subprocess.run(["unshare", "-n", "sh", "-c", script], capture_output=True, text=True, timeout=240, cwd=REPO)
    err = (tmp_path / "run.err").read_text()
    lines = [ln for ln in err.splitlines() if "safety interlock:" in ln]
    assert len(lines) == 1 and "another controller joined" in lines[0] and "CTRL_STATUS" in lines[0], err[-3000:]
    assert (tmp_path / "run.rc").read_text().strip() == "1" and "Traceback" not in err
    s = json.loads(summary.read_text())
    assert "another controller joined" in s["interlock_refused"] and s["link"]["interlock_refusals"] == 1
    assert s["targets_acked"] >= 1  # before the newcomer: the run's own simulator answered, unrefused
    from ys3am_edge.fieldlog import read_records

    refusal = [r for r in read_records(s["fieldlog"], "event") if r["kind"] == "interlock_refused"]
    assert len(refusal) == 1
    after = [r for r in read_records(s["fieldlog"], "bus") if r["dir"] == "tx" and r["t"] >= refusal[0]["t"]]
    assert not [r for r in after if r["id"] == CUT_TARGET]  # not one target frame after the refusal
    assert [r for r in after if r["id"] == STOP_RESUME]
    ctrl = next(ln for ln in (tmp_path / "ctrl.log").read_text().splitlines() if ln.startswith("summary:"))
    counts = dict(kv.rsplit(" ", 1) for kv in ctrl.removeprefix("summary: ").split(", "))
    assert int(counts.get("stops", 0)) >= 1, ctrl  # the newcomer heard the STOP


@pytest.mark.skipif(not CAN_NETNS, reason="needs root, unshare and ip (iproute2) for a private network namespace")
def test_alone_on_a_shared_bus_the_simulator_runs(tmp_path):
    """The positive control: nobody else on the udp_multicast bus, so the run starts and its targets
    reach the in-process simulator; the field log says where they came from."""
    cfg = _run_config(tmp_path, "alone", True)
    summary = tmp_path / "s.json"
    script = f"""
ip link set lo up multicast on
ip route add 224.0.0.0/4 dev lo
exec {sys.executable} -m ys3am_edge.cli run --config {cfg} --duration 8 --summary-json {summary}
"""
    r = subprocess.run(["unshare", "-n", "sh", "-c", script], capture_output=True, text=True, timeout=180, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(summary.read_text())
    assert s["targets_acked"] > 0 and "checked free of other nodes" in s["interlock"]
    from ys3am_edge.fieldlog import read_records

    targets = read_records(s["fieldlog"], "target")
    assert targets and all((t["source"], t["source_kind"]) == ("sim", "synthetic") for t in targets)
