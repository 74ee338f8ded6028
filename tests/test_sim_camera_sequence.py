"""The simulated camera in sequence mode: a driving machine, with the odometry it reports."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np

from tests.configs import POOL_FRAMES, small_config
from ys3am_edge.camera.simulated import SimulatedSource, render_pool
from ys3am_edge.config import Config
from ys3am_edge.fieldlog.reader import logged_frames


def test_sequence_frames_move_along_the_ridge_and_carry_odometry():
    cfg = Config()
    cfg = replace(cfg, camera=replace(cfg.camera, sim_mode="sequence", sim_speed_mps=0.3))
    pool = render_pool(cfg, 4, workers=1)
    src = SimulatedSource(cfg, pool=pool)
    src._open()
    frames = [src._read_raw(1.0) for _ in range(3)]
    odo = [f.odometry for f in frames]
    assert all(o is not None for o in odo)
    xs = [o[0] for o in odo]
    assert xs[-1] > xs[0]  # the machine drives forward
    # truth x (the true pose) moves at about the configured speed per frame at 30 fps
    true_x = [p[4]["vehicle_pose"]["x_m"] for p in pool]
    step = np.diff(true_x).mean()
    assert 0.5 * 0.3 / 30 < step < 1.5 * 0.3 / 30  # the configured speed at 30 fps
    # every frame of one sequence shows the same spears (same identities)
    ids = [sorted(s["id"] for s in p[4]["spears"]) for p in pool]
    assert all(i == ids[0] for i in ids)


def test_pool_mode_frames_carry_no_odometry():
    cfg = Config()
    src = SimulatedSource(cfg, pool=render_pool(cfg, 1, workers=1))
    src._open()
    assert src._read_raw(1.0).odometry is None


def test_run_on_a_driving_sequence_sends_each_spear_once(tmp_path):
    """Served in a loop, the sequence comes round again with its odometry: nothing already sent is
    sent a second time."""
    cfg = small_config(tmp_path, camera='sim_mode = "sequence"')
    cfg.write_text(cfg.read_text().replace(f"sim_pool_frames = {POOL_FRAMES}", "sim_pool_frames = 12"))
    out = tmp_path / "s.json"
    r = subprocess.run([sys.executable, "-m", "ys3am_edge", "run", "--config", str(cfg), "--duration", "6",
                        "--summary-json", str(out)], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(out.read_text())
    assert s["frames"] > 12  # the 12-frame sequence came round at least once more
    assert s["targets_acked"] > 0
    assert s["rejections"].get("already_sent", 0) > 0  # seen again after the loop came round: not resent
    acked_tracks = []
    for lf in logged_frames(s["fieldlog"], images=False):
        track_of = {t["target_id"]: t["track_id"] for t in lf.record["targets"]}
        acked_tracks += [track_of[t["target_id"]] for t in lf.targets if t["status"] == "acked"]
    assert len(acked_tracks) == s["targets_acked"]
    assert len(set(acked_tracks)) == len(acked_tracks)  # no tracked spear cut twice
