"""The simulated D435i color camera: intrinsics per resolution, pose over the ridge, pixel rays.

World frame of a scene: X along the ridge, Y across it, Z up, origin on the ridge top at the
middle of the spear clusters. Camera frame: REP-103 optical (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ys3am_edge.types import Intrinsics

# Typical factory calibration of a D435i RGB sensor (OV2740). 640x480 is the 4:3 crop of 1920x1080
# scaled by 4/9; 848x480 the 1280x720 mode scaled by 2/3. RealSense reports this sensor as
# inverse Brown-Conrady with all-zero coefficients, so the model is pinhole in practice.
_COLOR_PRESETS = {
    "640x480": (640, 480, 615.9, 616.1, 320.5, 243.1),
    "848x480": (848, 480, 615.9, 616.1, 427.6, 243.1),
    "1280x720": (1280, 720, 923.9, 924.2, 641.4, 364.7),
}


def d435i_color_intrinsics(resolution: str, depth_scale: float = 0.001) -> Intrinsics:
    w, h, fx, fy, ppx, ppy = _COLOR_PRESETS[resolution]
    return Intrinsics(width=w, height=h, fx=fx, fy=fy, ppx=ppx, ppy=ppy, model="inverse_brown_conrady",
                      coeffs=(0.0, 0.0, 0.0, 0.0, 0.0), depth_scale=depth_scale)


@dataclass(frozen=True)
class CameraPose:
    """Where the camera is: `rotation` maps camera-frame vectors to world, `position` in world."""

    rotation: np.ndarray  # 3x3 world_from_camera
    position: np.ndarray  # 3, metres
    pitch_rad: float  # optical axis below horizontal
    distance_m: float  # from the look-at target

    @property
    def world_from_camera(self) -> np.ndarray:
        t = np.eye(4)
        t[:3, :3] = self.rotation
        t[:3, 3] = self.position
        return t

    def to_camera(self, points_w: np.ndarray) -> np.ndarray:
        return (np.asarray(points_w) - self.position) @ self.rotation

    def plane_to_camera(self, normal_w: np.ndarray, offset_w: float) -> np.ndarray:
        """World plane n.p + d = 0 expressed in the camera frame as [a, b, c, d]."""
        n_c = self.rotation.T @ normal_w
        d_c = offset_w + float(normal_w @ self.position)
        return np.array([*n_c, d_c])


def _rotation(pitch_rad: float, yaw_rad: float, roll_rad: float) -> np.ndarray:
    """world_from_camera of an optical axis pitched down by `pitch_rad`, heading `yaw_rad`."""
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    forward = np.array([cp * np.cos(yaw_rad), cp * np.sin(yaw_rad), -sp])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    right, down = cr * right + sr * down, -sr * right + cr * down
    return np.stack([right, down, forward], axis=1)


def look_at_pose(target_w: np.ndarray, distance_m: float, pitch_rad: float, yaw_rad: float,
                 roll_rad: float) -> CameraPose:
    """A camera `distance_m` from `target_w`, its optical axis pitched down by `pitch_rad`."""
    rot = _rotation(pitch_rad, yaw_rad, roll_rad)
    position = np.asarray(target_w, float) - distance_m * rot[:, 2]
    return CameraPose(rotation=rot, position=position, pitch_rad=float(pitch_rad),
                      distance_m=float(distance_m))


VIEWS = ("steep", "low")


def steep_pose(target_w: np.ndarray, rng: np.random.Generator) -> CameraPose:
    """The arm camera over the spears: 30-80 cm from the cluster, pitched down 35-75 deg, any
    heading, +-4 deg roll."""
    return look_at_pose(target_w + np.array([0, 0, rng.uniform(-0.03, 0.05)]),
                        distance_m=rng.uniform(0.3, 0.8), pitch_rad=np.deg2rad(rng.uniform(35, 75)),
                        yaw_rad=rng.uniform(0, 2 * np.pi), roll_rad=np.deg2rad(rng.uniform(-4, 4)))


def low_pose(target_w: np.ndarray, rng: np.random.Generator, half_fov_v_rad: float) -> CameraPose:
    """The harvester's camera: 0.2-0.5 m above the ridge top, looking across the ridge (half the
    views), along it (three in ten) or obliquely, near-horizontal and pitched 10-40 deg down, the
    cluster somewhere in the picture (not necessarily on the optical axis). Where the optical axis
    rises above the horizon the sky, the greenhouse and the people in it come into view."""
    target = np.asarray(target_w, float)
    mode = rng.random()
    if mode < 0.5:  # across the ridge, from the furrow
        yaw = rng.choice([-0.5, 0.5]) * np.pi + np.deg2rad(rng.uniform(-20, 20))
        d_range = (0.35, 0.95)
    elif mode < 0.8:  # along the ridge
        yaw = rng.choice([0.0, 1.0]) * np.pi + np.deg2rad(rng.uniform(-15, 15))
        d_range = (0.35, 1.5)
    else:
        yaw = rng.uniform(0, 2 * np.pi)
        d_range = (0.35, 1.1)
    height = rng.uniform(0.2, 0.5)
    limit = half_fov_v_rad - np.deg2rad(6.0)  # keep the cluster this far inside the picture
    for _ in range(64):
        pitch = np.deg2rad(rng.uniform(10, 40))
        dist = rng.uniform(*d_range)
        depression = np.arctan2(height - target[2], dist)
        if abs(depression - pitch) < limit:
            break
    else:  # aim at the cluster from the last distance drawn
        pitch = float(np.clip(depression, np.deg2rad(10), np.deg2rad(40)))
    # The cluster need not sit in the middle across the picture either.
    yaw_view = yaw + np.deg2rad(rng.uniform(-12, 12))
    position = np.array([target[0] - dist * np.cos(yaw), target[1] - dist * np.sin(yaw), height])
    rot = _rotation(pitch, yaw_view, np.deg2rad(rng.uniform(-4, 4)))
    return CameraPose(rotation=rot, position=position, pitch_rad=float(pitch),
                      distance_m=float(np.linalg.norm(target - position)))


def pixel_rays(intr: Intrinsics) -> np.ndarray:
    """Camera-frame ray of every pixel, HxWx3 float32, scaled so its z component is 1."""
    u = (np.arange(intr.width, dtype=np.float32) - np.float32(intr.ppx)) / np.float32(intr.fx)
    v = (np.arange(intr.height, dtype=np.float32) - np.float32(intr.ppy)) / np.float32(intr.fy)
    rays = np.empty((intr.height, intr.width, 3), np.float32)
    rays[..., 0] = u[None, :]
    rays[..., 1] = v[:, None]
    rays[..., 2] = 1.0
    return rays


def project(points_c: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Pinhole projection of camera-frame points (N,3) to pixel coordinates (N,2)."""
    p = np.asarray(points_c, float)
    z = np.maximum(p[:, 2], 1e-6)
    return np.stack([p[:, 0] / z * intr.fx + intr.ppx, p[:, 1] / z * intr.fy + intr.ppy], axis=1)
