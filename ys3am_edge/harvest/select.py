"""Which spear instances become cut targets, in what order, each once.

Per frame, each `Instance` (detection + mask + stem model, one identity) goes through, in order:
the plausibility gates (gates.py: a spear's shape, a detector score above the floor, a mask of
quality, the base on the soil, upright), the harvest grade (long enough; longer than the grade's
window is still cut and marked over-ripe; thick enough at the base), a certain enough cut point,
the arm's workspace, then the field-frame tracker (track.py): only a spear seen consistently in
`confirm_frames` frames is a target, and a spear once sent is never sent again. Each stop is a
`Reason`, counted in `Choice.skipped` by its value. A stem stopped only by the grade's length (a
spear's shape, too short) still goes to the tracker, as length evidence: an immature spear's track
then remembers its length, and a later frame whose mask runs into something taller behind it
disagrees (`inconsistent_length`) instead of confirming a cut (docs/harvest.md, fourteenth session).
A confirmed spear is cut only when its track's median measured length also meets the grade's
minimum (`track_too_short`): one frame read a little long does not make a spear near the minimum
ripe (fifteenth session).

A confirmed spear whose base the current view hides (its cut point stands on a base extrapolated
to the soil) waits for a view that shows the base, or for `inferred_base_extra_frames` more
consistent frames, and is then sent from the latest view (`awaiting_base`). Why: the cut points of
inferred bases scatter most, mostly in depth (std 4.9 mm against 2.9 with the base seen, tuning
seeds), and most targets that miss their spear stood on one. The camera comes closer every frame,
so a later view is the better one; averaging the track's views instead was measured worse
(docs/harvest.md, "Waiting for the base").

A sent spear's cut is verified the way a person would check it: once the controller reports the cut
finished (`cut_done`), the next `confirm_frames` frames captured after it must show nothing taller than
the stub (by `STUB_MARGIN_M`) whose cut point stands within `VERIFY_RADIUS_M` of where the target was
and whose axis is within `track_sent_axis_deg` of the cut spear's (field frame): a neighbour from the
same crown stands that close too, leaning another way (track.py), and is not the spear. Each verdict
is in `Choice.verified` (the loop counts it and writes it to the field log); the tracker does not
use it (measured: docs/harvest.md, "Cut verification in the runtime").

Order: `leaving_first` (the harvester drives along robot +x, so the spear with the smallest x
leaves the workspace first and is cut first), or `nearest` to the workspace centre.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ys3am_edge.harvest.gates import GateParams, Reason, base_widening, check, soil_reason
from ys3am_edge.harvest.handeye import HandEye
from ys3am_edge.harvest.instance import Instance
from ys3am_edge.harvest.track import FieldTracker, Observation, field_from_robot, levelling
from ys3am_edge.types import CutTarget

VERIFY_RADIUS_M = 0.015  # a standing stem's cut point this near a finished cut's: the spear is still there
STUB_MARGIN_M = 0.03  # ... when the stem is taller than the stub (the cut height) by this


def field_axis(stem, rot_f) -> np.ndarray:
    """The stem's unit axis, bottom to top, turned into the field frame by `rot_f`."""
    a = rot_f @ np.subtract(stem.top_m, stem.bottom_m)
    return a / (np.linalg.norm(a) + 1e-15)


@dataclass(frozen=True)
class Grade:
    name: str
    min_length_m: float
    max_length_m: float  # longer: over-ripe, still cut
    min_base_diameter_m: float

    @classmethod
    def from_config(cls, h) -> Grade:
        from ys3am_edge.config import GRADES

        lo, hi, diam = GRADES[h.grade]
        pick = lambda v, d: d if v is None else float(v)  # noqa: E731
        return cls(h.grade, pick(h.min_length_m, lo), pick(h.max_length_m, hi), pick(h.min_base_diameter_m, diam))


@dataclass(frozen=True)
class SelectionRules:
    grade: Grade = Grade("processing", 0.14, 0.21, 0.008)
    max_cut_uncertainty_m: float = 0.02
    gates: GateParams = GateParams()
    confirm_frames: int = 2
    track_radius_m: float = 0.03
    track_axis_deg: float = 25.0
    track_length_tolerance_m: float = 0.04
    track_forget_frames: int = 45
    order: str = "leaving_first"
    track_sent_radius_m: float = 0.015
    track_sent_axis_deg: float = 5.0
    cut_height_m: float = 0.02  # the stub a cut leaves: what is not taller is not the spear standing
    inferred_base_extra_frames: int = 3  # a confirmed spear whose base this view hides waits this many more

    @property
    def min_confidence(self) -> float:
        return self.gates.min_score

    @classmethod
    def from_config(cls, h, detector_card: dict | None = None) -> SelectionRules:
        """`[harvest]` rules; `min_confidence` not set there: the detector card's operating threshold
        (pass the card), else MIN_CONFIDENCE_FALLBACK."""
        from ys3am_edge.config import MIN_CONFIDENCE_FALLBACK
        from ys3am_edge.perception.operating import resolve

        conf, _ = resolve(h.min_confidence, detector_card, MIN_CONFIDENCE_FALLBACK)
        return cls(Grade.from_config(h), h.max_cut_uncertainty_m, GateParams.from_config(h.gates, conf),
                   h.confirm_frames, h.track_radius_m, h.track_axis_deg, h.track_length_tolerance_m,
                   h.track_forget_frames, h.order, h.track_sent_radius_m, h.track_sent_axis_deg, h.cut_height_m,
                   h.inferred_base_extra_frames)


def single_frame_reason(inst: Instance, soil_plane, gravity, rules: SelectionRules,
                        frame_reason: Reason | None = None) -> Reason | None:
    """What one frame alone says against cutting `inst`: the plausibility gates, the frame's soil
    (`frame_reason`, from `soil_reason`), then the grade (length window, base diameter) and the
    cut point's certainty. None: a candidate for the workspace and the tracker."""
    why = check(inst, soil_plane, gravity, rules.gates)
    if why is None and frame_reason is not None:
        why = frame_reason
    if why is not None:
        return why
    s = inst.stem
    if s.length_m < rules.grade.min_length_m:
        return Reason.TOO_SHORT_TO_HARVEST
    if 2.0 * s.cut_radius_m < rules.grade.min_base_diameter_m:
        return Reason.THIN_BASE
    if not (s.cut_uncertainty_m <= rules.max_cut_uncertainty_m):
        return Reason.UNCERTAIN_CUT_POINT
    return None


@dataclass
class Choice:
    targets: list[CutTarget]
    skipped: dict[str, int] = field(default_factory=dict)  # Reason value -> spears
    reasons: dict[int, Reason] = field(default_factory=dict)  # instance label -> why it is not a target
    over_ripe: int = 0
    verified: list[tuple[int, bool]] = field(default_factory=list)  # (target_id, gone) decided this frame


@dataclass
class _Verification:
    target_id: int
    track: object  # the sent Track
    done_at: float  # monotonic s the controller reported the cut finished
    frames_left: int
    standing: bool = False


class TargetSelector:
    def __init__(self, rules: SelectionRules, hand_eye: HandEye, workspace):
        self.rules = rules
        self.hand_eye = hand_eye
        self.workspace = workspace
        r = rules
        self.tracker = FieldTracker(r.track_radius_m, r.track_axis_deg, r.confirm_frames,
                                    r.track_length_tolerance_m, r.track_forget_frames,
                                    sent_radius_m=r.track_sent_radius_m, sent_axis_deg=r.track_sent_axis_deg)
        self._next_id = 1
        self._in_flight: set[int] = set()  # track ids handed to the sender, outcome not yet known
        self._verifying: list[_Verification] = []  # finished cuts whose spear is being looked for
        self._twins: dict[int, set[int]] = {}  # track id -> tracks of the same spear it was chosen over
        centre = [(workspace.x_min + workspace.x_max) / 2, (workspace.y_min + workspace.y_max) / 2,
                  (workspace.z_min + workspace.z_max) / 2]
        self._centre = np.array(centre)

    def choose(self, instances: list[Instance], capture_time: float, frame_sequence: int,
               soil_plane=None, gravity=None, odometry=None) -> Choice:
        """Targets among one frame's instances. `soil_plane` (camera frame), `gravity` (IMU, camera
        frame), `odometry` (field_from_robot as x, y, yaw) as the frame carries them."""
        r = self.rules
        choice = Choice([])

        def skip(inst, reason: Reason):
            choice.reasons[inst.label] = reason
            choice.skipped[reason.value] = choice.skipped.get(reason.value, 0) + 1

        frame_reason = soil_reason(soil_plane, gravity, r.gates)
        rot_f, t_f = field_from_robot(odometry)
        # field frame: the machine's pitch and roll from the IMU's gravity, its heading and place from odometry
        he_r, he_t = np.asarray(self.hand_eye.rotation, float), np.asarray(self.hand_eye.translation, float)
        rot_f, t_f = rot_f @ he_r @ levelling(gravity, he_r), rot_f @ he_t + t_f  # camera -> field
        self._verify(instances, capture_time, rot_f, t_f, choice)
        candidates, observations = {}, []
        for inst in instances:
            why = single_frame_reason(inst, soil_plane, gravity, r, frame_reason)
            if why is Reason.TOO_SHORT_TO_HARVEST:
                # a spear's shape, too short: what its track must remember, so that a later mask that
                # runs into something taller does not make it ripe (inconsistent_length)
                observations.append(self._observation(inst, rot_f, t_f))
            if why is not None:
                skip(inst, why)
                continue
            s = inst.stem
            p = self.hand_eye.point(s.cut_point_m)
            if not self.workspace.contains(p):
                skip(inst, Reason.OUT_OF_REACH)
                continue
            o = self._observation(inst, rot_f, t_f)
            candidates[inst.label] = (inst, p, o.axis)
            observations.append(o)
        states = self.tracker.update(observations)
        confirmed = []
        for label, (inst, p, axis_f) in candidates.items():
            track, state = states[label]
            if state == "already_sent":
                skip(inst, Reason.ALREADY_SENT)
                continue
            if track.track_id in self._in_flight:
                skip(inst, Reason.IN_FLIGHT)
                continue
            if state == "inconsistent_length":
                skip(inst, Reason.INCONSISTENT_LENGTH)
                continue
            if state == "not_confirmed":
                skip(inst, Reason.NOT_CONFIRMED)
                continue
            if track.lengths and float(np.median(track.lengths)) < r.grade.min_length_m:
                # one frame long enough, its track not: a spear near the grade's minimum is judged on
                # the track's measured lengths (its last 15 that agreed, too-short frames included),
                # not on its longest frame
                # (fifteenth session: 7 immature cuts fewer on 100 sequences, docs/harvest.md)
                skip(inst, Reason.TRACK_TOO_SHORT)
                continue
            if not inst.stem.base_seen and track.hits < r.confirm_frames + r.inferred_base_extra_frames:
                skip(inst, Reason.AWAITING_BASE)
                continue
            track.cut_point = rot_f @ np.asarray(inst.stem.cut_point_m) + t_f
            confirmed.append((inst, p, axis_f, track))
        twin_of = self._same_spear(confirmed)
        out = []
        for inst, p, _, track in confirmed:
            if track.track_id in twin_of:
                skip(inst, Reason.SAME_SPEAR)
                self._twins.setdefault(twin_of[track.track_id], set()).add(track.track_id)
                while len(self._twins) > 1000:  # chosen over a twin, never sent (left the view): forget
                    del self._twins[next(iter(self._twins))]
                continue
            s = inst.stem
            over = bool(s.length_m > r.grade.max_length_m)
            choice.over_ripe += over
            out.append(CutTarget(self._next_id, p, self.hand_eye.direction(s.approach), s.cut_radius_m, s.length_m,
                                 float(inst.detection.score), capture_time, frame_sequence, s.cut_uncertainty_m,
                                 {"stem_id": inst.label, "track_id": track.track_id, "over_ripe": over,
                                  "box": [round(float(x), 1) for x in inst.detection.box_xyxy],
                                  "mask_pixels": inst.mask.pixels, "grade": r.grade.name, "tip_seen": s.tip_seen,
                                  "base_seen": s.base_seen, "base_gap_m": round(float(s.base_gap_m), 4),
                                  "base_widening": base_widening(s)}))
            self._next_id += 1
        if r.order == "nearest":
            out.sort(key=lambda t: float(np.linalg.norm(np.array(t.position_m) - self._centre)))
        else:
            out.sort(key=lambda t: t.position_m[0])
        choice.targets = out
        return choice

    @staticmethod
    def _observation(inst: Instance, rot_f, t_f) -> Observation:
        s = inst.stem
        return Observation(inst.label, rot_f @ np.asarray(s.bottom_m) + t_f, field_axis(s, rot_f), float(s.length_m),
                           not s.tip_seen)

    def _same_spear(self, confirmed) -> dict[int, int]:
        """Two instances of one spear in a frame (two boxes, two masks on it: both tracks confirmed
        together) would be two cuts on it. One spear, not two, when a cut point lies inside the other's
        spear (nearer than the larger cut radius: two spears cannot share that space), or by the sent
        tracks' rule: cut points within `track_sent_radius_m` and axes within `track_sent_axis_deg` (a
        crown neighbour stands as close but leans away). Returns track id -> the surer twin's."""
        r, cos_same = self.rules, self.tracker.cos_sent_axis
        kept, twin_of = [], {}  # kept: (axis, track, cut radius), surest first
        for inst, _, axis, track in sorted(confirmed, key=lambda c: -float(c[0].detection.score)):
            radius = float(inst.stem.cut_radius_m)
            for k_axis, k_track, k_radius in kept:
                d = float(np.linalg.norm(track.cut_point - k_track.cut_point))
                if d <= max(radius, k_radius) or (d <= r.track_sent_radius_m and float(axis @ k_axis) >= cos_same):
                    twin_of[track.track_id] = k_track.track_id
                    break
            else:
                kept.append((axis, track, radius))
        return twin_of

    def _verify(self, instances, capture_time: float, rot_f, t_f, choice: Choice) -> None:
        """One frame's look at the finished cuts: is a stem taller than the stub standing there?"""
        if not self._verifying:
            return
        tall = self.rules.cut_height_m + STUB_MARGIN_M
        standing = [(rot_f @ np.asarray(i.stem.cut_point_m) + t_f, field_axis(i.stem, rot_f))  # field frame
                    for i in instances if i.stem is not None and i.stem.ok and i.stem.length_m > tall]
        cos_same = self.tracker.cos_sent_axis
        for v in list(self._verifying):
            if capture_time <= v.done_at:  # captured before the cut finished: it shows the spear, says nothing
                continue
            v.standing |= any(float(np.linalg.norm(p - v.track.cut_point)) <= VERIFY_RADIUS_M
                              and float(a @ v.track.axis) >= cos_same for p, a in standing)
            v.frames_left -= 1
            if v.frames_left <= 0:
                self._verifying.remove(v)
                choice.verified.append((v.target_id, not v.standing))

    def cut_done(self, target: CutTarget, at: float) -> None:
        """The controller reported this target's cut finished at monotonic `at`: look for its spear in
        the next frames captured after it."""
        track = self.tracker.sent_track(target.extras["track_id"])
        if track is None or track.cut_point is None:
            return
        self._verifying.append(_Verification(target.target_id, track, at, max(1, self.rules.confirm_frames)))
        del self._verifying[: max(len(self._verifying) - 1000, 0)]

    def handed_over(self, target: CutTarget) -> None:
        """Given to the sender: its spear is not chosen again until its outcome says what to do."""
        tid = target.extras["track_id"]
        self._in_flight.update({tid} | self._twins.get(tid, set()))

    def released(self, target: CutTarget) -> None:
        """Not sent, or refused by the controller: its spear may be chosen again."""
        tid = target.extras["track_id"]
        self._in_flight -= {tid} | self._twins.pop(tid, set())

    def accepted(self, target: CutTarget) -> None:
        """The controller has (or may have) it: its spear is never sent again (nor its twins')."""
        tid = target.extras["track_id"]
        for t in {tid} | self._twins.pop(tid, set()):
            self._in_flight.discard(t)
            self.tracker.mark_sent(t)
