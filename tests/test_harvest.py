"""Hand-eye transform and target selection."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from firmware_bridge.client import Workspace
from ys3am_edge.config import HandEyeConfig
from ys3am_edge.errors import UserError
from ys3am_edge.harvest.handeye import HandEye
from ys3am_edge.harvest.select import Grade, SelectionRules, TargetSelector


def test_default_hand_eye_is_a_camera_looking_down():
    he = HandEye.from_config(HandEyeConfig())
    # 0.5 m along the optical axis is 0.5 m below the robot origin; image right stays robot +x,
    # image down (camera +y) is robot -y
    assert np.allclose(he.point((0.0, 0.0, 0.5)), (0.0, 0.0, -0.5))
    assert np.allclose(he.point((0.1, 0.2, 0.5)), (0.1, -0.2, -0.5))
    assert np.allclose(he.direction((0.0, 0.0, 2.0)), (0.0, 0.0, -1.0))


def test_hand_eye_translation_and_yaw():
    he = HandEye.from_config(HandEyeConfig(tx_m=0.1, ty_m=-0.2, tz_m=0.3, roll_deg=0, pitch_deg=0, yaw_deg=90))
    assert np.allclose(he.point((1.0, 0.0, 0.0)), (0.1, 0.8, 0.3))


def test_hand_eye_rejects_a_matrix_that_is_not_a_rotation():
    with pytest.raises(UserError, match="not a proper rotation"):
        HandEye(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(UserError, match="finite"):
        HandEye(np.eye(3), np.array([0.0, math.nan, 0.0]))


def test_selection_applies_every_rule_and_orders_leaving_first():
    from tests.spears import instance, spear

    sel = TargetSelector(SelectionRules(grade=Grade("processing", 0.14, 0.21, 0.008), confirm_frames=1),
                         HandEye.from_config(HandEyeConfig()), Workspace())
    insts = [instance(1, spear(x=0.2)), instance(2, spear(length=0.1)), instance(3, spear(unc=0.05)),
             instance(4, spear(status="touches_border")), instance(5, spear(z=1.5)), instance(6, spear(x=-0.05)),
             instance(7, spear(), score=0.2), instance(8, spear(x=0.1), detection=False)]
    choice = sel.choose(insts, time.monotonic(), 9)
    assert [t.extras["stem_id"] for t in choice.targets] == [6, 1]  # smallest robot x leaves first
    assert choice.skipped == {"too_short_to_harvest": 1, "uncertain_cut_point": 1, "touches_border": 1,
                              "out_of_reach": 1, "low_score": 1, "no_detection": 1}
    t = choice.targets[0]
    assert t.frame_sequence == 9 and np.allclose(t.position_m, (-0.05, -0.28, -0.5))
    assert t.confidence == 0.9 and t.extras["mask_pixels"] == 2000 and t.extras["box"] == [10.0, 20.0, 30.0, 200.0]


def test_nearest_order_is_still_choosable():
    from tests.spears import instance, spear

    sel = TargetSelector(SelectionRules(confirm_frames=1, order="nearest"), HandEye.from_config(HandEyeConfig()),
                         Workspace())
    choice = sel.choose([instance(1, spear(x=-0.2)), instance(2, spear(x=0.05))], time.monotonic(), 1)
    assert [t.extras["stem_id"] for t in choice.targets] == [2, 1]


def test_an_accepted_spear_is_never_chosen_again_however_long_the_run():
    from tests.spears import instance, spear

    sel = TargetSelector(SelectionRules(confirm_frames=1), HandEye.from_config(HandEyeConfig()), Workspace())
    first = sel.choose([instance(1, spear())], time.monotonic(), 1).targets
    sel.accepted(first[0])
    # 2000 frames later (over a minute at 30 fps: the old memory expired after 10 s), 5 mm off
    for k in range(2000):
        again = sel.choose([instance(1, spear(x=0.005 * (k % 2)))], time.monotonic(), 2 + k)
        assert again.targets == [] and again.skipped == {"already_sent": 1}


def test_a_spear_seen_too_short_does_not_become_ripe_when_its_mask_runs_into_something_taller():
    from tests.spears import instance, spear

    def run(short_frames):
        sel = TargetSelector(SelectionRules(grade=Grade("processing", 0.14, 0.21, 0.008), confirm_frames=2),
                             HandEye.from_config(HandEyeConfig()), Workspace())
        for k in range(short_frames):  # an immature spear, its tip in view
            assert sel.choose([instance(1, spear(length=0.11))], time.monotonic(), k).skipped == {
                "too_short_to_harvest": 1}
        # then its mask joins a taller stalk behind it: 28 cm, on the same base
        return [sel.choose([instance(1, spear(length=0.28))], time.monotonic(), 10 + k) for k in range(3)]

    assert run(0)[-1].targets  # without the earlier frames the joined mask would be cut
    later = run(3)
    assert all(c.targets == [] and c.skipped == {"inconsistent_length": 1} for c in later)


def test_a_spear_near_the_minimum_is_cut_on_its_tracks_median_length_not_one_frames():
    from tests.spears import instance, spear

    def run(lengths):
        sel = TargetSelector(SelectionRules(grade=Grade("processing", 0.14, 0.21, 0.008), confirm_frames=2),
                             HandEye.from_config(HandEyeConfig()), Workspace())
        return [sel.choose([instance(1, spear(length=v))], time.monotonic(), k) for k, v in enumerate(lengths)]

    # a 13.7 cm spear measured 13.5, 13.8, then once 14.3: its track says too short
    noisy = run([0.135, 0.138, 0.143])
    assert noisy[-1].targets == [] and noisy[-1].skipped == {"track_too_short": 1}
    # a 14.4 cm spear measured 13.9, then 14.6: the median (14.25) is long enough
    ripe = run([0.139, 0.146])
    assert len(ripe[-1].targets) == 1


def test_grades_are_the_papers_windows_and_a_set_value_wins():
    from ys3am_edge.config import HarvestConfig

    assert Grade.from_config(HarvestConfig()) == Grade("processing", 0.14, 0.21, 0.008)
    assert Grade.from_config(HarvestConfig(grade="domestic")) == Grade("domestic", 0.25, 0.28, 0.010)
    assert Grade.from_config(HarvestConfig(grade="winter")) == Grade("winter", 0.30, 0.35, 0.010)
    g = Grade.from_config(HarvestConfig(grade="custom", min_length_m=0.18, max_length_m=0.5, min_base_diameter_m=0.0))
    assert g == Grade("custom", 0.18, 0.5, 0.0)
    assert Grade.from_config(HarvestConfig(grade="winter", min_length_m=0.28)).min_length_m == 0.28


def test_a_grade_cuts_its_window_and_reports_longer_spears_over_ripe():
    from tests.spears import instance, spear

    sel = TargetSelector(SelectionRules(grade=Grade("domestic", 0.25, 0.28, 0.010), confirm_frames=1),
                         HandEye.from_config(HandEyeConfig()), Workspace())
    insts = [instance(1, spear(length=0.20, x=-0.2)), instance(2, spear(length=0.26, x=-0.1)),
             instance(3, spear(length=0.33, x=0.0)), instance(4, spear(length=0.26, x=0.1, radii=(0.0045,) * 4))]
    choice = sel.choose(insts, time.monotonic(), 1)
    assert [(t.extras["stem_id"], t.extras["over_ripe"]) for t in choice.targets] == [(2, False), (3, True)]
    assert choice.over_ripe == 1 and choice.skipped == {"too_short_to_harvest": 1, "thin_base": 1}


def test_metrics_text_is_prometheus_format():
    from ys3am_edge.runtime.metrics import render

    text = render({"ys3am_frames_total": 3, 'ys3am_errors_total{reason="x"}': 1, 'ys3am_errors_total{reason="y"}': 2,
                   "ys3am_link_up": 1})
    assert text.splitlines() == ["# TYPE ys3am_frames_total counter", "ys3am_frames_total 3",
                                 "# TYPE ys3am_errors_total counter", 'ys3am_errors_total{reason="x"} 1',
                                 'ys3am_errors_total{reason="y"} 2', "# TYPE ys3am_link_up gauge", "ys3am_link_up 1"]


def test_a_spear_handed_to_the_sender_waits_for_its_outcome_before_it_is_chosen_again():
    from tests.spears import instance, spear

    sel = TargetSelector(SelectionRules(confirm_frames=1), HandEye.from_config(HandEyeConfig()), Workspace())
    (first,) = sel.choose([instance(1, spear())], time.monotonic(), 1).targets
    sel.handed_over(first)
    waiting = sel.choose([instance(1, spear())], time.monotonic(), 2)
    assert waiting.targets == [] and waiting.skipped == {"in_flight": 1}
    sel.released(first)  # not sent (e.g. the link was down): the spear may go again
    (again,) = sel.choose([instance(1, spear())], time.monotonic(), 3).targets
    sel.handed_over(again)
    sel.accepted(again)
    assert sel.choose([instance(1, spear())], time.monotonic(), 4).skipped == {"already_sent": 1}


def test_a_finished_cut_is_verified_by_the_spear_being_gone_in_the_next_frames():
    """After the controller reports the cut finished, the next confirm_frames frames captured after it
    decide: nothing taller than the stub, leaning as the cut spear did, at the cut point -> verified;
    such a stem still standing there -> not verified (a missed cut). Frames captured before the cut
    finished say nothing."""
    from tests.spears import instance, spear

    def cut_and_look(after: list, before: list | None = None):
        sel = TargetSelector(SelectionRules(confirm_frames=2), HandEye.from_config(HandEyeConfig()), Workspace())
        for k in range(2):
            targets = sel.choose([instance(1, spear())], time.monotonic(), k).targets
        sel.accepted(targets[0])
        done_at = time.monotonic()
        sel.cut_done(targets[0], done_at)
        verdicts = []
        if before is not None:  # captured before the cut finished: shows the spear, must not count
            verdicts += sel.choose(before, done_at - 0.01, 10).verified
        for k, insts in enumerate(after):
            verdicts += sel.choose(insts, done_at + 0.03 * (k + 1), 11 + k).verified
        return targets[0].target_id, verdicts

    tid, verdicts = cut_and_look([[], [instance(5, spear(length=0.04))]])  # only a 4 cm stub remains
    assert verdicts == [(tid, True)]
    tid, verdicts = cut_and_look([[], [instance(5, spear(x=0.005))]], before=[instance(5, spear())])
    assert verdicts == [(tid, False)]  # still standing 5 mm away: missed
    tid, verdicts = cut_and_look([[], [instance(5, spear(x=0.03))]], before=[instance(5, spear())])
    assert verdicts == [(tid, True)]  # a neighbour 30 mm off; the pre-cut frame did not count
    tid, verdicts = cut_and_look([[instance(5, spear(x=0.004, tilt_deg=12.0))]] * 2)
    assert verdicts == [(tid, True)]  # 4 mm off but leaning 12 degrees away: a neighbour from the crown
    tid, verdicts = cut_and_look([[]])
    assert verdicts == []  # one frame of two: not decided yet


def test_two_instances_of_one_spear_in_a_frame_make_one_target_and_both_are_remembered():
    """Two boxes (two masks) on one spear: both tracks confirm in the same frame and would be two cuts
    on it. Cut points within track_sent_radius_m and axes within track_sent_axis_deg are one spear:
    the surer instance is the target, the other `same_spear`, and once the target is accepted neither
    is chosen again. So is one whose cut point lies inside the other's spear (nearer than its cut
    radius: two spears cannot share that space), however it leans. A crown neighbour within 15 mm
    that leans away is its own target."""
    from tests.spears import instance, spear

    sel = TargetSelector(SelectionRules(confirm_frames=2), HandEye.from_config(HandEyeConfig()), Workspace())
    twins = [instance(1, spear(), score=0.7), instance(2, spear(x=0.004), score=0.9)]
    assert sel.choose(twins, time.monotonic(), 1).targets == []  # seen once: not confirmed
    choice = sel.choose(twins, time.monotonic(), 2)
    assert [t.extras["stem_id"] for t in choice.targets] == [2] and choice.reasons[1].value == "same_spear"
    sel.handed_over(choice.targets[0])
    assert sel.choose(twins, time.monotonic(), 3).skipped == {"in_flight": 2}  # the twin waits too
    sel.accepted(choice.targets[0])
    for k in range(4, 10):
        assert sel.choose(twins, time.monotonic(), k).skipped == {"already_sent": 2}

    def targets(other) -> list[int]:
        sel = TargetSelector(SelectionRules(confirm_frames=1), HandEye.from_config(HandEyeConfig()), Workspace())
        choice = sel.choose([instance(1, spear(), score=0.7), instance(2, other, score=0.9)], time.monotonic(), 1)
        return sorted(t.extras["stem_id"] for t in choice.targets)

    assert targets(spear(x=0.012, tilt_deg=2.0)) == [2]  # cut points 12.7 mm apart, leaning alike: one spear
    assert targets(spear(x=0.002, tilt_deg=12.0)) == [2]  # 6 mm apart, inside the 8 mm cut radius: one spear
    assert targets(spear(x=0.014, tilt_deg=-12.0)) == [1, 2]  # 10 mm apart leaning 12 degrees away: a neighbour
    assert targets(spear(x=0.02)) == [1, 2]  # 20 mm apart: two spears
