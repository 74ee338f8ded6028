"""Which modelled spears become cut targets, in what order, and which were already sent.

A spear is a target when its model is ok, it is long enough to harvest, the detector was sure
enough, its cut point is certain enough and inside the arm's workspace. Spears the controller
already accepted are remembered by their cut point in the robot frame (the robot drives slowly
along the ridge between frames, the spear stays where it is) so the same spear is not sent again
within `resend_after_s`. Nearest cut point to the arm's centre first.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ys3am_edge.harvest.handeye import HandEye
from ys3am_edge.types import CutTarget, StemModel


@dataclass(frozen=True)
class SelectionRules:
    min_length_m: float = 0.14
    max_cut_uncertainty_m: float = 0.02
    min_confidence: float = 0.4
    resend_radius_m: float = 0.02
    resend_after_s: float = 10.0

    @classmethod
    def from_config(cls, h, detector_card: dict | None = None) -> SelectionRules:
        """`[harvest]` rules; `min_confidence` not set there: the detector card's operating threshold
        (pass the card), else MIN_CONFIDENCE_FALLBACK."""
        from ys3am_edge.config import MIN_CONFIDENCE_FALLBACK
        from ys3am_edge.perception.operating import resolve

        conf, _ = resolve(h.min_confidence, detector_card, MIN_CONFIDENCE_FALLBACK)
        return cls(h.min_length_m, h.max_cut_uncertainty_m, conf, h.resend_radius_m, h.resend_after_s)


@dataclass
class Choice:
    targets: list[CutTarget]
    skipped: dict[str, int] = field(default_factory=dict)  # reason -> spears


class TargetSelector:
    def __init__(self, rules: SelectionRules, hand_eye: HandEye, workspace):
        self.rules = rules
        self.hand_eye = hand_eye
        self.workspace = workspace
        self._sent: list[tuple[float, np.ndarray]] = []  # (time accepted, robot-frame cut point)
        self._next_id = 1
        centre = [(workspace.x_min + workspace.x_max) / 2, (workspace.y_min + workspace.y_max) / 2,
                  (workspace.z_min + workspace.z_max) / 2]
        self._centre = np.array(centre)

    def choose(self, stems: list[StemModel], scores: dict[int, float], capture_time: float,
               frame_sequence: int) -> Choice:
        r = self.rules
        now = time.monotonic()
        self._sent = [(t, p) for t, p in self._sent if now - t <= r.resend_after_s]
        skipped: dict[str, int] = {}
        out = []

        def skip(reason):
            skipped[reason] = skipped.get(reason, 0) + 1

        for s in stems:
            if not s.ok:
                skip(f"model:{s.status}")
                continue
            conf = scores.get(s.stem_id, 1.0)
            if s.length_m < r.min_length_m:
                skip("too_short_to_harvest")
                continue
            if conf < r.min_confidence:
                skip("low_confidence")
                continue
            if not (s.cut_uncertainty_m <= r.max_cut_uncertainty_m):
                skip("uncertain_cut_point")
                continue
            p = self.hand_eye.point(s.cut_point_m)
            if not self.workspace.contains(p):
                skip("out_of_reach")
                continue
            pv = np.array(p)
            if any(np.linalg.norm(pv - q) <= r.resend_radius_m for _, q in self._sent):
                skip("already_sent")
                continue
            out.append(CutTarget(self._next_id, p, self.hand_eye.direction(s.approach), s.cut_radius_m, s.length_m,
                                 conf, capture_time, frame_sequence, s.cut_uncertainty_m, {"stem_id": s.stem_id}))
            self._next_id += 1
        out.sort(key=lambda t: float(np.linalg.norm(np.array(t.position_m) - self._centre)))
        return Choice(out, skipped)

    def accepted(self, target: CutTarget) -> None:
        """The controller queued it: remember where, so the same spear is not sent again."""
        self._sent.append((time.monotonic(), np.array(target.position_m)))
