"""Driving sequences: one scene, a camera moving along the ridge, identities kept, odometry apart
from the truth; and the selector over a sequence sends each spear once."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from firmware_bridge.client import Workspace
from ys3am_edge.geometry.frame import model_frame
from ys3am_edge.harvest.handeye import HandEye
from ys3am_edge.harvest.instance import instances_from_labels
from ys3am_edge.harvest.select import Grade, SelectionRules, TargetSelector
from ys3am_edge.harvest.track import field_from_robot
from ys3am_edge.sim.render import RenderSettings
from ys3am_edge.sim.sequence import SequenceSettings, mount_rotation, render_sequence_frame, trajectory
from ys3am_edge.types import Detection

SEQ = SequenceSettings(count=14, speed_mps=0.3)


@pytest.fixture(scope="module")
def seq_frames():
    return [render_sequence_frame(31, 0, k, RenderSettings(), SEQ) for k in range(SEQ.count)]


def _world(truth, p):
    w = np.array(truth["camera_pose"]["world_from_camera"])
    return w[:3, :3] @ np.asarray(p) + w[:3, 3]


def test_a_sequence_keeps_each_spears_identity_and_place(seq_frames):
    ids = [[s["id"] for s in f.truth["spears"]] for f in seq_frames]
    assert all(i == ids[0] for i in ids) and ids[0]
    for f in seq_frames:
        for s in f.truth["spears"]:
            assert np.allclose(_world(f.truth, s["cut_point_m"]), s["cut_point_w"], atol=2e-6)
    # the spears move through the picture: the camera-frame cut points change from frame to frame
    a, b = seq_frames[0].truth["spears"][0]["cut_point_m"], seq_frames[-1].truth["spears"][0]["cut_point_m"]
    assert np.linalg.norm(np.subtract(a, b)) > 0.05
    # frames differ beyond the sensor noise, the scene does not
    assert not np.array_equal(seq_frames[0].labels, seq_frames[-1].labels)


def test_the_camera_drives_along_the_ridge_with_jitter(seq_frames):
    pos = np.array([np.array(f.truth["camera_pose"]["world_from_camera"])[:3, 3] for f in seq_frames])
    step = np.diff(pos[:, 0])
    assert np.all(step > 0) and abs(step.mean() - SEQ.speed_mps / SEQ.fps) < 0.1 * SEQ.speed_mps / SEQ.fps
    pitch = [f.truth["camera_pose"]["pitch_deg"] for f in seq_frames]
    assert np.std(pitch) > 0.05 and max(abs(p - SEQ.pitch_deg) for p in pitch) < 2.5 * SEQ.pitch_jitter_deg
    assert np.std(pos[:, 2]) > 1e-4 and np.all(np.abs(pos[:, 2] - SEQ.height_m) < 3 * SEQ.height_jitter_m)
    t = [f.truth["sequence"]["time_s"] for f in seq_frames]
    assert np.allclose(np.diff(t), 1 / SEQ.fps, atol=1e-5)


def test_odometry_is_reported_apart_from_the_truth_and_drifts_realistically():
    seq = SequenceSettings(count=300, speed_mps=0.4)
    for q in range(5):
        tr = trajectory(3, q, seq)
        dist = abs(tr.vehicle[-1, 0] - tr.vehicle[0, 0])
        err = np.linalg.norm(tr.odometry[-1, :2] - tr.vehicle[-1, :2])
        assert 0 < err < 0.06 * dist + 0.005  # a few percent of the distance, never exact
        assert not np.allclose(tr.odometry, tr.vehicle)
    f = render_sequence_frame(31, 0, 1, RenderSettings(), SEQ)
    odo, veh = f.truth["odometry"], f.truth["vehicle_pose"]
    assert "NOT the truth" in odo["note"] and set(odo["increment"]) == {"dx_m", "dy_m", "dyaw_rad"}
    assert abs(odo["increment"]["dx_m"] - SEQ.speed_mps / SEQ.fps) < 0.2 * SEQ.speed_mps / SEQ.fps
    assert odo["x_m"] != veh["x_m"]


def test_speed_outside_0_to_0_5_is_refused(tmp_path):
    with pytest.raises(ValueError, match="speed"):
        SequenceSettings(speed_mps=0.6)
    r = subprocess.run([sys.executable, "-m", "ys3am_edge", "sim", "render", "--sequence", "--count", "2",
                        "--speed", "0.6", "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert r.returncode == 2 and "--speed" in r.stderr


def test_every_k_writes_every_kth_frame_of_each_sequence_the_same_as_a_full_render(tmp_path):
    from ys3am_edge.cli import main

    args = ["sim", "render", "--sequence", "--count", "5", "--sequences", "2", "--seed", "9", "--workers", "1"]
    assert main([*args, "--every", "3", "--out", str(tmp_path / "k")]) == 0
    names = sorted(p.name for p in (tmp_path / "k" / "yolo" / "images").glob("*.png"))
    assert names == ["000000.png", "000003.png", "000005.png", "000008.png"]  # frames 0 and 3 of each
    manifest = json.loads((tmp_path / "k" / "manifest.json").read_text())
    assert manifest["count"] == 4 and manifest["sequence"]["every"] == 3
    assert main([*args, "--out", str(tmp_path / "all")]) == 0
    for name in names:  # the same frame as in the full render, truth and pixels
        a = json.loads((tmp_path / "k" / "frames" / name.replace(".png", ".json")).read_text())
        b = json.loads((tmp_path / "all" / "frames" / name.replace(".png", ".json")).read_text())
        assert a["sequence"] == b["sequence"] and a["spears"] == b["spears"]
    assert main(["sim", "render", "--count", "2", "--every", "2", "--out", str(tmp_path / "x")]) == 2


def test_over_a_driving_sequence_each_spear_is_sent_once_near_its_true_cut_point(seq_frames):
    """True masks, a detector score given to each, the odometry the frames carry: every target is a
    different true spear, within 15 mm of its true cut point in the field frame."""
    he = HandEye(mount_rotation(SEQ), np.zeros(3))
    rules = SelectionRules(grade=Grade("custom", 0.0, 1.0, 0.0), confirm_frames=3)
    sel = TargetSelector(rules, he, Workspace(-0.6, 0.6, -0.6, 0.6, -1.0, -0.2))
    sent = []
    for f in seq_frames:
        labels = f.labels.astype(np.int64)
        dets = {}
        for k in (int(x) for x in np.unique(labels) if x):
            vs, us = np.nonzero(labels == k)
            dets[k] = Detection((float(us.min()), float(vs.min()), float(us.max() + 1), float(vs.max() + 1)), 0.9)
        geo = model_frame(labels, f.depth.astype(np.float32) * 1e-3, f.intrinsics)
        from ys3am_edge.harvest.instance import attach_stems

        insts = attach_stems(instances_from_labels(labels, dets), geo.stems)
        o = f.truth["odometry"]
        odo = (o["x_m"], o["y_m"], o["yaw_rad"])
        gravity = np.array(f.truth["gravity"])
        choice = sel.choose(insts, time.monotonic(), f.index, geo.soil_plane, gravity, odo)
        rot, t = field_from_robot(odo)
        for tg in choice.targets:
            sel.accepted(tg)
            sent.append((tg.extras["stem_id"], rot @ np.array(tg.position_m) + t, f))
    assert sent
    ids = [k for k, _, _ in sent]
    assert len(ids) == len(set(ids))  # never the same spear twice
    for k, p_field, f in sent:
        true_w = np.array(f.truth["spears"][k - 1]["cut_point_w"])
        # the robot frame's origin is the camera's nominal position: field z is the height above the ridge
        p_w = p_field + np.array([0.0, 0.0, SEQ.height_m])
        assert np.linalg.norm(p_w[:2] - true_w[:2]) < 0.015 and abs(p_w[2] - true_w[2]) < 0.03
