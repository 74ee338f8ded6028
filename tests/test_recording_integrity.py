"""Recordings that tell the truth (issue 11 item 5): missing, out-of-order and unplayed frames are
counted, a damaged recording is reported as such in the summary and `run` exits non-zero; nothing
played is a failure, not "errors: none"."""

from __future__ import annotations

import json
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from ys3am_edge.camera.integrity import SYNC_START_LOSS, RecordingIntegrity
from ys3am_edge.config import Config
from ys3am_edge.types import Frame, Intrinsics

CLI = [sys.executable, "-m", "ys3am_edge.cli"]


def _played(numbers, ts=None, in_file=None) -> RecordingIntegrity:
    it = RecordingIntegrity(in_file=in_file)
    for k, n in enumerate(numbers):
        t = ts[k] if ts else n * 33.3
        it.see((n, t), (n, t))
    it.ended = True
    return it


def test_an_intact_sequence_is_not_damaged():
    it = _played(range(1, 11), in_file=10)
    assert not it.damaged and it.problems() == {} and it.line().startswith("intact: 10 frames played of 10")


def test_gaps_and_disorder_are_counted():
    it = _played([1, 2, 3, 7, 8])
    assert it.gaps == 3 and it.out_of_order == 0 and it.damaged and it.problems() == {"recording_gaps": 3}
    it = _played([1, 2, 4, 3, 5, 5, 6])  # a swap and a duplicate; 3 and 5 did play: no gap
    assert it.out_of_order == 2 and it.gaps == 0 and it.damaged
    it = _played([1, 2, 3], ts=[10.0, 30.0, 20.0])  # frame numbers fine, the clock went back
    assert it.out_of_order == 1 and "1 out of order" in it.line()


def test_depth_and_color_are_checked_each_on_its_own_counter():
    it = RecordingIntegrity()
    for n in range(1, 6):  # a D435i's depth and color counters differ by an offset: fine
        it.see((n, n * 33.3), (n + 100, n * 33.3))
    assert not it.damaged
    it.see((6, 6 * 33.3), (100 + 7, 6 * 33.3))  # depth skipped one (106)
    assert it.gaps == 1 and it.damaged


def test_unplayed_frames_count_only_at_the_end_and_beyond_the_syncers_start_loss():
    it = _played(range(3, 11), in_file=10)
    assert it.unplayed == 2 == SYNC_START_LOSS and not it.damaged
    it = _played(range(3, 11), in_file=40)
    assert it.unplayed == 32 and it.damaged and it.problems() == {"recording_unplayed": 32}
    it.ended = False  # stopped early (duration, SIGTERM): the rest is not missing
    assert it.unplayed == 0 and not it.damaged


def test_nothing_played_is_damaged():
    it = _played([], in_file=5)
    assert it.damaged and it.problems()["recording_nothing_played"] == 1


# --- real librealsense recordings -------------------------------------------------------------------
INTR = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)


def _small(n: int) -> list[Frame]:
    return [Frame(np.full((48, 64, 3), 10 * k, np.uint8), np.full((48, 64), 500 + k, np.uint16), INTR, 0.0, k)
            for k in range(n)]


def _drain(src, limit: int = 100) -> int:
    from ys3am_edge.camera.base import EndOfStream

    got = 0
    for _ in range(limit):
        try:
            got += src.read() is not None
        except EndOfStream:
            return got
    raise AssertionError("the recording never ended")


@pytest.fixture()
def rs():
    return pytest.importorskip("pyrealsense2", reason="pyrealsense2 needs libusb-1.0-0 (bootstrap.sh installs it)")


def test_a_recording_with_a_gap_in_its_frame_numbers_is_damaged(rs, tmp_path):
    from ys3am_edge.camera.realsense import RecordingSource
    from ys3am_edge.camera.record import record_frames

    path = tmp_path / "gap.db3"
    record_frames(_small(12), path, numbers=[1, 2, 3, 4, 5, 6, 10, 11, 12, 13, 14, 15])
    src = RecordingSource(Config().camera, str(path))
    _drain(src)
    assert src.integrity.gaps == 3 and src.integrity.damaged and src.integrity.ended


def test_a_recording_with_frames_out_of_order_is_damaged(rs, tmp_path):
    from ys3am_edge.camera.realsense import RecordingSource
    from ys3am_edge.camera.record import record_frames

    path = tmp_path / "order.db3"
    record_frames(_small(12), path, numbers=[1, 2, 3, 4, 5, 7, 6, 8, 9, 10, 11, 12])
    src = RecordingSource(Config().camera, str(path))
    _drain(src)
    assert src.integrity.out_of_order >= 1 and src.integrity.damaged


def test_an_intact_recording_is_not_damaged(rs, tmp_path):
    from ys3am_edge.camera.integrity import db3_contents
    from ys3am_edge.camera.realsense import RecordingSource
    from ys3am_edge.camera.record import record_frames

    path = tmp_path / "ok.db3"
    written = record_frames(_small(12), path)
    if db3_contents(path)[0] != written:
        pytest.skip("librealsense's recorder dropped frames while writing (a loaded machine)")
    # librealsense's syncer drops the first frame pairs at playback start, more of them on a loaded
    # machine (3 seen once in CI): an intact file plays within SYNC_START_LOSS in one of three tries,
    # while a damaged one (gaps, reordering, a bad file) is damaged in every try.
    lines = []
    for _ in range(3):
        src = RecordingSource(Config().camera, str(path))
        try:
            played = _drain(src)
        finally:
            src.close()
        it = src.integrity
        assert (it.in_file, it.file_problem, it.gaps, it.out_of_order) == (12, "", 0, 0), it.line()
        assert played == it.played
        lines.append(it.line())
        if it.played >= 12 - SYNC_START_LOSS and not it.damaged:
            break
    else:
        raise AssertionError("an intact recording played as damaged three times: " + " | ".join(lines))


def _run_config(tmp_path: Path, recording: Path) -> Path:
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[camera]\nsource = "recording"\nrecording_path = "{recording}"\n'
                   f'[run]\noutput_dir = "{tmp_path / "out"}"\n'
                   f'[bridge]\nsimulate_controller = true\ncan_channel = "rec-{uuid.uuid4().hex}"\n')
    return cfg


@pytest.fixture(scope="module")
def field_recording(tmp_path_factory, frames):
    """40 frames of the simulated field (640x480) as a .db3, and its bytes."""
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 needs libusb-1.0-0 (bootstrap.sh installs it)")
    from ys3am_edge.camera.record import record_frames

    path = tmp_path_factory.mktemp("field") / "field.db3"
    record_frames([Frame(f.color, f.depth, f.intrinsics, 0.0, k) for k, f in
                   enumerate(frames[k % len(frames)] for k in range(40))], path)
    return path.read_bytes()


def test_run_reports_a_corrupted_recording_as_damaged_and_exits_1(field_recording, tmp_path):
    data = bytearray(field_recording)
    mid = len(data) // 2
    data[mid:mid + 4000] = np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8).tobytes()
    rec = tmp_path / "corrupt.db3"
    rec.write_bytes(bytes(data))
    summary = tmp_path / "s.json"
    r = subprocess.run([*CLI, "run", "--config", str(_run_config(tmp_path, rec)), "--summary-json", str(summary)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr[-2000:]
    s = json.loads(summary.read_text())
    assert s["recording"]["damaged"] and s["recording"]["played"] < 40 and s["recording"]["in_file"] in (None, 40)
    assert any(k.startswith("recording_") for k in s["errors"]) and "errors: none" not in r.stdout
    assert any("DAMAGED" in ln for ln in r.stderr.splitlines()) and "Traceback" not in r.stderr


def test_run_refuses_a_truncated_recording_in_one_line(field_recording, tmp_path):
    rec = tmp_path / "truncated.db3"
    rec.write_bytes(field_recording[: len(field_recording) * 6 // 10])
    r = subprocess.run([*CLI, "run", "--config", str(_run_config(tmp_path, rec))], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert str(rec) in last and "damaged" in last and "cannot play it" in last


def test_run_with_a_recording_that_plays_nothing_exits_1(rs, tmp_path):
    from ys3am_edge.camera.record import record_frames

    rec = tmp_path / "one.db3"
    record_frames(_small(1), rec)  # librealsense's syncer usually never releases a lone first pair
    summary = tmp_path / "s.json"
    r = subprocess.run([*CLI, "run", "--config", str(_run_config(tmp_path, rec)), "--summary-json", str(summary)],
                       capture_output=True, text=True, timeout=300)
    s = json.loads(summary.read_text())
    if s["recording"]["played"] == 1:  # on some runs it does: then the run is a success, and says so
        assert r.returncode == 0 and s["frames"] == 1 and "recording_nothing_played" not in s["errors"]
        return
    assert r.returncode == 1, r.stderr[-2000:]
    assert s["frames"] == 0 and s["recording"]["played"] == 0 and s["errors"]["recording_nothing_played"] == 1
