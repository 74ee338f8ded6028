"""Is this modelled stem a spear's shape? Plausibility gates, each with its reason code.

A stem model can come out `ok` from geometry and still not be a spear: a weed blade (0.1 mm
radius), two parallel spears merged into one mask (its radius grows toward the top), a mother
stalk leaning far from vertical, a guess of a base far below anything seen. `check` runs the
gates in a fixed order and returns the first that fails, as a `Reason` (an enum: the summary
counts them by value), or None. Every threshold is in `GateParams` (`[harvest.gates]`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from enum import Enum

import numpy as np

from ys3am_edge.harvest.instance import Instance


class Reason(str, Enum):
    """Why a spear did not become a cut target."""

    # from the geometry (StemModel.status)
    EMPTY_MASK = "empty_mask"
    MASK_TOO_SMALL = "mask_too_small"
    TOUCHES_BORDER = "touches_border"
    TOO_FEW_DEPTH = "too_few_depth"
    NO_SOIL_PLANE = "no_soil_plane"
    AXIS_PARALLEL_TO_SOIL = "axis_parallel_to_soil"
    TOO_SHORT = "too_short"
    BASE_TOO_FAR = "base_too_far"
    INCONSISTENT_TOP = "inconsistent_top"
    NO_WIDTH = "no_width"
    MODEL_ERROR = "model_error"
    NO_MODEL = "no_model"  # a detection whose mask never reached the geometry
    # plausibility gates (this module)
    NO_DETECTION = "no_detection"  # no detector score: never taken as confident
    LOW_SCORE = "low_score"
    SMALL_MASK = "small_mask"
    MASK_OUTSIDE_BOX = "mask_outside_box"
    MERGED = "merged"
    RADIUS_OUT_OF_RANGE = "radius_out_of_range"
    RADIUS_GROWS_TO_TIP = "radius_grows_to_tip"
    TAPER = "taper"
    NOT_STRAIGHT = "not_straight"
    BASE_OFF_SOIL = "base_off_soil"
    NOT_UPRIGHT = "not_upright"
    SOIL_NOT_LEVEL = "soil_not_level"
    # harvest rules and targeting (select.py, track.py)
    TOO_SHORT_TO_HARVEST = "too_short_to_harvest"
    THIN_BASE = "thin_base"
    UNCERTAIN_CUT_POINT = "uncertain_cut_point"
    OUT_OF_REACH = "out_of_reach"
    NOT_CONFIRMED = "not_confirmed"  # tracked, not yet seen consistently in k frames
    AWAITING_BASE = "awaiting_base"  # confirmed, its base hidden in this view: waiting for a better one
    INCONSISTENT_LENGTH = "inconsistent_length"
    TRACK_TOO_SHORT = "track_too_short"  # this frame long enough, its track's median length is not
    ALREADY_SENT = "already_sent"
    IN_FLIGHT = "in_flight"  # handed to the sender, its outcome not yet back
    SAME_SPEAR = "same_spear"  # another instance of a spear targeted in this frame (two boxes on one spear)


_GEOMETRY = {r.value: r for r in (Reason.EMPTY_MASK, Reason.MASK_TOO_SMALL, Reason.TOUCHES_BORDER,
                                  Reason.TOO_FEW_DEPTH, Reason.NO_SOIL_PLANE, Reason.AXIS_PARALLEL_TO_SOIL,
                                  Reason.TOO_SHORT, Reason.BASE_TOO_FAR, Reason.INCONSISTENT_TOP, Reason.NO_WIDTH)}


def geometry_reason(status: str) -> Reason:
    """The Reason of a rejected StemModel's status string."""
    if status in _GEOMETRY:
        return _GEOMETRY[status]
    if status.startswith("model_error"):
        return Reason.MODEL_ERROR
    raise ValueError(f"unknown stem status {status!r}")


@dataclass(frozen=True)
class GateParams:
    min_radius_m: float = 0.004
    max_radius_m: float = 0.013
    # radius of the upper half over the lower half: at most this factor plus the absolute noise
    max_tip_growth: float = 1.15
    radius_noise_m: float = 0.0012
    max_taper: float = 0.10  # (base radius - radius below the head) / length
    max_bend: float = 0.08  # largest offset of the section centres from the base-top chord / length
    bend_floor_m: float = 0.006  # ...plus this much on any spear (depth noise)
    min_score: float = 0.4
    min_mask_pixels: int = 120
    min_mask_in_box: float = 0.9
    max_two_ridges: float = 0.25  # share of the mask's bins with two ridges: more is `merged`
    max_base_gap_m: float = 0.04  # lowest seen point to the modelled base
    max_base_height_m: float = 0.04  # the modelled base from the frame's soil plane
    max_tilt_deg: float = 35.0  # spears grow within this of vertical (gravity, else the soil normal)
    max_soil_tilt_deg: float = 30.0  # the soil normal within this of gravity

    @classmethod
    def from_config(cls, g, min_score: float) -> GateParams:
        """From `[harvest.gates]` (same field names) and the detector score threshold in use."""
        names = {f.name for f in fields(cls)} - {"min_score"}
        return cls(min_score=min_score, **{k: getattr(g, k) for k in names})


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-15))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def soil_reason(plane, gravity, p: GateParams) -> Reason | None:
    """The frame's soil plane against the IMU's gravity: a plane far from level is a wall, a
    person, a film: nothing stands on it."""
    if plane is None or gravity is None:
        return None
    if _angle_deg(plane[:3], -np.asarray(gravity, float)) > p.max_soil_tilt_deg:
        return Reason.SOIL_NOT_LEVEL
    return None


def base_widening(stem) -> float | None:
    """The lowest section's radius over the median radius of the body (the sections below the head),
    or None with fewer than three sections: a diagnostic carried with each target (`extras`). A
    short spear of the same crown touching a tall one at the base, one mask over both, widens the
    lowest section; a single spear's base is barely wider than its body. As a gate (reject above
    1.35) it did not help: docs/harvest.md, "A base-widening gate"."""
    r = np.array([sec.radius_m for sec in stem.sections])
    if len(r) < 3 or not np.all(np.isfinite(r)):
        return None
    med = float(np.median(r[:-1]))
    return float(r[0]) / med if med > 0 else None


def check(inst: Instance, plane, gravity, p: GateParams) -> Reason | None:
    """The first gate `inst` fails, or None: it has a spear's shape. `plane` the frame's soil plane
    [a, b, c, d] (normal up), `gravity` the IMU's unit vector in the camera frame (or None)."""
    s = inst.stem
    if s is None:
        return Reason.NO_MODEL
    if not s.ok:
        return geometry_reason(s.status)
    if inst.detection is None:
        return Reason.NO_DETECTION
    if not inst.detection.score >= p.min_score:
        return Reason.LOW_SCORE
    m = inst.mask
    if m is None or m.pixels < p.min_mask_pixels:
        return Reason.SMALL_MASK
    if m.in_box < p.min_mask_in_box:
        return Reason.MASK_OUTSIDE_BOX
    if m.two_ridges > p.max_two_ridges:
        return Reason.MERGED
    r = np.array([sec.radius_m for sec in s.sections])
    if len(r) == 0 or not np.all(np.isfinite(r)):
        return Reason.RADIUS_OUT_OF_RANGE
    body = r[:-1] if len(r) > 2 else r  # the top section holds the head, thinner by nature
    r_med = float(np.median(body))
    if not (p.min_radius_m <= s.cut_radius_m <= p.max_radius_m and p.min_radius_m <= r_med <= p.max_radius_m):
        return Reason.RADIUS_OUT_OF_RANGE
    half = len(r) // 2
    lower, upper = float(np.mean(r[:half])), float(np.mean(r[half:]))
    if upper > p.max_tip_growth * lower + p.radius_noise_m:
        return Reason.RADIUS_GROWS_TO_TIP
    length = float(s.length_m)
    if (float(r[0]) - float(body[-1])) / max(length, 1e-6) > p.max_taper:
        return Reason.TAPER
    bottom, top = np.array(s.bottom_m), np.array(s.top_m)
    chord = top - bottom
    cl = float(np.linalg.norm(chord))
    if cl > 1e-6:
        c = np.array([sec.center_m for sec in s.sections]) - bottom
        off = np.linalg.norm(c - np.outer(c @ chord / cl, chord / cl), axis=1)
        if float(off.max()) > p.max_bend * length + p.bend_floor_m:
            return Reason.NOT_STRAIGHT
    if not (s.base_gap_m <= p.max_base_gap_m):
        return Reason.BASE_OFF_SOIL
    if plane is not None and abs(float(np.asarray(plane[:3]) @ bottom + plane[3])) > p.max_base_height_m:
        return Reason.BASE_OFF_SOIL
    up = -np.asarray(gravity, float) if gravity is not None else (np.asarray(plane[:3]) if plane is not None else None)
    if up is not None and cl > 1e-6 and _angle_deg(chord, up) > p.max_tilt_deg:
        return Reason.NOT_UPRIGHT
    return None
