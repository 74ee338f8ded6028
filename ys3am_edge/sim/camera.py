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


def look_at_pose(target_w: np.ndarray, distance_m: float, pitch_rad: float, yaw_rad: float,
                 roll_rad: float) -> CameraPose:
    """A camera `distance_m` from `target_w`, its optical axis pitched down by `pitch_rad`."""
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    forward = np.array([cp * np.cos(yaw_rad), cp * np.sin(yaw_rad), -sp])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    right, down = cr * right + sr * down, -sr * right + cr * down
    rot = np.stack([right, down, forward], axis=1)
    position = np.asarray(target_w, float) - distance_m * forward
    return CameraPose(rotation=rot, position=position, pitch_rad=float(pitch_rad),
                      distance_m=float(distance_m))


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
