"""The field-frame tracker: confirmation after k consistent frames, length agreement, lower bounds."""

import numpy as np

from ys3am_edge.harvest.track import FieldTracker, Observation

UP = np.array([0.0, 0.0, 1.0])


def obs(length, key=1, base=(0.0, 0.0, 0.0), lower=False, lean_deg=0.0):
    a = np.radians(lean_deg)
    return Observation(key, np.array(base, float), np.array([np.sin(a), 0.0, np.cos(a)]), length, lower)


def test_confirmed_after_k_frames_whose_lengths_agree():
    t = FieldTracker(k=3, length_tol_m=0.04)
    states = [t.update([obs(0.20)])[1][1] for _ in range(3)]
    assert states == ["not_confirmed", "not_confirmed", "confirmed"]


def test_a_measured_length_far_from_the_track_is_not_counted():
    t = FieldTracker(k=3, length_tol_m=0.04)
    t.update([obs(0.20)])
    assert t.update([obs(0.30)])[1][1] == "inconsistent_length"
    assert t.update([obs(0.21)])[1][1] == "not_confirmed"  # two consistent so far


def test_a_lower_bound_counts_when_not_longer_than_the_track_and_never_sets_its_length():
    """A tip out of view gives a length that is only a lower bound: shorter than the track's is no
    disagreement, and it must not pull the median that later measured lengths are checked against."""
    t = FieldTracker(k=3, length_tol_m=0.04)
    t.update([obs(0.30)])
    assert t.update([obs(0.12, lower=True)])[1][1] == "not_confirmed"
    assert t.update([obs(0.31)])[1][1] == "confirmed"
    track = t.active[0]
    assert track.lengths == [0.30, 0.31]
    assert t.update([obs(0.40, lower=True)])[1][1] == "inconsistent_length"  # longer than it can be


def test_a_track_of_lower_bounds_only_confirms_and_a_later_measure_is_free():
    t = FieldTracker(k=2, length_tol_m=0.04)
    t.update([obs(0.10, lower=True)])
    assert t.update([obs(0.16, lower=True)])[1][1] == "confirmed"
    assert t.active[0].lengths == []
    assert t.update([obs(0.35)])[1][1] == "confirmed"  # the first measured length sets the track's


def test_a_neighbour_of_a_cut_spear_is_a_new_track_and_the_cut_spear_stays_sent():
    """A sent track takes what stands within sent_radius_m unless its length is off by more than
    twice the tolerance (a spear's own observations lie within ~1 cm and ~3 cm of length, p99), and
    up to radius_m only what agrees with its length: a neighbour from the same crown, 2.4 cm away and
    6 cm shorter, or 0.9 cm away and 9 cm shorter, starts its own track; the same spear seen 2.4 cm off
    with its own length stays sent."""
    t = FieldTracker(radius_m=0.03, k=1, sent_radius_m=0.015, length_tol_m=0.04)
    track, state = t.update([obs(0.20)])[1]
    assert state == "confirmed"
    t.mark_sent(track.track_id)
    assert t.update([obs(0.14, base=(0.009, 0.0, 0.0))])[1] == (track, "already_sent")  # near: 6 cm is fine
    assert t.update([obs(0.21, base=(0.024, 0.0, 0.0))])[1] == (track, "already_sent")  # its own length
    assert t.update([obs(0.23, base=(0.024, 0.0, 0.0), lower=True)])[1] == (track, "already_sent")  # <= 4 cm over
    other, state = t.update([obs(0.14, base=(0.024, 0.0, 0.0))])[1]
    assert other is not track and state == "confirmed"
    near, _ = t.update([obs(0.11, base=(0.0, 0.009, 0.0))])[1]
    assert near is not track  # close, but 9 cm shorter: another spear
    assert t.update([obs(0.21, base=(0.0, 0.035, 0.0))])[1][0] is not track  # beyond radius_m: never
    # one radius for all tracks (sent_radius_m = radius_m): the neighbour is swallowed by the sent track
    t2 = FieldTracker(radius_m=0.03, k=1)
    t2.mark_sent(t2.update([obs(0.20)])[1][0].track_id)
    assert t2.update([obs(0.14, base=(0.024, 0.0, 0.0))])[1][1] == "already_sent"


def test_a_sent_track_of_lower_bounds_keeps_what_is_at_least_that_long():
    """A spear whose tip was never in view is known only to be at least as long as its longest
    lower bound: a measured stem shorter than that by more than the tolerance is another spear."""
    t = FieldTracker(radius_m=0.03, k=1, sent_radius_m=0.015, length_tol_m=0.04)
    track = t.update([obs(0.25, lower=True)])[1][0]
    t.mark_sent(track.track_id)
    assert track.lengths == [] and track.at_least == 0.25
    assert t.update([obs(0.30, base=(0.005, 0.0, 0.0))])[1][0] is track  # longer: can be the same spear
    assert t.update([obs(0.12, base=(0.005, 0.0, 0.0))])[1][0] is not track  # 13 cm shorter: is not


def test_what_leans_differently_from_a_sent_spear_is_a_neighbour_not_that_spear():
    """A sent track takes an observation only when its axis agrees within sent_axis_deg: the cut
    spear is gone, and a neighbour from its crown leans another way (3.4-23 degrees, measured), while
    the same object seen again keeps its axis (within 2.6 degrees). Active tracks keep axis_deg."""
    t = FieldTracker(radius_m=0.03, axis_deg=25.0, k=1, sent_radius_m=0.015, length_tol_m=0.04, sent_axis_deg=5.0)
    track = t.update([obs(0.20)])[1][0]
    t.mark_sent(track.track_id)
    assert t.sent_track(track.track_id) is track
    assert t.update([obs(0.20, base=(0.005, 0.0, 0.0), lean_deg=2.0)])[1] == (track, "already_sent")
    other, state = t.update([obs(0.20, base=(0.005, 0.0, 0.0), lean_deg=9.0)])[1]
    assert other is not track and state == "confirmed"  # same place, same length, leaning 9 degrees
    # an active track still takes what leans up to axis_deg
    assert t.update([obs(0.20, base=(0.005, 0.0, 0.0), lean_deg=25.0)])[1][0] is other
    # without sent_axis_deg a sent track uses axis_deg: the 9-degree neighbour is swallowed
    t2 = FieldTracker(radius_m=0.03, axis_deg=25.0, k=1, sent_radius_m=0.015, length_tol_m=0.04)
    t2.mark_sent(t2.update([obs(0.20)])[1][0].track_id)
    assert t2.update([obs(0.20, base=(0.005, 0.0, 0.0), lean_deg=9.0)])[1][1] == "already_sent"


def test_the_sent_radius_is_15_mm_by_default_and_a_bad_one_is_refused(tmp_path):
    import pytest

    from firmware_bridge.client import Workspace
    from ys3am_edge.config import HandEyeConfig, load_config
    from ys3am_edge.errors import UserError
    from ys3am_edge.harvest.handeye import HandEye
    from ys3am_edge.harvest.select import SelectionRules, TargetSelector

    def tracker(toml: str) -> FieldTracker:
        f = tmp_path / "c.toml"
        f.write_text(toml)
        rules = SelectionRules.from_config(load_config(f).harvest)
        return TargetSelector(rules, HandEye.from_config(HandEyeConfig()), Workspace()).tracker

    t = tracker("[harvest]\ntrack_radius_m = 0.05\n")
    assert (t.radius_m, t.sent_radius_m) == (0.05, 0.015)
    assert abs(t.cos_sent_axis - np.cos(np.radians(5.0))) < 1e-12  # the default sent axis tolerance
    assert abs(tracker("[harvest]\ntrack_sent_axis_deg = 12.0\n").cos_sent_axis - np.cos(np.radians(12.0))) < 1e-12
    with pytest.raises(UserError, match="track_sent_axis_deg"):
        tracker("[harvest]\ntrack_sent_axis_deg = -1.0\n")
    t = tracker("[harvest]\ntrack_radius_m = 0.05\ntrack_sent_radius_m = 0.05\n")
    assert t.radius_m == t.sent_radius_m == 0.05
    with pytest.raises(UserError, match="track_sent_radius_m"):
        tracker("[harvest]\ntrack_sent_radius_m = 0.0\n")


def test_a_second_track_grown_beside_a_sent_one_on_the_same_spear_is_never_sent():
    """Two boxes on one spear in some frames grow two tracks side by side. When one is sent, the
    other (nearer its own observations than the sent track) must not confirm into a second cut:
    it is given to the sent track by the sent tracks' rule. A track begun after the sending is a
    crown neighbour and is left alone, as is a parallel track that the rule does not take."""
    t = FieldTracker(radius_m=0.03, k=3, sent_radius_m=0.015, length_tol_m=0.04, sent_axis_deg=5.0)
    a_base, b_base = (0.0, 0.0, 0.0), (0.011, 0.0, 0.0)  # B: a partial box's base, 11 mm off
    for frame in range(3):  # frame 0: the first box alone; then both boxes on the spear
        seen = [obs(0.20, key=1, base=a_base)] + ([obs(0.17, key=2, base=b_base)] if frame else [])
        states = t.update(seen)
    a, state_a = states[1]
    b, state_b = states[2]
    assert a is not b and state_a == "confirmed" and state_b == "not_confirmed"
    t.mark_sent(a.track_id)
    got = t.update([obs(0.17, key=2, base=b_base)])[2]
    assert got == (a, "already_sent")
    assert b not in t.active
    assert t.update([obs(0.17, key=2, base=b_base)])[2] == (a, "already_sent")  # and from now on
    # control: the same story with B leaning 10 degrees away (a crown neighbour): B confirms
    t = FieldTracker(radius_m=0.03, k=3, sent_radius_m=0.015, length_tol_m=0.04, sent_axis_deg=5.0)
    for frame in range(3):
        seen = [obs(0.20, key=1, base=a_base)] + ([obs(0.17, key=2, base=b_base, lean_deg=10)] if frame else [])
        states = t.update(seen)
    t.mark_sent(states[1][0].track_id)
    b, state = t.update([obs(0.17, key=2, base=b_base, lean_deg=10)])[2]
    assert state == "confirmed" and not b.sent


def test_a_neighbour_of_another_length_beyond_the_same_base_radius_starts_its_own_track():
    """A short spear's track must not swallow a taller neighbour 22 mm away: beyond `sent_radius_m`
    a disagreeing length is another spear; within it, the same spear measured wrong."""
    t = FieldTracker(radius_m=0.03, k=2, length_tol_m=0.04, sent_radius_m=0.015)
    t.update([obs(0.11)])
    t.update([obs(0.11)])
    tall = [t.update([obs(0.11, key=1), obs(0.28, key=2, base=(0.022, 0.0, 0.0))]) for _ in range(2)]
    assert tall[0][2][1] == "not_confirmed" and tall[1][2][1] == "confirmed"
    assert tall[1][2][0] is not tall[1][1][0]
    assert t.update([obs(0.28, key=3, base=(0.008, 0.0, 0.0))])[3][1] == "inconsistent_length"
    old = FieldTracker(radius_m=0.03, k=2, length_tol_m=0.04)  # no same-base radius: the old rule
    old.update([obs(0.11)])
    assert old.update([obs(0.28, key=2, base=(0.022, 0.0, 0.0))])[2][1] == "inconsistent_length"
