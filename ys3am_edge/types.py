"""Typed values passed between the stages of the runtime.

Conventions (see ../shared/DESIGN.md): SI units everywhere (metres, radians, seconds); 3D points
in the REP-103 camera optical frame `camera_color_optical_frame` (x right, y down, z forward);
color `uint8 HxWx3` (RGB order), depth `uint16 HxW` in `depth_scale` metres per unit, aligned to
color, 0 = invalid. Pixel (u, v) means column u, row v; its ray is the one RealSense's
`rs2_deproject_pixel_to_point([u, v], z)` gives, i.e. integer pixel coordinates are centres.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ys3am_edge.errors import UserError

DISTORTION_MODELS = ("none", "brown_conrady", "inverse_brown_conrady", "modified_brown_conrady")
INTRINSICS_KEYS = ("width", "height", "fx", "fy", "ppx", "ppy", "model", "coeffs", "depth_scale")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole + distortion, the fields of `rs2_intrinsics` plus the depth scale."""

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: str = "none"
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    depth_scale: float = 0.001

    def __post_init__(self) -> None:
        problems = []
        if not (isinstance(self.width, int) and isinstance(self.height, int)) or self.width <= 0 \
                or self.height <= 0:
            problems.append(f"width/height must be positive integers, got {self.width}x{self.height}")
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                problems.append(f"{name} must be a positive number, got {v!r}")
        for name in ("ppx", "ppy"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                problems.append(f"{name} must be a finite number, got {v!r}")
        if self.model not in DISTORTION_MODELS:
            problems.append(f"model must be one of {', '.join(DISTORTION_MODELS)}, got {self.model!r}")
        if len(self.coeffs) != 5 or not all(isinstance(c, (int, float)) and math.isfinite(c)
                                             for c in self.coeffs):
            problems.append(f"coeffs must be 5 finite numbers, got {list(self.coeffs)!r}")
        if not (isinstance(self.depth_scale, (int, float)) and 0 < self.depth_scale < 1):
            problems.append(f"depth_scale must be in (0, 1) metres per unit, got {self.depth_scale!r}")
        if problems:
            raise UserError("intrinsics: " + "; ".join(problems))

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.ppx], [0.0, self.fy, self.ppy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "ppx": self.ppx, "ppy": self.ppy, "model": self.model,
                "coeffs": [float(c) for c in self.coeffs], "depth_scale": self.depth_scale}

    @classmethod
    def from_dict(cls, d: dict, source: str = "intrinsics") -> Intrinsics:
        if not isinstance(d, dict):
            raise UserError(f"{source}: expected a JSON object with keys {', '.join(INTRINSICS_KEYS)}")
        missing = [k for k in INTRINSICS_KEYS if k not in d]
        unknown = [k for k in d if k not in INTRINSICS_KEYS]
        if missing or unknown:
            parts = []
            if missing:
                parts.append("missing " + ", ".join(missing))
            if unknown:
                parts.append("unknown " + ", ".join(map(str, unknown)))
            raise UserError(f"{source}: {'; '.join(parts)} (keys are exactly {', '.join(INTRINSICS_KEYS)})")
        coeffs = d["coeffs"]
        if not isinstance(coeffs, list):
            raise UserError(f"{source}: coeffs must be a list of 5 numbers, got {coeffs!r}")
        try:
            return cls(width=d["width"], height=d["height"], fx=d["fx"], fy=d["fy"], ppx=d["ppx"],
                       ppy=d["ppy"], model=d["model"], coeffs=tuple(coeffs), depth_scale=d["depth_scale"])
        except UserError as err:
            raise UserError(str(err).replace("intrinsics:", f"{source}:", 1)) from None

    @classmethod
    def load_json(cls, path: str | Path) -> Intrinsics:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise UserError(f"{path}: no such intrinsics file") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise UserError(f"{path}: not valid JSON ({err})") from None
        return cls.from_dict(data, source=str(path))

    def save_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


@dataclass
class Frame:
    """One RGB-D capture, depth already aligned to color."""

    color: np.ndarray  # uint8 HxWx3, RGB
    depth: np.ndarray  # uint16 HxW, depth units
    intrinsics: Intrinsics
    timestamp: float  # seconds, capture time on the host monotonic clock
    sequence: int  # frame number from the source, strictly increasing
    gravity: tuple[float, float, float] | None = None  # unit vector in the camera frame (D435i IMU), if known
    # field_from_robot as (x, y, yaw) from the harvester's odometry (metres, radians), if known
    odometry: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.color.dtype != np.uint8 or self.color.shape != (h, w, 3):
            raise ValueError(f"color must be uint8 {h}x{w}x3, got {self.color.dtype} {self.color.shape}")
        if self.depth.dtype != np.uint16 or self.depth.shape != (h, w):
            raise ValueError(f"depth must be uint16 {h}x{w}, got {self.depth.dtype} {self.depth.shape}")

    def depth_m(self) -> np.ndarray:
        """Depth in metres as float32; invalid pixels are 0."""
        return self.depth.astype(np.float32) * np.float32(self.intrinsics.depth_scale)


@dataclass(frozen=True)
class Detection:
    """One spear found in the image: a box and, after segmentation, a full-resolution mask."""

    box_xyxy: tuple[float, float, float, float]  # pixels; x1, y1 exclusive
    score: float
    class_id: int = 0
    mask: np.ndarray | None = None  # bool HxW


@dataclass(frozen=True)
class Section:
    """One cylinder of the stem model (paper §2.6)."""

    center_m: tuple[float, float, float]
    radius_m: float
    length_m: float
    axis: tuple[float, float, float]  # unit vector, bottom to top
    rmse_m: float = 0.0  # key-point RMSE of this section (paper eq. 16)


@dataclass(frozen=True)
class StemModel:
    """A spear modelled as a stack of sections, bottom first, with its cut point.

    `status` is "ok" or a rejection reason code; a rejected stem has no cut point (NaN fields).
    """

    stem_id: int
    status: str
    top_m: tuple[float, float, float] = (float("nan"),) * 3
    bottom_m: tuple[float, float, float] = (float("nan"),) * 3
    base_seen: bool = False
    sections: tuple[Section, ...] = ()
    max_rmse_m: float = float("nan")
    length_m: float = float("nan")  # along the section centres from bottom to top
    cut_point_m: tuple[float, float, float] = (float("nan"),) * 3
    approach: tuple[float, float, float] = (float("nan"),) * 3  # unit, from the camera side onto the stem
    cut_radius_m: float = float("nan")
    cut_uncertainty_m: float = float("nan")
    base_gap_m: float = float("nan")  # from the lowest visible axis point down to the modelled base
    tip_seen: bool = True  # False: the tip runs out of the image, length_m is a lower bound

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def n_sections(self) -> int:
        return len(self.sections)

    def to_json(self) -> dict:
        """JSON-ready dict; values that do not exist (a rejected stem's) are null, never NaN."""
        def n(x):
            x = float(x)
            return round(x, 6) if math.isfinite(x) else None

        def r(v):
            vals = [n(x) for x in v]
            return None if any(x is None for x in vals) else vals
        return {"id": self.stem_id, "status": self.status, "length_m": n(self.length_m),
                "top_m": r(self.top_m), "bottom_m": r(self.bottom_m), "base_seen": self.base_seen,
                "tip_seen": self.tip_seen,
                "cut_point_m": r(self.cut_point_m), "approach": r(self.approach),
                "radius_m": n(self.cut_radius_m), "uncertainty_m": n(self.cut_uncertainty_m),
                "n_sections": self.n_sections, "max_rmse_m": n(self.max_rmse_m), "base_gap_m": n(self.base_gap_m),
                "sections": [{"center_m": r(sec.center_m), "radius_m": n(sec.radius_m),
                              "length_m": n(sec.length_m), "rmse_m": n(sec.rmse_m)} for sec in self.sections]}


@dataclass(frozen=True)
class CutTarget:
    """What the end-effector controller receives for one spear (robot frame, SI units)."""

    target_id: int
    position_m: tuple[float, float, float]
    approach: tuple[float, float, float]  # unit vector
    radius_m: float
    length_m: float
    confidence: float
    capture_time: float  # seconds, the capture timestamp of the frame it came from
    frame_sequence: int
    uncertainty_m: float = 0.0
    extras: dict = field(default_factory=dict)
