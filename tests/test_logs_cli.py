"""`ys3am-edge logs summary|plot|export` on a log the real loop wrote (shipped models, the controller
simulator), on a recovered unfinished log, and on files that are no log (one line, exit 2)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import uuid
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware_bridge.client import ClientSettings, ControllerClient
from firmware_bridge.simulator import ControllerSimulator, SimulatorSettings
from firmware_bridge.transport import LinkSettings, open_link
from tests.test_runtime_loop import CFG, ListSource, make_loop, run_to_end
from ys3am_edge.cli import main
from ys3am_edge.fieldlog import FieldLog, logged_frames, read_records
from ys3am_edge.runtime.perception import Perception
from ys3am_edge.types import Frame, Intrinsics

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def loop_log(frames, tmp_path_factory):
    """A field log of the harvest loop over the six simulated frames, with what the controller took."""
    perception = Perception.from_config(CFG.models)
    ls = LinkSettings(channel=f"logs-{uuid.uuid4().hex}")
    sim = ControllerSimulator(open_link(ls), SimulatorSettings(cycle_time_s=0.01, queue_size=64)).start()
    client = ControllerClient(open_link(ls), ClientSettings()).start()
    assert client.wait_link_up(2.0)
    log = FieldLog(tmp_path_factory.mktemp("loop-log"))
    log.record("event", kind="link_up", detail="controller status idle")
    try:
        loop = make_loop(ListSource([Frame(f.color, f.depth, f.intrinsics, 0.0, k) for k, f in enumerate(frames)]),
                         perception, client, log)
        run_to_end(loop)
        loop.close()
        accepted = len(sim.accepted)
    finally:
        client.close()
        sim.close()
        log.close(timeout=10)
    return log.dir, accepted


def cli(argv, capsys) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_summary_says_what_the_run_did(loop_log, capsys):
    folder, accepted = loop_log
    code, out, err = cli(["logs", "summary", str(folder), "--json"], capsys)
    assert code == 0, err
    s = json.loads(out)
    assert s["frames"] == 6 and s["frames_with_images"] == 6 and s["files"][0]["complete"]
    assert s["latency_ms"]["p99"] >= s["latency_ms"]["p50"] > 0
    assert set(s["stage_ms"]) >= {"detect", "segment", "geometry", "select"}
    assert s["targets"]["by_outcome"].get("acked", 0) == accepted > 0
    assert sum(s["targets"]["by_outcome"].values()) == s["targets"]["total"]
    assert s["link_events"] == {"link_up": 1} and s["errors"] == {}
    assert s["messages"]["/camera/color"] == 6 and s["mb_per_min"] > 0
    code, text, _ = cli(["logs", "summary", str(folder)], capsys)
    assert code == 0 and "frames 6" in text and f"acked {accepted}" in text and "errors: none" in text


def test_summary_of_a_log_cut_short_says_it_was_recovered(loop_log, tmp_path, capsys):
    folder, _ = loop_log
    src = next(folder.glob("*.mcap"))
    cut = tmp_path / "cut.mcap"
    data = src.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])  # as a power cut leaves it: no summary, a record cut off
    code, out, err = cli(["logs", "summary", str(cut), "--json"], capsys)
    assert code == 0, err
    s = json.loads(out)
    assert not s["files"][0]["complete"] and "cut off" in s["files"][0]["problem"]
    assert 0 < s["frames"] < 6


@pytest.mark.parametrize("make, needle", [
    (lambda p: p / "missing", "no such file or folder"),
    (lambda p: (p / "notes.txt").write_text("hello") and p / "notes.txt", "not an MCAP file"),
    (lambda p: (p / "x.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\xff" * 40) and p / "x.mcap", "cut off"),
    (lambda p: (p / "empty").mkdir() or p / "empty", "no field log here"),
    (lambda p: (p / "old").mkdir() or (p / "old" / "records-0000.jsonl").write_text("{}\n") and p / "old",
     "old JSON-lines log"),
])
def test_a_file_that_is_no_log_is_one_line_and_exit_2(tmp_path, capsys, make, needle):
    path = make(tmp_path)
    for action in (["summary"], ["plot", "--out", str(tmp_path / "p")], ["export", "--frames", "0:5", "--out",
                                                                         str(tmp_path / "e")]):
        code, out, err = cli(["logs", action[0], str(path), *action[1:]], capsys)
        if needle == "cut off" and action[0] == "summary":
            assert code == 0 and "UNFINISHED" in out  # a header and nothing else: read as far as it goes
            continue
        assert code == 2, (action, out, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        if needle != "cut off":
            assert needle in err, err


def test_no_traceback_from_the_command_line_either(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap at all")
    r = subprocess.run([sys.executable, "-m", "ys3am_edge.cli", "logs", "summary", str(bad)], capture_output=True,
                       text=True, timeout=60, cwd=REPO)
    assert r.returncode == 2 and r.stderr.strip() == f"ys3am-edge: error: {bad}: not an MCAP file (no MCAP magic " \
                                                     "at its start)"


def test_plot_writes_the_four_pictures(loop_log, tmp_path, capsys):
    folder, _ = loop_log
    code, out, err = cli(["logs", "plot", str(folder), "--out", str(tmp_path / "plots")], capsys)
    assert code == 0, err
    names = sorted(Path(line).name for line in out.split())
    assert names == ["map.png", "stages.png", "targets.png", "timing.png"]
    for n in names:
        img = cv2.imread(str(tmp_path / "plots" / n))
        assert img is not None and img.shape[1] >= 700 and img.shape[0] >= 300
        assert (img < 128).mean() > 0.005  # axes, text and lines drawn, not a blank page


def test_export_then_process_gives_the_logged_stems_exactly(loop_log, tmp_path, capsys):
    folder, _ = loop_log
    out_dir = tmp_path / "exp"
    code, out, err = cli(["logs", "export", str(folder), "--frames", "1:4", "--out", str(out_dir), "--json"], capsys)
    assert code == 0, err
    done = json.loads(out)
    assert [d["sequence"] for d in done] == [1, 2, 3]
    logged = {g.sequence: g for g in logged_frames(folder, range(1, 4))}
    for d in done:
        f = d["files"]
        depth = cv2.imread(f["depth"], cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and np.array_equal(depth, logged[d["sequence"]].depth)
        assert Intrinsics.load_json(f["intrinsics"]) == logged[d["sequence"]].intrinsics
        pic = cv2.imread(f["depth_color"])
        assert pic.ndim == 3 and pic.shape[0] > depth.shape[0]  # the scale bar below
        assert Path(f["color"]).read_bytes()[:2] == b"\xff\xd8"  # the logged JPEG as it was
        code, out, err = cli(["process", "--color", f["color"], "--depth", f["depth"], "--intrinsics",
                              f["intrinsics"], "--labels", f["labels"], "--json"], capsys)
        assert code == 0, err
        got = json.loads(out)
        want = [{k: v for k, v in s.items() if k not in ("instance", "reason")} for s in logged[d["sequence"]].stems]
        for s in want:
            for sec in s.get("sections", []):
                sec.pop("axis", None)
        assert got["stems"] == [s for s in want if s["status"] != "no_model"]
        assert got["soil_plane"] == pytest.approx(logged[d["sequence"]].record["soil_plane"], abs=1e-6)


def test_export_frames_spec_errors_are_one_line(loop_log, tmp_path, capsys):
    folder, _ = loop_log
    for spec, needle in (("x:y", "expected a:b"), ("5:2", "empty"), ("100:200", "no logged frame with images")):
        code, _, err = cli(["logs", "export", str(folder), "--frames", spec, "--out", str(tmp_path / "e")], capsys)
        assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, err


def test_read_records_keep_the_old_record_shape(loop_log):
    folder, _ = loop_log
    recs = read_records(folder)
    assert {r["topic"] for r in recs} >= {"frame", "target", "event"}
    assert all("t" in r and "wall" in r for r in recs)
    assert time.time() - recs[0]["wall"] < 3600
