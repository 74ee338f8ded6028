"""Replay: the service's loop again on a field log (issue 14, items 3 and 4).

- a demo run logged losslessly replays to exactly its logged stems and targets;
- the process-replay regression: a small committed log of simulated frames replays to its committed
  reference outputs within stated tolerances (tests/data/replay/); `--update-refs` refreshes them
  when a change is meant to change them;
- `camera.source = "mcap"` plays a log through `run` like a recording, and only with the simulated
  controller (the interlock refuses a real arm for a replayed scene).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.configs import small_config
from ys3am_edge.runtime.replay import compare_refs, read_refs, replay

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "ys3am_edge.cli"]
FIXTURE = REPO / "tests" / "data" / "replay"


def _demo_log(tmp_path: Path, seconds: float = 5.0) -> Path:
    cfg = small_config(tmp_path, run='log_color = "png"', simulator="queue_size = 64")
    r = subprocess.run([*CLI, "run", "--config", str(cfg), "--duration", str(seconds), "--summary-json",
                        str(tmp_path / "s.json")], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    return Path(json.loads((tmp_path / "s.json").read_text())["fieldlog"])


@pytest.fixture(scope="module")
def demo_log(tmp_path_factory):
    return _demo_log(tmp_path_factory.mktemp("demo"))


def test_a_lossless_demo_log_replays_to_exactly_its_stems_and_targets(demo_log):
    r = replay(demo_log)
    assert r.frames > 10 and r.config_from == "the log's own"
    assert r.targets_logged > 0, "the demo run sent no targets: nothing to compare"
    assert r.differences == [] and r.identical
    assert r.targets_replayed == r.targets_matched == r.targets_logged
    assert r.detections_replayed == r.detections_logged and r.stems_ok_replayed == r.stems_ok_logged
    assert r.max_cut_point_shift_m <= 1e-6  # logged to the micrometre


def test_replay_with_another_detector_says_what_changed(demo_log, tmp_path):
    # the same detector with a higher threshold stands in for "another model": fewer detections
    import tomllib

    from ys3am_edge.config import parse_config
    from ys3am_edge.runtime.replay import config_of_log

    cfg, _ = config_of_log(demo_log)
    text = (REPO / "systemd" / "ys3am-edge.toml").read_text()  # a valid file to start from
    data = tomllib.loads(text)
    data["models"]["confidence"] = 0.9
    stricter = parse_config(data)
    r = replay(demo_log, stricter)
    assert r.config_from == "given" and r.detections_replayed < r.detections_logged
    assert r.frames_differing > 0 and any("detections" in w for d in r.differences for w in d["what"])
    assert cfg.models.detector == stricter.models.detector


def test_the_process_replay_regression_matches_its_committed_reference():
    """CI fails here on an unexplained change of detections, stems or targets on the committed log.
    When a change is meant to change them: `ys3am-edge replay tests/data/replay/sim-pool.mcap
    --refs tests/data/replay/sim-pool.refs.json --update-refs`, and say why in the commit."""
    # One reference for every CPU: the shipped int8 models have 7-bit weights, so their sums are exact
    # with VNNI and without (made on an AVX2-only AMD EPYC, 2026-12-22; docs/perception-field.md §23)
    log, refs = FIXTURE / "sim-pool.mcap", FIXTURE / "sim-pool.refs.json"
    r = replay(log)
    expected = read_refs(refs)
    assert sum(len(f["targets"]) for f in expected) > 0 and sum(len(f["stems"]) for f in expected) > 0
    diffs = compare_refs(r.outputs, expected)
    assert diffs == [], "\n".join(diffs[:20])


def test_the_regression_catches_a_changed_output():
    expected = read_refs(FIXTURE / "sim-pool.refs.json")
    moved = json.loads(json.dumps(expected))
    frame = next(f for f in moved if any(s["cut_point_m"] for s in f["stems"]))
    stem = next(s for s in frame["stems"] if s["cut_point_m"])
    stem["cut_point_m"][2] += 0.002  # 2 mm: beyond the 1 mm tolerance
    assert compare_refs(expected, expected) == []
    (diff,) = compare_refs(moved, expected)
    assert f"frame {frame['sequence']}: stem {stem['label']}: cut point" in diff


def test_update_refs_writes_what_the_replay_made(tmp_path):
    out = tmp_path / "refs.json"
    r = subprocess.run([*CLI, "replay", str(FIXTURE / "sim-pool.mcap"), "--refs", str(out), "--update-refs"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    again = subprocess.run([*CLI, "replay", str(FIXTURE / "sim-pool.mcap"), "--refs", str(out)],
                           capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "the same within the tolerances" in again.stdout


def test_a_log_plays_through_run_as_a_recording_and_never_to_a_real_arm(demo_log, tmp_path):
    cfg = small_config(tmp_path, camera=f'source = "mcap"\nrecording_path = "{demo_log}"', run='log_images = "none"',
                       name="play.toml")
    r = subprocess.run([*CLI, "run", "--config", str(cfg), "--summary-json", str(tmp_path / "s.json")],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["stopped_by"] == "end of recording" and s["frames"] > 10 and "replay source (mcap)" in s["interlock"]
    real = tmp_path / "real.toml"
    real.write_text(cfg.read_text().replace("[bridge]\n", "[bridge]\nsimulate_controller = false\n", 1))
    refused = subprocess.run([*CLI, "run", "--config", str(real)], capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "camera.source = 'mcap' is not a live camera" in refused.stderr


@pytest.mark.parametrize("case", ["missing", "not_mcap", "no_path", "bad_refs"])
def test_bad_input_to_replay_is_one_line_and_exit_2(case, tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_text("not an mcap\n")
    cfg = tmp_path / "m.toml"
    cfg.write_text('[camera]\nsource = "mcap"\n')
    args, want = {
        "missing": (["replay", str(tmp_path / "nothing.mcap")], "no such file or folder"),
        "not_mcap": (["replay", str(bad)], "not an MCAP file"),
        "no_path": (["config", "check", str(cfg)], "camera.source = 'mcap' needs camera.recording_path"),
        "bad_refs": (["replay", str(FIXTURE / "sim-pool.mcap"), "--refs", str(tmp_path / "none.json")],
                     "--refs"),
    }[case]
    r = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and want in r.stderr and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
