"""The main job as systemd runs it: READY/WATCHDOG/STATUS on a fake NOTIFY_SOCKET, a clean SIGTERM stop,
the summary JSON, one-line errors for a bad config or a corrupt model, doctor, metrics, and the unit
files checked with systemd-analyze."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from tests.configs import small_config

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "ys3am_edge.cli"]


def test_run_writes_the_summary_json(tmp_path):
    summary = tmp_path / "s.json"
    r = subprocess.run([*CLI, "run", "--config", str(small_config(tmp_path)), "--duration", "4", "--summary-json",
                        str(summary)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(summary.read_text())
    for key in ("frames", "frames_skipped", "fps", "latency_ms", "stage_ms", "stems", "targets_sent",
                "targets_acked", "targets_rejected", "errors"):
        assert key in s
    assert s["frames"] > 5 and s["fps"] > 1 and s["latency_ms"]["p99"] >= s["latency_ms"]["p50"] > 0
    assert set(s["stage_ms"]) == {"detect", "segment", "geometry", "select", "send"}
    assert s["targets_acked"] > 0 and s["stopped_by"] == "duration"
    assert "summary:" in r.stdout
    assert Path(s["fieldlog"], "run.json").exists()


@pytest.mark.parametrize("text, needle", [("[camera]\nsource = 'webcam'\n", "camera.source"),
                                          ("[hand_eye]\nroll_deg = 'x'\n", "hand_eye.roll_deg"),
                                          ("[bridge.workspace]\nx_min_m = 1.0\nx_max_m = 0.5\n", "x_min")])
def test_bad_config_is_one_line_and_exit_2(tmp_path, text, needle):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    r = subprocess.run([*CLI, "run", "--config", str(f), "--duration", "1"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr


def test_corrupt_model_is_one_line_and_exit_2(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    for name in ("ys3am-lite0-320-int8.onnx", "ys3am-lite0-320-int8.json"):
        shutil.copy(REPO / "models" / name, models / name)
    data = bytearray((models / "ys3am-lite0-320-int8.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (models / "ys3am-lite0-320-int8.onnx").write_bytes(bytes(data))
    cfg = small_config(tmp_path, f'[models]\ndetector = "{models / "ys3am-lite0-320-int8.onnx"}"\n')
    r = subprocess.run([*CLI, "run", "--config", str(cfg), "--duration", "1"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert "ys3am-lite0-320-int8.onnx" in last and "sha256" in last


def test_notify_ready_watchdog_status_and_a_clean_sigterm_stop(tmp_path):
    """What a stop must do, in order: STOPPING=1, heartbeat `stopping`, STOP to the controller, the
    summary, exit 0. How fast is not asserted here (a shared VM's scheduler is not the code under
    test); the process must end, and `p.wait`'s limit only keeps a hang from blocking the suite."""
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.settimeout(0.2)
    port = _free_port()
    env = {**os.environ, "NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "2000000"}
    cfg = small_config(tmp_path, "")
    cfg.write_text(cfg.read_text().replace("status_interval_s = 0.2",
                                           f"status_interval_s = 0.2\nmetrics_port = {port}"))
    p = subprocess.Popen([*CLI, "run", "--config", str(cfg), "--summary-json", str(tmp_path / "s.json")], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got: list[str] = []
    t_ready = None
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                msg = sock.recv(4096).decode()
            except TimeoutError:
                if p.poll() is not None:
                    break
                continue
            got.append(msg)
            if "READY=1" in msg and t_ready is None:
                t_ready = time.monotonic()
            if t_ready and sum("WATCHDOG=1" in m for m in got) >= 2 and any(m.startswith("STATUS=") and "fps" in m
                                                                           for m in got):
                break
        assert t_ready is not None, (got, p.stderr.read() if p.poll() is not None else "")
        metrics = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2).read().decode()
        assert "ys3am_frames_total" in metrics and "ys3am_link_up 1" in metrics
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=60)
        while True:  # what it said while stopping
            try:
                got.append(sock.recv(4096).decode())
            except TimeoutError:
                break
    finally:
        if p.poll() is None:
            p.kill()
        sock.close()
    assert rc == 0, rc
    assert any("STOPPING=1" in m for m in got)
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["stopped_by"] == "SIGTERM"
    # the controller was told: the last host heartbeats on the bus (field log) say "stopping"
    from firmware_bridge.protocol import HOST_HEARTBEAT, STOP_RESUME, WireFrame, decode
    from ys3am_edge.fieldlog import read_records

    sent = [(r["t"], decode(WireFrame(r["id"], bytes.fromhex(r["data"]))).message)
            for r in read_records(s["fieldlog"], "bus")
            if r["dir"] == "tx" and r["id"] in (HOST_HEARTBEAT, STOP_RESUME)]
    beats = [m.host_state for _, m in sent if hasattr(m, "host_state")]
    assert beats[0] == "ok" and beats[-1] == "stopping"
    # and then it told the controller to stop: a STOP after the first "stopping" heartbeat
    first_stopping = min(t for t, m in sent if getattr(m, "host_state", None) == "stopping")
    assert [m.command for t, m in sent if hasattr(m, "command") and t >= first_stopping] == ["stop"]
    # models are loaded before READY: nothing but status lines precede it
    first_ready = next(i for i, m in enumerate(got) if "READY=1" in m)
    assert all(m.startswith("STATUS=") for m in got[:first_ready])
    assert not any("WATCHDOG=1" in m for m in got[:first_ready])


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_doctor_passes_on_the_embedded_default_and_fails_on_a_missing_device(tmp_path):
    r = subprocess.run([*CLI, "doctor"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "9/9 checks passed" in r.stdout, r.stdout
    assert "[ok  ] safety interlock: synthetic source (sim) -> simulated controller" in r.stdout
    cfg = tmp_path / "h.toml"  # the harvester's shape (live camera, real controller) with nothing plugged in
    cfg.write_text('[camera]\nsource = "realsense"\nserial = "000000000000"\n'
                   '[bridge]\nsimulate_controller = false\ntransport = "serial"\n'
                   'serial_url = "/dev/ys3am-nonexistent"\n')
    r = subprocess.run([*CLI, "doctor", "--config", str(cfg)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    lines = r.stdout.splitlines()
    assert any(ln.startswith("[FAIL] camera") for ln in lines)
    assert any(ln.startswith("[FAIL] controller link") and "/dev/ys3am-nonexistent" in ln for ln in lines)
    assert any(ln.startswith("[ok  ] safety interlock: live source (realsense) -> real controller") for ln in lines)
    assert any(ln.startswith("[FAIL] hand-eye: [hand_eye] is the uncalibrated placeholder") for ln in lines)
    assert "6/9 checks passed" in r.stdout
    rec = tmp_path / "r.toml"
    rec.write_text('[camera]\nsource = "recording"\nrecording_path = "/nonexistent.db3"\n')
    r = subprocess.run([*CLI, "doctor", "--config", str(rec)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and any(ln.startswith("[FAIL] camera: recording /nonexistent.db3")
                                     for ln in r.stdout.splitlines())


def test_harvester_config_is_valid():
    from ys3am_edge.config import load_config

    cfg = load_config(REPO / "systemd" / "harvester.toml")
    assert cfg.camera.source == "realsense" and not cfg.bridge.simulate_controller


SYSTEMD = shutil.which("systemd-analyze")


def _unit_for_here(tmp_path: Path) -> Path:
    text = (REPO / "systemd" / "ys3am-edge.service").read_text()
    exe = Path(sys.executable).parent / "ys3am-edge"
    unit = tmp_path / "ys3am-edge.service"
    unit.write_text(text.replace("/opt/ys3am-edge/.venv/bin/ys3am-edge", str(exe))
                    .replace("/opt/ys3am-edge", str(REPO)))
    return unit


@pytest.mark.skipif(SYSTEMD is None, reason="systemd-analyze not installed (apt install systemd)")
def test_unit_verifies(tmp_path):
    unit = _unit_for_here(tmp_path)
    r = subprocess.run([SYSTEMD, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


@pytest.mark.skipif(SYSTEMD is None, reason="systemd-analyze not installed (apt install systemd)")
def test_unit_security_exposure_is_low(tmp_path):
    unit = _unit_for_here(tmp_path)
    r = subprocess.run([SYSTEMD, "security", "--offline=yes", str(unit)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if "Overall exposure level" in ln)
    exposure = float(line.split(":")[1].split()[0])
    assert exposure <= 1.6, line  # 1.8 before issue 11 (PrivateMounts=yes since)
    for directive in ("NoNewPrivileges=", "ProtectSystem=", "PrivateTmp=", "RestrictAddressFamilies=~AF_PACKET",
                      "PrivateMounts="):
        row = next(ln for ln in r.stdout.splitlines() if ln.lstrip("✓✗ ").startswith(directive))
        assert row.lstrip().startswith("✓"), row


def test_install_script_places_every_file(tmp_path):
    root = tmp_path / "root"
    r = subprocess.run(["bash", str(REPO / "systemd" / "install.sh"), "--root", str(root), "--prefix",
                        "/opt/ys3am-edge"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    for f in ("etc/systemd/system/ys3am-edge.service", "etc/udev/rules.d/99-ys3am-edge.rules",
              "etc/systemd/network/80-ys3am-can.network", "etc/ys3am-edge/ys3am-edge.toml",
              "opt/ys3am-edge/ys3am_edge/cli.py", "opt/ys3am-edge/models/ys3am-lite0-320-int8.onnx"):
        assert (root / f).exists(), f
    assert not (root / "opt/ys3am-edge/.venv").exists()
    unit = (root / "etc/systemd/system/ys3am-edge.service").read_text()
    assert "ExecStart=/opt/ys3am-edge/.venv/bin/ys3am-edge run --config /etc/ys3am-edge/ys3am-edge.toml" in unit


def test_recording_with_a_real_controller_is_refused(tmp_path):
    rec = tmp_path / "r.db3"
    rec.write_bytes(b"x")
    f = tmp_path / "c.toml"
    f.write_text(f'[camera]\nsource = "recording"\nrecording_path = "{rec}"\n[bridge]\nsimulate_controller = false\n')
    r = subprocess.run([*CLI, "run", "--config", str(f), "--duration", "1"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "safety interlock" in r.stderr and "not a live camera" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_estop_latch_survives_and_bridge_resume_clears_it(tmp_path):
    from ys3am_edge.runtime.estop import Estop

    cfg = small_config(tmp_path)
    latch = Estop(tmp_path / "out" / "estop.latched")
    assert not latch.latched
    latch.seen("controller reports e-stop")
    assert Estop(latch.path).latched  # what a restart sees
    r = subprocess.run([*CLI, "bridge", "resume", "--config", str(cfg)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "e-stop latch cleared" in r.stdout and "controller reports e-stop" in r.stdout
    assert not latch.path.exists() and latch.poll() and not latch.latched
    r = subprocess.run([*CLI, "bridge", "resume", "--config", str(cfg)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "no e-stop latched" in r.stdout


def test_a_latched_estop_holds_targets_back_after_a_restart(tmp_path):
    cfg = small_config(tmp_path)
    (tmp_path / "out").mkdir(exist_ok=True)
    (tmp_path / "out" / "estop.latched").write_text("earlier e-stop\n")
    summary = tmp_path / "s.json"
    r = subprocess.run([*CLI, "run", "--config", str(cfg), "--duration", "3", "--summary-json", str(summary)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(summary.read_text())
    assert s["targets_sent"] == 0 and s["targets_held_back"] > 0
    assert "e-stop latched before this start" in r.stderr
