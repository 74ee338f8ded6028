"""Sequences: the harvester's camera driving along the ridge over one scene.

Sequence `q` of seed `s` is one scene (spears keep their ids in every frame) seen from a camera on
the harvester moving along the ridge (world +x) at `speed_mps` with the jitter of a driving machine:
pitch and roll wobble (slow sway plus per-frame shake), height bobs, the speed and heading vary a
little. The camera is fixed on the machine: the robot base frame (x forward = world +x, y left,
z up) has its origin at the camera's nominal position, and `robot_from_camera` (the hand-eye of the
sequence) is the nominal mount. Frame `k` is at time k / fps.

Each frame's truth has the true camera pose (`camera_pose`), the true vehicle pose (`vehicle_pose`:
field_from_robot as x, y, yaw) and, separately, `odometry`: what the harvester's wheel odometry
would report, integrated from noisy increments (a scale error per sequence, noise per frame and a
slow heading drift), never corrected by the truth.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ys3am_edge.sim import scene as scn
from ys3am_edge.sim.camera import CameraPose, _rotation, d435i_color_intrinsics
from ys3am_edge.sim.render import RenderSettings, SimFrame, render_view


@dataclass(frozen=True)
class SequenceSettings:
    count: int = 60  # frames per sequence
    speed_mps: float = 0.2
    fps: float = 30.0
    pitch_deg: float = 60.0  # nominal: optical axis below horizontal, looking forward along the ridge
    height_m: float = 0.6  # nominal camera height above the ridge top
    pitch_jitter_deg: float = 1.5
    roll_jitter_deg: float = 1.5
    height_jitter_m: float = 0.01
    odo_scale_sigma: float = 0.02  # wheel slip / radius error, per sequence
    odo_step_sigma_m: float = 0.0003  # per frame
    odo_yaw_step_sigma_rad: float = float(np.radians(0.03))
    odo_yaw_bias_sigma_rad: float = float(np.radians(0.01))  # per frame, per sequence

    def __post_init__(self):
        if not 0.0 <= self.speed_mps <= 0.5:
            raise ValueError(f"speed {self.speed_mps} m/s: allowed 0 to 0.5")
        if self.count < 1:
            raise ValueError("a sequence has at least one frame")


def mount_rotation(seq: SequenceSettings) -> np.ndarray:
    """robot_from_camera of the nominal mount (robot frame axes = world axes at yaw 0)."""
    return _rotation(np.radians(seq.pitch_deg), 0.0, 0.0)


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Trajectory:
    vehicle: np.ndarray  # (N,3) true x, y, yaw
    odometry: np.ndarray  # (N,3) reported x, y, yaw (starts at the true first pose)
    poses: list  # CameraPose per frame


def trajectory(seed: int, q: int, seq: SequenceSettings) -> Trajectory:
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(q), 0x5E9]))
    n, dt = seq.count, 1.0 / seq.fps
    t = np.arange(n) * dt
    look_ahead = seq.height_m / np.tan(np.radians(seq.pitch_deg))  # where the optical axis meets the soil
    speed = seq.speed_mps * (1.0 + 0.05 * np.sin(2 * np.pi * rng.uniform(0.1, 0.4) * t + rng.uniform(0, 6.3)))
    dx = speed * dt
    x = np.concatenate([[0.0], np.cumsum(dx[:-1])])
    x = x - 0.5 * x[-1] - look_ahead  # the path's middle looks at the clusters
    yaw = np.radians(0.5) * np.sin(2 * np.pi * rng.uniform(0.05, 0.2) * t + rng.uniform(0, 6.3))
    y = rng.uniform(-0.03, 0.03) + np.concatenate([[0.0], np.cumsum(np.sin(yaw[:-1]) * dx[:-1])])
    vehicle = np.stack([x, y, yaw], axis=1)

    def sway(amp):  # slow sway at two frequencies plus per-frame shake
        f1, f2 = rng.uniform(0.5, 1.5), rng.uniform(2.0, 4.0)
        return amp * (0.6 * np.sin(2 * np.pi * f1 * t + rng.uniform(0, 6.3)) +
                      0.3 * np.sin(2 * np.pi * f2 * t + rng.uniform(0, 6.3)) + 0.1 * rng.standard_normal(n))

    pitch = np.radians(seq.pitch_deg + sway(seq.pitch_jitter_deg))
    roll = np.radians(sway(seq.roll_jitter_deg))
    height = seq.height_m + sway(seq.height_jitter_m)
    poses = []
    for k in range(n):
        rot = _rz(yaw[k]) @ _rotation(pitch[k], 0.0, roll[k])
        pos = np.array([x[k], y[k], height[k]])
        poses.append(CameraPose(rotation=rot, position=pos, pitch_rad=float(pitch[k]),
                                distance_m=float(height[k] / max(np.sin(pitch[k]), 1e-6))))
    # Odometry: the true increments in the vehicle's own frame, with a scale error, noise and drift.
    scale = 1.0 + rng.normal(0.0, seq.odo_scale_sigma)
    bias = rng.normal(0.0, seq.odo_yaw_bias_sigma_rad)
    odo = np.zeros((n, 3))
    odo[0] = vehicle[0]
    for k in range(1, n):
        d_world = vehicle[k, :2] - vehicle[k - 1, :2]
        c, s = np.cos(vehicle[k - 1, 2]), np.sin(vehicle[k - 1, 2])
        d_local = np.array([c * d_world[0] + s * d_world[1], -s * d_world[0] + c * d_world[1]])
        d_local = d_local * scale + rng.normal(0.0, seq.odo_step_sigma_m, 2)
        dyaw = vehicle[k, 2] - vehicle[k - 1, 2] + bias + rng.normal(0.0, seq.odo_yaw_step_sigma_rad)
        c, s = np.cos(odo[k - 1, 2]), np.sin(odo[k - 1, 2])
        odo[k] = odo[k - 1] + [c * d_local[0] - s * d_local[1], s * d_local[0] + c * d_local[1], dyaw]
    return Trajectory(vehicle, odo, poses)


def _r(v, nd=6):
    return [round(float(x), nd) for x in np.ravel(v)]


def cut_spears(scene: scn.Scene, spear_ids) -> scn.Scene:
    """The scene after the harvester cut these spears (1-based truth ids): each loses everything
    above its cut height (the stub below stays); the rest of the scene is unchanged."""
    ids = {int(i) - 1 for i in spear_ids}
    if not ids:
        return scene
    caps = scene.capsules
    spear_of = np.array([o.spear for o in scene.objects])[caps.obj]
    cut = np.isin(spear_of, sorted(ids))
    top = scene.cut_height
    keep = ~cut | (caps.s0 < top)
    # the capsule across the cut height is shortened to end there
    frac = np.where(cut & (caps.s0 + caps.length > top), (top - caps.s0) / np.maximum(caps.length, 1e-12), 1.0)
    b = caps.a + (caps.b - caps.a) * np.clip(frac, 0.0, 1.0)[:, None]
    new = type(caps)(caps.a[keep], b[keep], caps.r[keep], caps.obj[keep], caps.s0[keep],
                     (caps.length * np.clip(frac, 0.0, 1.0))[keep])
    return replace(scene, capsules=new)


def render_sequence_frame(seed: int, q: int, k: int, settings: RenderSettings = RenderSettings(),
                          seq: SequenceSettings = SequenceSettings(), cut=()) -> SimFrame:
    """Frame `k` of sequence `q` of `seed`: the same scene and light in every frame of the sequence,
    the sensor noise and augmentations drawn per frame. `cut`: the spears (truth ids) the harvester
    has cut before this frame (`cut_spears`); the truth still lists them, with what remains visible."""
    ss = np.random.SeedSequence([int(seed), int(q), 0x5E0])
    rng_scene, rng_light, rng_view = (np.random.default_rng(s) for s in ss.spawn(3))
    per_frame = np.random.SeedSequence([int(seed), int(q), int(k)])
    rng_sensor, rng_aug = (np.random.default_rng(s) for s in per_frame.spawn(2))
    weather = settings.weather_of(q)
    intr = d435i_color_intrinsics(settings.resolution)
    half_fov_v = float(np.arctan(min(intr.ppy, intr.height - intr.ppy) / intr.fy))
    traj = trajectory(seed, q, seq)
    scene = scn.generate_scene(rng_scene, settings.cut_height_m, "steep", rng_view, weather,
                               settings.greenhouse_prob, half_fov_v, camera_path=traj.poses,
                               thin_share=settings.thin_spear_share)
    scene = cut_spears(scene, cut)
    pose = traj.poses[k]
    frame = render_view(scene, pose, "steep", intr, weather, rng_light, rng_sensor, rng_aug, settings, seed,
                        q * seq.count + k)
    truth = frame.truth
    for sp, t in zip(scene.spears, truth["spears"]):
        t["base_w"] = _r(sp.axis[0])
        t["cut_point_w"] = _r(sp.cut_point)
        t["tip_w"] = _r(sp.axis[-1])
    v = traj.vehicle[k]
    for t in truth["spears"]:
        t["cut"] = t["id"] in {int(i) for i in cut}
    truth["view"] = "sequence"
    truth["sequence"] = {"index": q, "frame": k, "frames": seq.count, "time_s": round(k / seq.fps, 6),
                         "fps": seq.fps, "speed_mps": seq.speed_mps}
    truth["vehicle_pose"] = {"x_m": round(float(v[0]), 6), "y_m": round(float(v[1]), 6),
                             "yaw_rad": round(float(v[2]), 8),
                             "frame": "field_from_robot, the truth (world = field frame)"}
    truth["robot_from_camera"] = {"rotation": [_r(row) for row in mount_rotation(seq)],
                                  "translation_m": [0.0, 0.0, 0.0], "nominal_height_m": seq.height_m,
                                  "note": "the nominal mount (hand-eye) of this sequence; robot x forward, z up"}
    o = traj.odometry[k]
    prev = traj.odometry[k - 1] if k > 0 else traj.odometry[0]
    truth["odometry"] = {
        "x_m": round(float(o[0]), 6), "y_m": round(float(o[1]), 6), "yaw_rad": round(float(o[2]), 8),
        "increment": {"dx_m": round(float(o[0] - prev[0]), 7), "dy_m": round(float(o[1] - prev[1]), 7),
                      "dyaw_rad": round(float(o[2] - prev[2]), 9)},
        "note": "what the harvester reports (wheel odometry: scale error, noise, heading drift); NOT the truth"}
    return frame
