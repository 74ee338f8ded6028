"""The safety interlock (issue 11 item 1): nothing synthetic or replayed reaches a real controller,
the controller simulator never opens a hardware interface and never shares a bus with another
controller. Every combination of source x controller x bus, the bus probe in one process, and a
second controller process on a shared udp_multicast bus in a private network namespace."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from firmware_bridge.protocol import HostHeartbeat, encode_message
from firmware_bridge.ptycable import PtyCable
from firmware_bridge.simulator import ControllerSimulator, SimulatorSettings
from firmware_bridge.transport import Link, LinkError, LinkSettings, hardware_reason, open_link
from ys3am_edge.cli import main
from ys3am_edge.config import parse_config
from ys3am_edge.errors import UserError
from ys3am_edge.runtime import interlock

BUSES = {
    "virtual": {"transport": "can", "can_interface": "virtual", "can_channel": "x"},
    "udp_multicast": {"transport": "can", "can_interface": "udp_multicast", "can_channel": "239.74.163.9"},
    "socketcan": {"transport": "can", "can_interface": "socketcan", "can_channel": "can0"},
    "pcan": {"transport": "can", "can_interface": "pcan", "can_channel": "PCAN_USBBUS1"},
    "serial": {"transport": "serial", "serial_url": "/dev/ttyACM0"},
}
# The specification, written out: (source, simulate_controller, bus) -> what must happen.
# "real": allowed, real controller; "sim": allowed, simulator, private by construction;
# "sim+probe": allowed, simulator, after listening for other nodes; "R:<words>": refused, saying so.
EXPECTED = {}
for bus in BUSES:
    EXPECTED[("realsense", False, bus)] = "real"
    for src in ("sim", "recording"):
        EXPECTED[(src, False, bus)] = "R:not a live camera"
    for src in ("realsense", "sim", "recording"):
        EXPECTED[(src, True, bus)] = {"virtual": "sim", "udp_multicast": "sim+probe",
                                      "socketcan": "R:never opens a hardware interface",
                                      "pcan": "R:never opens a hardware interface",
                                      "serial": "R:never opens a serial port"}[bus]


def _cfg(source, simulate, bus):
    cam = {"source": source}
    if source == "recording":
        cam["recording_path"] = "/somewhere/field.db3"
    return {"camera": cam, "bridge": {"simulate_controller": simulate, **BUSES[bus]}}


@pytest.mark.parametrize("source, simulate, bus", sorted(EXPECTED))
def test_every_combination_of_source_controller_and_bus(source, simulate, bus):
    want = EXPECTED[(source, simulate, bus)]
    data = _cfg(source, simulate, bus)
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
sim_pool_frames = 3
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
