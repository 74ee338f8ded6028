"""kill -9 while the field log is being written: a real subprocess, killed, and its file read back
with recovery. What was flushed before the kill is all there; what is lost is at most the open chunk
(and what was still queued): the frames of one flush period."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader

from tests.configs import small_config
from ys3am_edge.fieldlog import LogReader, logged_frames, read_records

REPO = Path(__file__).resolve().parents[1]

CHILD = """
import sys, time
import numpy as np
sys.path.insert(0, {repo!r})
from tests.test_fieldlog_writer import log_frames
from ys3am_edge.fieldlog import FieldLog

log = FieldLog(sys.argv[1], flush_s=0.5, chunk_bytes=256 * 1024)
print("dir", log.dir, flush=True)
rng = np.random.default_rng(0)
seq = 0
while True:
    log_frames(log, [seq], rng)
    print("frame", seq, log.flushed_sequence, flush=True)
    seq += 1
    time.sleep(0.05)
"""


def test_kill_9_loses_at_most_the_open_chunk(tmp_path):
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(repo=str(REPO)))
    p = subprocess.Popen([sys.executable, str(script), str(tmp_path / "log")], stdout=subprocess.PIPE, text=True)
    submitted, flushed, folder = -1, None, None
    try:
        for line in p.stdout:
            word, *rest = line.split()
            if word == "dir":
                folder = Path(rest[0])
            elif word == "frame":
                submitted = int(rest[0])
                flushed = None if rest[1] == "None" else int(rest[1])
                if submitted >= 60 and flushed is not None:
                    break
        os.kill(p.pid, signal.SIGKILL)
    finally:
        p.kill()
        p.wait(10)
    assert flushed is not None and folder is not None
    reader = LogReader(folder)
    frames = [m.json()["sequence"] for m in reader.messages(["/frame"])]
    report = reader.reports[0]
    assert not report.finished  # no summary section: it was killed
    # everything flushed before the kill is there, in order, without holes
    assert frames == list(range(len(frames))) and frames[-1] >= flushed
    # at most the open chunk is lost: the frames of one flush period (0.5 s at ~20 fps) and the queue
    assert submitted - frames[-1] <= 15, (submitted, flushed, frames[-1])
    targets = read_records(folder, "target")
    assert [t["frame"] for t in targets][: len(frames)] == frames
    # every recovered frame has its images and scene
    got = list(logged_frames(folder))
    assert [g.sequence for g in got] == frames and all(g.color is not None and g.depth is not None for g in got)
    # mcap's own streaming reader sees the same messages before it stops at the unfinished end
    n = 0
    with open(reader.files[0], "rb") as f:
        try:
            for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                n += 1
        except Exception:  # noqa: BLE001 - it raises at the missing footer (or a cut-off record)
            pass
    assert n == report.messages


@pytest.mark.slow
def test_kill_9_of_a_real_run_leaves_a_readable_log_up_to_the_last_second(tmp_path):
    cfg = small_config(tmp_path)
    p = subprocess.Popen([sys.executable, "-m", "ys3am_edge.cli", "run", "--config", str(cfg)],
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=REPO)
    folder = None
    try:
        t_end = time.monotonic() + 120
        for line in p.stderr:
            if "field log " in line and "running (" in line:
                folder = Path(line.rsplit("field log ", 1)[1].strip().rstrip(")"))
                break
            assert time.monotonic() < t_end, "the run did not start"
        assert folder is not None
        time.sleep(10.0)
        killed_ns = time.time_ns()
        os.kill(p.pid, signal.SIGKILL)
    finally:
        p.kill()
        p.wait(10)
    reader = LogReader(folder)
    last_ns, frames = 0, 0
    for m in reader.messages(["/frame"]):
        last_ns, frames = m.log_ns, frames + 1
    assert not reader.reports[0].finished
    assert frames > 20
    # lost: at most one flush period (1 s) plus the queue; the loop keeps ~100 ms per frame here
    assert (killed_ns - last_ns) / 1e9 < 2.5, (killed_ns - last_ns) / 1e9
    seqs = [g.sequence for g in logged_frames(folder)]
    assert len(seqs) == frames and all(a < b for a, b in zip(seqs, seqs[1:]))
    assert json.loads((folder / "run.json").read_text())["version"]
