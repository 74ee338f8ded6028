"""Spears tracked across frames in a field frame, so that each becomes a target once.

The robot frame moves with the harvester; the spears do not. Each frame's stems that passed the
plausibility gates are placed in the field frame (`field_from_robot` from the harvester's
odometry; without odometry the robot is taken as standing still) and associated with the tracks
by base position (within `radius_m`; a sent track within `sent_radius_m`) and axis direction
(within `axis_deg`), nearest first; beyond `sent_radius_m` only with a length that agrees (below).
A track is confirmed after `k` frames whose lengths agree (within `length_tol_m` of the track's
median); a sent track is kept for the whole run (bounded at `max_sent` tracks, far more than one
run passes), so the same spear is never sent again, however long the run and whatever the time.

Why a sent track has its own, smaller radius (`sent_radius_m`) and a length check beyond it: a spear
that was cut is gone, so what shows up near its track later can be a neighbour from the same crown.
Measured on the tuning sequences (`eval harvest --seed 77`, tracker instrumented): a spear's own
observations lie within 9-12 mm (p99) of its track and their lengths within 33 mm (p99) of the track's
median; the ones a 30 mm radius gave to sent tracks lay 13-27 mm away with lengths 58-100 mm off
(seed 78: also 9-15 mm away with lengths 95-132 mm off). So an observation within `sent_radius_m` of
a sent track is that spear unless its length is off by more than twice `length_tol_m`, and one
farther out (up to `radius_m`) only when its length agrees within `length_tol_m`; a neighbour is then
a new track. And only when its axis agrees with the track's within `sent_axis_deg`: measured with
both true and detected masks (`eval harvest`, seeds 77, 78, 5050, 8080, tracker instrumented), each of
the 271 observations on a spear that sent tracks took was a neighbour from the same crown (the cut
spear is gone; its stub is too short to reach the tracker), leaning away from the cut spear's axis by
3.4-23 degrees (p50 9.8; one pair in 22 by 1.4), while the 14 of a targeted stalk seen again kept its
axis within 2.6 degrees but once. At one angle for all tracks, those neighbours were never cut.
(Keeping `axis_deg` for a sent track until the runtime verified its cut, and for good when a stem
stood at its cut point after it, was measured over the seven seeds and dropped: 4 fewer true targets,
as many duplicates: docs/harvest.md, "Cut verification in the runtime".)
(Keeping `axis_deg` for tracks sent from an inferred base, whose axis may be off, was measured and
dropped: it gave back the neighbours won on seed 78 and guarded against no duplicate seen.) A track
known only by lower bounds (tip never in view) is at least its longest one long. A radius alone
(15 mm, no length check) also let a poorly placed target's object, seen again farther out with the
same length, be sent twice (docs/harvest.md).
An active track takes an observation whose length disagrees only within `sent_radius_m` (the same
base, measured wrong: `inconsistent_length`); farther out it is a neighbour and starts its own track.
Before, a taller spear 15-30 mm from a short neighbour's track was swallowed by it, every frame
inconsistent, and never confirmed (fourteenth session, once the too-short stems reached the tracker:
4 true targets lost on the tuning seeds without this rule, none with it).
Two tracks can grow side by side on one spear (two boxes on it in some frames). When one is sent,
the other, nearer its own observations than the sent track, would confirm into a second cut; a track
begun before a sending that the sent track's rule takes (its mean base, axis and length) is that
spear, and is dropped into it (`_sent_twin`; thirteenth session: on the seven tuning seeds one
immature target fewer, no true target lost, the three duplicates there are not of this kind).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def field_from_robot(odometry: tuple[float, float, float] | None):
    """(R 3x3, t 3) of the field pose (x, y, yaw) of the robot base; identity without odometry."""
    if odometry is None:
        return np.eye(3), np.zeros(3)
    x, y, yaw = odometry
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([x, y, 0.0])


def levelling(gravity_cam, robot_from_camera: np.ndarray) -> np.ndarray:
    """The rotation (camera frame) that turns the IMU's measured gravity onto the gravity the nominal
    mount predicts: the machine's pitch and roll as it drives (the arm is on the machine, so the
    robot frame moves with it; the field frame does not). Identity without gravity."""
    if gravity_cam is None:
        return np.eye(3)
    a = np.asarray(gravity_cam, float)
    a = a / (np.linalg.norm(a) + 1e-15)
    b = robot_from_camera.T @ np.array([0.0, 0.0, -1.0])
    v, c = np.cross(a, b), float(a @ b)
    if c < -0.999:  # upside down: not a harvester's camera; leave it
        return np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


@dataclass
class Track:
    track_id: int
    base: np.ndarray  # field frame, mean of the consistent observations
    axis: np.ndarray  # unit, bottom to top, field frame
    lengths: list = field(default_factory=list)
    hits: int = 0  # consistent observations
    last_frame: int = 0
    at_least: float = 0.0  # the longest lower bound seen (tip out of view): the spear is at least this long
    cut_point: np.ndarray | None = None  # field frame: where its (last chosen) target's cut point was
    first_frame: int = 0
    sent_frame: int = -1  # the tracker's frame count when it was sent (-1: not sent)

    @property
    def sent(self) -> bool:
        return self.sent_frame >= 0

    def length_ok(self, length: float, tol: float, lower_bound: bool = False) -> bool:
        """A measured length agrees with the track's median; a lower bound (tip out of view) agrees
        unless it exceeds the median by more than `tol`. A track of lower bounds only: a measured
        length agrees unless it is shorter than the longest of them by more than `tol`."""
        if not self.lengths:
            return lower_bound or length >= self.at_least - tol
        d = length - float(np.median(self.lengths))
        return d <= tol if lower_bound else abs(d) <= tol

    def add(self, base: np.ndarray, axis: np.ndarray, length: float, frame: int, lower_bound: bool = False) -> None:
        n = self.hits
        self.base = (self.base * n + base) / (n + 1)
        a = self.axis * n + axis
        self.axis = a / (np.linalg.norm(a) + 1e-15)
        if not lower_bound:  # only measured lengths set what later frames must agree with
            self.lengths = (self.lengths + [length])[-15:]
        else:
            self.at_least = max(self.at_least, float(length))
        self.hits += 1
        self.last_frame = frame


@dataclass(frozen=True)
class Observation:
    key: int  # the caller's handle (the instance label)
    base: np.ndarray  # field frame
    axis: np.ndarray  # unit, field frame
    length: float
    length_lower_bound: bool = False  # the tip ran out of the image: the spear is at least this long


class FieldTracker:
    def __init__(self, radius_m: float = 0.03, axis_deg: float = 25.0, k: int = 3, length_tol_m: float = 0.04,
                 forget_frames: int = 45, max_sent: int = 100_000, sent_radius_m: float | None = None,
                 sent_axis_deg: float | None = None):
        self.radius_m, self.cos_axis = radius_m, math.cos(math.radians(axis_deg))
        self.sent_radius_m = radius_m if sent_radius_m is None else sent_radius_m
        self.cos_sent_axis = self.cos_axis if sent_axis_deg is None else math.cos(math.radians(sent_axis_deg))
        self.k, self.length_tol_m, self.forget_frames, self.max_sent = k, length_tol_m, forget_frames, max_sent
        self.active: list[Track] = []
        self.sent: list[Track] = []
        self._next_id = 1
        self.frame = 0

    def update(self, observations: list[Observation]) -> dict[int, tuple[Track, str]]:
        """Associate one frame's observations. Returns key -> (track, state), state one of
        "confirmed" (seen consistently in >= k frames, not sent), "not_confirmed", "inconsistent_length"
        (associated, its length disagrees: not counted), "already_sent"."""
        self.frame += 1
        f = self.frame
        self.active = [t for t in self.active if f - t.last_frame <= self.forget_frames]
        tracks = self.active + self.sent
        pairs = []
        for i, o in enumerate(observations):
            for j, t in enumerate(tracks):
                d = float(np.linalg.norm(o.base - t.base))
                if t.sent:
                    if self._sent_takes(t, o.base, o.axis, o.length, o.length_lower_bound):
                        pairs.append((d, i, j))
                elif self._active_takes(t, d, o):
                    pairs.append((d, i, j))
        pairs.sort()
        used_o, used_t, out = set(), set(), {}
        for _, i, j in pairs:
            if i in used_o or j in used_t:
                continue
            used_o.add(i)
            used_t.add(j)
            o, t = observations[i], tracks[j]
            if t.sent:
                out[o.key] = (t, "already_sent")
            elif not t.length_ok(o.length, self.length_tol_m, o.length_lower_bound):
                t.last_frame = f
                out[o.key] = (t, "inconsistent_length")
            else:
                t.add(o.base, o.axis, o.length, f, o.length_lower_bound)
                twin = self._sent_twin(t) if t.hits >= self.k else None
                if twin is not None:  # a second track on a spear already sent: it is that spear
                    self.active.remove(t)
                    out[o.key] = (twin, "already_sent")
                else:
                    out[o.key] = (t, "confirmed" if t.hits >= self.k else "not_confirmed")
        for i, o in enumerate(observations):
            if i in used_o:
                continue
            t = Track(self._next_id, o.base.copy(), o.axis.copy(), first_frame=f)
            self._next_id += 1
            t.add(o.base, o.axis, o.length, f, o.length_lower_bound)
            self.active.append(t)
            out[o.key] = (t, "confirmed" if t.hits >= self.k else "not_confirmed")
        return out

    def _active_takes(self, t: Track, d: float, o: Observation) -> bool:
        """An active track's rule: base within `radius_m` and axis within `axis_deg`, and beyond
        `sent_radius_m` (a spear's own observations lie within 9-12 mm of its track) only with a
        length that agrees. Nearer, a disagreeing length is the same spear measured wrong
        (`inconsistent_length`); farther, it is a neighbour, and it starts its own track instead of
        being lost to this one."""
        if d > self.radius_m or float(o.axis @ t.axis) < self.cos_axis:
            return False
        return d <= self.sent_radius_m or t.length_ok(o.length, self.length_tol_m, o.length_lower_bound)

    def _sent_takes(self, t: Track, base: np.ndarray, axis: np.ndarray, length: float, lower_bound: bool) -> bool:
        """The sent-track rule: within `sent_radius_m` unless the length is off by more than twice the
        tolerance, up to `radius_m` only with a length within it, and always with the axis within
        `sent_axis_deg`."""
        d = float(np.linalg.norm(base - t.base))
        return (d <= self.radius_m and float(axis @ t.axis) >= self.cos_sent_axis
                and t.length_ok(length, self.length_tol_m * (2 if d <= self.sent_radius_m else 1), lower_bound))

    def _sent_twin(self, t: Track) -> Track | None:
        """A sent track that grew beside this one (this one began before it was sent) and takes this
        one's spear by the sent-track rule: two tracks on one spear (two boxes on it in some frames),
        one sent, the other must not be. A track begun after the sending is not checked again: each of
        its observations already met the sent tracks' rule and was not theirs (a crown neighbour)."""
        length, lower = (float(np.median(t.lengths)), False) if t.lengths else (t.at_least, True)
        return next((s for s in self.sent
                     if t.first_frame <= s.sent_frame and self._sent_takes(s, t.base, t.axis, length, lower)), None)

    def sent_track(self, track_id: int) -> Track | None:
        return next((t for t in reversed(self.sent) if t.track_id == track_id), None)

    def mark_sent(self, track_id: int) -> None:
        for t in self.active:
            if t.track_id == track_id:
                t.sent_frame = self.frame
                self.active.remove(t)
                self.sent.append(t)
                del self.sent[: max(len(self.sent) - self.max_sent, 0)]
                return
