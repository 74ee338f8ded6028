"""Plausibility gates and targeting: one case per rejection code, two-ridge masks, and a property
test that no target leaves with a rejected status or outside the workspace."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.client import Workspace
from tests.spears import GRAVITY, PLANE, instance, spear
from ys3am_edge.config import HandEyeConfig
from ys3am_edge.harvest.gates import GateParams, Reason, check, geometry_reason
from ys3am_edge.harvest.handeye import HandEye
from ys3am_edge.harvest.instance import Instance, attach_stems, instances_from_labels, label_pixels, two_ridge_share
from ys3am_edge.harvest.select import Grade, SelectionRules, TargetSelector
from ys3am_edge.types import Detection, StemModel

GEOMETRY = ["empty_mask", "mask_too_small", "touches_border", "too_few_depth", "no_soil_plane",
            "axis_parallel_to_soil", "too_short", "base_too_far", "inconsistent_top", "no_width",
            "model_error:LinAlgError"]

# reason -> the instance that must be stopped with it, by the gates alone (plane and gravity given)
GATE_CASES = {
    Reason.NO_MODEL: lambda: instance(1, None),
    Reason.NO_DETECTION: lambda: instance(1, spear(), detection=False),
    Reason.LOW_SCORE: lambda: instance(1, spear(), score=0.39),
    Reason.SMALL_MASK: lambda: instance(1, spear(), pixels=119),
    Reason.MASK_OUTSIDE_BOX: lambda: instance(1, spear(), in_box=0.8),
    Reason.MERGED: lambda: instance(1, spear(), two_ridges=0.3),
    Reason.RADIUS_OUT_OF_RANGE: lambda: instance(1, spear(radii=(0.0001,) * 4)),  # a weed blade
    Reason.RADIUS_GROWS_TO_TIP: lambda: instance(1, spear(radii=(0.0024, 0.005, 0.008, 0.0106), cut_radius=0.005)),
    Reason.TAPER: lambda: instance(1, spear(length=0.06, radii=(0.012, 0.009, 0.005, 0.004))),
    Reason.NOT_STRAIGHT: lambda: instance(1, spear(bend_m=0.05)),
    Reason.BASE_OFF_SOIL: lambda: instance(1, spear(base_gap=0.06)),
    Reason.NOT_UPRIGHT: lambda: instance(1, spear(tilt_deg=50)),
}
# reasons decided after the gates (selection and tracking), tested below and in test_harvest.py
# (same_spear: test_two_instances_of_one_spear_in_a_frame_make_one_target_and_both_are_remembered)
LATER = {Reason.SOIL_NOT_LEVEL, Reason.TOO_SHORT_TO_HARVEST, Reason.THIN_BASE, Reason.UNCERTAIN_CUT_POINT,
         Reason.OUT_OF_REACH, Reason.NOT_CONFIRMED, Reason.AWAITING_BASE, Reason.INCONSISTENT_LENGTH,
         Reason.ALREADY_SENT, Reason.IN_FLIGHT, Reason.SAME_SPEAR, Reason.TRACK_TOO_SHORT}


def test_a_plausible_spear_passes_every_gate():
    assert check(instance(1, spear()), PLANE, GRAVITY, GateParams()) is None
    # within the limits: bent 12 deg, tilted 20 deg, radius 4.2-12.5 mm, a base 3 cm under what is seen
    for s in (spear(bend_m=0.005), spear(tilt_deg=20), spear(radii=(0.0125, 0.012, 0.011, 0.01)),
              spear(radii=(0.0045, 0.0044, 0.0043, 0.0042)), spear(base_gap=0.03)):
        assert check(instance(1, s), PLANE, GRAVITY, GateParams()) is None


@pytest.mark.parametrize("reason", sorted(GATE_CASES, key=lambda r: r.value), ids=lambda r: r.value)
def test_each_gate_rejects_with_its_own_code(reason):
    assert check(GATE_CASES[reason](), PLANE, GRAVITY, GateParams()) is reason


@pytest.mark.parametrize("status", GEOMETRY)
def test_a_geometry_rejection_keeps_its_code(status):
    inst = instance(1, StemModel(1, status))
    assert check(inst, PLANE, GRAVITY, GateParams()) is geometry_reason(status)
    assert geometry_reason(status).value == status.split(":")[0]


def test_every_reason_code_has_a_case():
    geometry = {geometry_reason(s) for s in GEOMETRY}
    assert set(Reason) == geometry | set(GATE_CASES) | LATER


def test_base_widening_measures_the_lowest_section_against_the_body():
    from ys3am_edge.harvest.gates import base_widening

    assert base_widening(spear()) == pytest.approx(0.008 / 0.0075)  # the head (top section) left out
    assert base_widening(spear(radii=(0.008, 0.007))) is None  # too few sections to say
    assert base_widening(spear(length=0.3, radii=(0.0125, 0.0072, 0.007, 0.0068, 0.006))) == pytest.approx(
        0.0125 / 0.0071)  # a short spear joined at the base of a tall one


def test_a_radius_outside_the_range_either_way():
    for radii in ((0.0035,) * 4, (0.014, 0.0135, 0.0133, 0.0132)):
        assert check(instance(1, spear(radii=radii)), PLANE, GRAVITY, GateParams()) is Reason.RADIUS_OUT_OF_RANGE
    loose = GateParams(min_radius_m=0.003, max_radius_m=0.02)
    assert check(instance(1, spear(radii=(0.0035,) * 4)), PLANE, GRAVITY, loose) is None


def test_a_base_floating_above_the_soil_plane_is_off_soil():
    assert check(instance(1, spear(base_lift=0.05)), PLANE, GRAVITY, GateParams()) is Reason.BASE_OFF_SOIL


def test_without_gravity_the_soil_normal_is_the_vertical():
    assert check(instance(1, spear(tilt_deg=50)), PLANE, None, GateParams()) is Reason.NOT_UPRIGHT
    assert check(instance(1, spear(tilt_deg=50)), None, None, GateParams()) is None  # nothing to judge by


def _bar(u0, v0, v1, w):
    vs, us = np.mgrid[v0:v1, u0:u0 + w]
    return us.ravel(), vs.ravel()


def test_two_parallel_spears_in_one_mask_show_two_ridges_one_spear_does_not():
    u1, v1 = _bar(100, 50, 250, 12)
    u2, v2 = _bar(120, 50, 250, 12)
    assert two_ridge_share(np.concatenate([u1, u2]), np.concatenate([v1, v2])) > 0.9
    assert two_ridge_share(u1, v1) == 0.0
    # a V: two spears from one crown, apart over most of their length
    rows = np.arange(50, 250)
    us = np.concatenate([np.concatenate([np.arange(10) + 100 - (r - 50) // 5, np.arange(10) + 100 + (r - 50) // 5])
                         for r in rows])
    vs = np.repeat(rows, 20)
    keep = np.unique(np.stack([us, vs], 1), axis=0)
    assert two_ridge_share(keep[:, 0], keep[:, 1]) > 0.5


def test_label_pixels_in_windows_are_the_pixels_of_the_whole_image():
    """The loop searches each label only in its crop window; it must find every pixel of it, in raster
    order, and nothing of a neighbour whose window overlaps."""
    rng = np.random.default_rng(5)
    labels = np.zeros((120, 160), np.uint16)
    windows = {}
    for k in range(1, 6):
        x0, y0 = int(rng.integers(0, 120)), int(rng.integers(0, 80))
        x1, y1 = x0 + int(rng.integers(5, 40)), y0 + int(rng.integers(5, 40))
        blob = rng.random((y1 - y0, x1 - x0)) < 0.6
        labels[y0:y1, x0:x1][blob[: labels[y0:y1, x0:x1].shape[0], : labels[y0:y1, x0:x1].shape[1]]] = k
        windows[k] = (x0, y0, min(x1, 160), min(y1, 120))
    full = label_pixels(labels)
    windowed = label_pixels(labels, windows)
    assert full.keys() == windowed.keys() and len(full) >= 4
    for k in full:
        assert np.array_equal(full[k][0], windowed[k][0]) and np.array_equal(full[k][1], windowed[k][1])


def test_instances_carry_their_detection_and_mask_and_join_their_stems():
    labels = np.zeros((300, 300), np.uint16)
    labels[50:250, 100:112] = 3
    labels[50:250, 200:212] = 5
    det = Detection((99.0, 49.0, 113.0, 251.0), 0.8)
    insts = instances_from_labels(labels, {3: det})
    assert [(i.label, i.score, i.mask.pixels, i.mask.in_box) for i in insts] == [(3, 0.8, 2400, 1.0),
                                                                                (5, None, 2400, 1.0)]
    joined = attach_stems(insts, [StemModel(5, "ok"), StemModel(3, "too_short"), StemModel(9, "ok")])
    assert [(i.label, i.stem.stem_id, i.detection is det) for i in joined] == [(3, 3, True), (5, 5, False),
                                                                             (9, 9, False)]


def selector(**kw):
    rules = SelectionRules(**{"confirm_frames": 1, **kw})
    return TargetSelector(rules, HandEye.from_config(HandEyeConfig()), Workspace())


def test_a_frame_whose_soil_is_not_level_gives_no_target():
    wall = np.array([0.0, 0.0, -1.0, 0.5])  # a plane facing the camera: a person, a film
    choice = selector().choose([instance(1, spear())], time.monotonic(), 1, wall, GRAVITY)
    assert choice.targets == [] and choice.reasons == {1: Reason.SOIL_NOT_LEVEL}


def test_selection_reasons_after_the_gates():
    sel = selector(grade=Grade("domestic", 0.25, 0.28, 0.010), max_cut_uncertainty_m=0.02)
    cases = {1: (spear(length=0.20), Reason.TOO_SHORT_TO_HARVEST),
             2: (spear(length=0.26, radii=(0.0048, 0.0046, 0.0045, 0.0044)), Reason.THIN_BASE),
             3: (spear(length=0.26, unc=0.03), Reason.UNCERTAIN_CUT_POINT),
             4: (spear(length=0.26, z=1.5), Reason.OUT_OF_REACH)}
    choice = sel.choose([instance(k, s) for k, (s, _) in cases.items()], time.monotonic(), 1, PLANE, GRAVITY)
    assert choice.reasons == {k: r for k, (_, r) in cases.items()}


def test_a_spear_is_a_target_after_k_consistent_frames_and_inconsistent_lengths_do_not_count():
    sel = selector(confirm_frames=3, track_length_tolerance_m=0.04)
    seen = []
    for length in (0.2, 0.2, 0.3, 0.2):  # the third frame's 30 cm is not this spear's length
        c = sel.choose([instance(1, spear(length=length))], time.monotonic(), 1, PLANE, GRAVITY)
        seen.append(c.reasons.get(1, "target") if not c.targets else "target")
    assert seen == [Reason.NOT_CONFIRMED, Reason.NOT_CONFIRMED, Reason.INCONSISTENT_LENGTH, "target"]
    assert c.targets[0].extras["base_widening"] == pytest.approx(0.008 / 0.0075)  # the shape travels along


def test_a_spear_whose_base_is_hidden_waits_for_a_view_of_it_or_for_more_frames():
    """Confirmed after 2 frames; with its base hidden it waits up to 3 more consistent frames, and goes
    at once from the first view that shows the base."""
    def run(base_gaps, extra=3):
        sel = selector(confirm_frames=2, inferred_base_extra_frames=extra)
        seen = []
        for gap in base_gaps:
            c = sel.choose([instance(1, spear(base_gap=gap))], time.monotonic(), 1, PLANE, GRAVITY)
            seen.append("target" if c.targets else c.reasons[1])
            for t in c.targets:
                sel.accepted(t)
        return seen

    hidden, shown = 0.03, 0.0
    assert run([hidden] * 6) == [Reason.NOT_CONFIRMED] + [Reason.AWAITING_BASE] * 3 + ["target", Reason.ALREADY_SENT]
    assert run([hidden, hidden, shown]) == [Reason.NOT_CONFIRMED, Reason.AWAITING_BASE, "target"]
    assert run([shown, shown]) == [Reason.NOT_CONFIRMED, "target"]
    assert run([hidden, hidden], extra=0) == [Reason.NOT_CONFIRMED, "target"]


def test_odometry_places_spears_in_the_field_frame():
    """Driving along +x at 5 mm a frame: the spear moves -5 mm a frame in the robot frame and stays one
    track; without odometry, the same moving spear would be new tracks and never confirmed."""
    for odo, expect in ((True, 1), (False, 0)):
        sel = selector(confirm_frames=5, track_radius_m=0.01)
        got = []
        for k in range(12):
            c = sel.choose([instance(1, spear(x=0.1 - 0.005 * k))], time.monotonic(), k, PLANE, GRAVITY,
                           (0.005 * k, 0.0, 0.0) if odo else None)
            for t in c.targets:
                got.append(t)
                sel.accepted(t)
        assert len(got) == expect


radius = st.floats(0.0001, 0.03)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.floats(-0.6, 0.6), st.floats(0.1, 1.5), st.floats(0.02, 0.45),
                          st.tuples(radius, radius, radius, radius), st.floats(0, 80), st.floats(0, 0.06),
                          st.floats(0, 0.1), st.floats(0, 1), st.integers(0, 3000), st.floats(0, 1),
                          st.floats(0, 1), st.sampled_from(["ok", "ok", "ok", "touches_border", "too_short"]),
                          st.booleans()), min_size=1, max_size=8))
def test_property_no_target_leaves_rejected_or_outside_the_workspace(specs):
    sel = selector(grade=Grade("custom", 0.0, 1.0, 0.0))
    ws = Workspace()
    insts = []
    for k, (x, z, ln, radii, tilt, bend, gap, score, px, in_box, ridges, status, det) in enumerate(specs):
        s = spear(x=x, z=z, length=ln, radii=radii, tilt_deg=tilt, bend_m=bend, base_gap=gap, status=status)
        insts.append(instance(k + 1, s, score=score, pixels=px, in_box=in_box, two_ridges=ridges, detection=det))
    by_label = {i.label: i for i in insts}
    for _ in range(2):  # the second frame: everything is already sent
        choice = sel.choose(insts, time.monotonic(), 1, PLANE, GRAVITY)
        for t in choice.targets:
            inst: Instance = by_label[t.extras["stem_id"]]
            assert inst.stem.ok and inst.detection is not None
            assert check(inst, PLANE, GRAVITY, sel.rules.gates) is None
            assert ws.contains(t.position_m)
            assert t.confidence == inst.detection.score >= sel.rules.min_confidence
            sel.accepted(t)
        assert len(choice.targets) + sum(choice.skipped.values()) == len(insts)
    assert choice.targets == []
