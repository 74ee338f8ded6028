"""camera_color_optical_frame -> robot base frame, from the hand-eye calibration in config."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ys3am_edge.errors import UserError


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@dataclass(frozen=True)
class HandEye:
    """p_robot = rotation @ p_camera + translation."""

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self):
        r, t = np.asarray(self.rotation, float), np.asarray(self.translation, float)
        if r.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(r)) and np.all(np.isfinite(t))):
            raise UserError("hand_eye: rotation must be a finite 3x3 matrix and translation a finite 3-vector")
        if np.abs(r @ r.T - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(r) - 1.0) > 1e-6:
            raise UserError("hand_eye: rotation is not a proper rotation (R R^T = I, det R = +1)")

    @classmethod
    def from_config(cls, h) -> HandEye:
        """Extrinsic roll (x), then pitch (y), then yaw (z), degrees; translation in metres."""
        r = _rot("z", h.yaw_deg) @ _rot("y", h.pitch_deg) @ _rot("x", h.roll_deg)
        return cls(r, np.array([h.tx_m, h.ty_m, h.tz_m]))

    def point(self, p) -> tuple[float, float, float]:
        return tuple(float(x) for x in self.rotation @ np.asarray(p, float) + self.translation)

    def direction(self, d) -> tuple[float, float, float]:
        v = self.rotation @ np.asarray(d, float)
        return tuple(float(x) for x in v / (np.linalg.norm(v) + 1e-15))
