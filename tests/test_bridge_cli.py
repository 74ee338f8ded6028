"""`ys3am-edge bridge ...` and `bench bridge` as an operator runs them."""

from __future__ import annotations

import subprocess
import sys
import uuid

from firmware_bridge.simulator import ControllerSimulator, SimulatorSettings
from firmware_bridge.transport import LinkSettings, open_link
from ys3am_edge.cli import main


def _sim(channel):
    return ControllerSimulator(open_link(LinkSettings(channel=channel)), SimulatorSettings(cycle_time_s=0.05))


def test_send_gets_an_answer(capsys):
    ch = f"cli-{uuid.uuid4().hex}"
    with _sim(ch):
        assert main(["bridge", "send", "--channel", ch, "--x", "0.1", "--y", "0", "--z", "-0.5"]) == 0
        out = capsys.readouterr().out
        assert "controller: idle" in out and ": acked" in out
        assert main(["bridge", "send", "--channel", ch, "--x", "0.9", "--y", "0", "--z", "-0.5"]) == 1
        assert "not_sent (out_of_reach)" in capsys.readouterr().out


def test_send_without_a_controller_says_link_down(capsys):
    assert main(["bridge", "send", "--channel", f"none-{uuid.uuid4().hex}", "--x", "0", "--y", "0", "--z", "-0.5",
                 "--wait", "0.3"]) == 1
    assert "link down, nothing sent" in capsys.readouterr().out


def test_monitor_decodes_traffic(capsys):
    ch = f"mon-{uuid.uuid4().hex}"
    with _sim(ch):
        assert main(["bridge", "monitor", "--channel", ch, "--count", "3"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert sum("CTRL_STATUS" in ln and "state=idle" in ln for ln in lines) == 3


def test_sim_controller_on_a_pty_runs_and_reports():
    r = subprocess.run([sys.executable, "-m", "ys3am_edge.cli", "bridge", "sim-controller", "--transport", "serial",
                        "--pty", "--duration", "1.2", "--fault", "drop=0.1"], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stderr
    assert "point the host at /dev/pts/" in r.stdout and "faults: drop=0.1" in r.stdout and "summary:" in r.stdout


def test_bad_arguments_are_one_line_errors():
    for args, needle in ((["sim-controller", "--fault", "explode"], "unknown fault 'explode'"),
                         (["sim-controller", "--fault", "drop=2"], "probability"),
                         (["sim-controller", "--pty"], "--pty needs --transport serial"),
                         (["send", "--x", "0", "--y", "0", "--z", "0", "--approach", "1,2"], "three comma-separated"),
                         (["monitor", "--transport", "serial", "--serial-url", "/dev/nonexistent-ys3am"],
                          "cannot open serial")):
        r = subprocess.run([sys.executable, "-m", "ys3am_edge.cli", "bridge", *args], capture_output=True, text=True,
                           timeout=30)
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_bench_bridge_reports_both_figures(capsys):
    assert main(["bench", "bridge", "--targets", "50", "--load-seconds", "1", "--json"]) == 0
    import json

    r = json.loads(capsys.readouterr().out)
    assert r["acked"] == 50 and r["rtt_ms_p99"] > 0 and 0 < r["bus_load_pct"] < 100
