"""`run` error paths that used to be tracebacks (issue 11, "Why" point 6): one line, non-zero exit."""

from __future__ import annotations

import socket
import uuid
from pathlib import Path

from ys3am_edge.cli import main


def _cfg(tmp_path: Path, extra_run: str = "") -> Path:
    f = tmp_path / "c.toml"
    f.write_text(f'[camera]\nsim_pool_frames = 2\n[run]\noutput_dir = "{tmp_path / "out"}"\n{extra_run}\n'
                 f'[bridge]\ncan_channel = "err-{uuid.uuid4().hex}"\n')
    return f


def test_metrics_port_in_use_is_one_line(tmp_path, capsys):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    try:
        port = busy.getsockname()[1]
        assert main(["run", "--config", str(_cfg(tmp_path, f"metrics_port = {port}")), "--duration", "1"]) == 2
    finally:
        busy.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert f"run.metrics_port {port}: cannot listen" in err[-1] and "Traceback" not in "\n".join(err)


def test_unwritable_summary_json_keeps_the_summary_text(tmp_path, capsys):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")
    assert main(["run", "--config", str(_cfg(tmp_path)), "--duration", "1", "--summary-json",
                 str(blocker / "s.json")]) == 2
    cap = capsys.readouterr()
    assert "summary:" in cap.out  # printed first, not lost
    err = cap.err.strip().splitlines()
    assert "--summary-json" in err[-1] and "cannot write it" in err[-1] and "Traceback" not in cap.err
