"""Hand-eye transform and target selection."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest

from firmware_bridge.client import Workspace
from ys3am_edge.config import HandEyeConfig
from ys3am_edge.errors import UserError
from ys3am_edge.harvest.handeye import HandEye
from ys3am_edge.harvest.select import SelectionRules, TargetSelector
from ys3am_edge.types import StemModel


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


def stem(k, cut=(0.0, 0.0, 0.5), length=0.2, unc=0.005, status="ok"):
    return StemModel(k, status, length_m=length, cut_point_m=cut, approach=(0.0, 0.0, 1.0), cut_radius_m=0.006,
                     cut_uncertainty_m=unc)


def test_selection_applies_every_rule_and_orders_nearest_first():
    sel = TargetSelector(SelectionRules(min_length_m=0.14, max_cut_uncertainty_m=0.02, min_confidence=0.4),
                         HandEye.from_config(HandEyeConfig()), Workspace())
    stems = [stem(1, cut=(0.2, 0.0, 0.5)), stem(2, length=0.1), stem(3, unc=0.05), stem(4, status="touches_border"),
             stem(5, cut=(0.0, 0.0, 1.5)), stem(6, cut=(0.05, 0.0, 0.5)), stem(7)]
    choice = sel.choose(stems, {7: 0.2}, time.monotonic(), 9)
    assert [t.extras["stem_id"] for t in choice.targets] == [6, 1]
    assert choice.skipped == {"too_short_to_harvest": 1, "uncertain_cut_point": 1, "model:touches_border": 1,
                              "out_of_reach": 1, "low_confidence": 1}
    t = choice.targets[0]
    assert t.frame_sequence == 9 and np.allclose(t.position_m, (0.05, 0.0, -0.5))


def test_an_accepted_spear_is_not_chosen_again_until_it_expires():
    sel = TargetSelector(SelectionRules(resend_radius_m=0.02, resend_after_s=0.2), HandEye.from_config(HandEyeConfig()),
                         Workspace())
    first = sel.choose([stem(1)], {}, time.monotonic(), 1).targets
    sel.accepted(first[0])
    again = sel.choose([stem(1, cut=(0.01, 0.0, 0.5))], {}, time.monotonic(), 2)
    assert again.targets == [] and again.skipped == {"already_sent": 1}
    time.sleep(0.25)
    assert len(sel.choose([stem(1)], {}, time.monotonic(), 3).targets) == 1
    assert replace(first[0]).target_id != sel.choose([stem(1)], {}, time.monotonic(), 4).targets[0].target_id


def test_metrics_text_is_prometheus_format():
    from ys3am_edge.runtime.metrics import render

    text = render({"ys3am_frames_total": 3, 'ys3am_errors_total{reason="x"}': 1, 'ys3am_errors_total{reason="y"}': 2,
                   "ys3am_link_up": 1})
    assert text.splitlines() == ["# TYPE ys3am_frames_total counter", "ys3am_frames_total 3",
                                 "# TYPE ys3am_errors_total counter", 'ys3am_errors_total{reason="x"} 1',
                                 'ys3am_errors_total{reason="y"} 2', "# TYPE ys3am_link_up gauge", "ys3am_link_up 1"]
