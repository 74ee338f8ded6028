"""One capture's verdict per spear instance, for `ys3am-edge process`: would the harvester cut it,
and if not, why (the same `Reason` codes the loop counts).

A single capture has no track and no arm, so the verdict stops before the tracker and the
workspace: it is the plausibility gates (`gates.check`) and the grade (length window, base
diameter, cut-point certainty) — what the loop decides from one frame.
"""

from __future__ import annotations

from dataclasses import dataclass

from ys3am_edge.harvest.gates import Reason, soil_reason
from ys3am_edge.harvest.instance import Instance
from ys3am_edge.harvest.select import single_frame_reason


@dataclass(frozen=True)
class Verdict:
    instance: Instance
    reason: Reason | None  # None: it passes every single-frame rule (harvestable)
    over_ripe: bool = False  # longer than the grade's window: still cut, reported

    def to_json(self) -> dict:
        return {**self.instance.to_json(), "verdict": "harvestable" if self.reason is None else self.reason.value,
                "over_ripe": self.over_ripe}


def single_frame_verdicts(instances: list[Instance], soil_plane, gravity, rules) -> list[Verdict]:
    """`rules` a `select.SelectionRules`; the checks are the selector's (`single_frame_reason`)."""
    frame_reason = soil_reason(soil_plane, gravity, rules.gates)
    out = []
    for inst in instances:
        why = single_frame_reason(inst, soil_plane, gravity, rules, frame_reason)
        over = why is None and bool(inst.stem.length_m > rules.grade.max_length_m)
        out.append(Verdict(inst, why, over))
    return out
