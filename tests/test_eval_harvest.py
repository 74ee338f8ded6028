"""`eval harvest`: the scoring on hand-made truth, and the whole loop on a tiny driving sequence
with the truth's masks."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from ys3am_edge.config import Config
from ys3am_edge.eval.harvest import (
    TruthSpear,
    lost_spears,
    on_mother_stalk,
    parse_seeds,
    run,
    run_many,
    score_target,
    spear_of_instances,
    summarise,
    why_missed,
)
from ys3am_edge.harvest.instance import Instance
from ys3am_edge.types import Detection

KEYS = {"sequences", "frames", "harvestable", "targets", "true_targets", "wrong_spear", "immature", "not_a_spear",
        "duplicates", "false_cut_rate", "harvest_recall", "cut_error_mm", "verified"}


def _spear(sid, x, y=0.0, length=0.2):
    base = np.array([x, y, -0.6])
    axis = base + np.outer(np.linspace(0.0, 1.0, 5), [0.0, 0.0, length])
    return TruthSpear(sid, base + [0.0, 0.0, 0.02], axis, length)


SPEARS = [_spear(1, 0.30), _spear(2, 0.40, length=0.08), _spear(3, 0.30, 0.10)]


def test_a_target_at_a_ripe_spears_cut_point_is_true():
    v = score_target([0.304, 0.0, -0.58], SPEARS, 0.14)
    assert v.kind == "true" and v.spear_id == 1 and v.error_m == pytest.approx(0.004, abs=1e-6)


def test_a_target_off_every_spear_is_not_a_spear():
    # 50 mm beside the axes of spears 1 and 3, far from spear 2: no axis within 30 mm
    v = score_target([0.30, 0.05, -0.55], SPEARS, 0.14)
    assert v.kind == "not_a_spear" and v.spear_id is None and v.error_m is None


def test_a_target_on_a_too_short_spear_is_immature_and_off_the_cut_point_is_wrong_spear():
    assert score_target([0.40, 0.0, -0.578], SPEARS, 0.14).kind == "immature"
    # on spear 1's axis but 60 mm above its cut point: a cut in the wrong place
    v = score_target([0.30, 0.0, -0.52], SPEARS, 0.14)
    assert v.kind == "wrong_spear" and v.spear_id == 1
    # the same place counts as true when the grade's minimum makes no spear too short and it is within 10 mm
    assert score_target([0.40, 0.0, -0.575], SPEARS, 0.05).kind == "true"


def test_a_wrong_spear_target_is_put_at_the_wrong_height_or_beside_the_spear():
    # 60 mm above spear 1's cut point, on its axis: the right spear, too high
    v = score_target([0.30, 0.0, -0.52], SPEARS, 0.14)
    assert v.kind == "wrong_spear" and v.along_m == pytest.approx(0.06, abs=1e-6) and v.across_m == pytest.approx(0.0)
    assert v.across_depth_m is None  # no camera given
    # 14 mm beside it at its cut height (86 mm from spear 3's axis): beside the spear; a camera 1 m
    # along +y sees that 14 mm along its line of sight (nearer), one along +x sees it sideways
    p = [0.30, 0.014, -0.58]
    v = score_target(p, SPEARS, 0.14, camera=[0.30, 1.0, -0.58])
    assert v.kind == "wrong_spear" and v.spear_id == 1
    assert v.along_m == pytest.approx(0.0, abs=1e-6) and v.across_m == pytest.approx(0.014, abs=1e-6)
    assert v.across_depth_m == pytest.approx(-0.014, abs=1e-6)
    assert score_target(p, SPEARS, 0.14, camera=[1.3, 0.0, -0.58]).across_depth_m == pytest.approx(0.0, abs=1e-6)
    assert score_target([0.30, 0.05, -0.55], SPEARS, 0.14).along_m is None  # on no spear: nothing to split

    def row(sid, kind, along, across, depth):
        return {"sequence": 0, "spear_id": sid, "kind": kind, "error_m": 0.0, "along_m": along, "across_m": across,
                "across_depth_m": depth}
    rows = [row(1, "wrong_spear", 0.06, 0.0, 0.0),  # too high
            row(3, "wrong_spear", -0.012, 0.005, 0.005),  # too low
            row(2, "wrong_spear", 0.002, 0.014, 0.013),  # beside, behind the axis: in depth, farther
            row(5, "wrong_spear", 0.001, 0.020, 0.004),  # beside, sideways in the image
            row(4, "true", 0.002, 0.0, 0.0)]
    split = summarise(rows, [{1, 3, 4}], 1, 10)["wrong_spear_split"]
    assert split == {"wrong_height": 2, "too_high": 1, "beside": 2, "beside_in_depth": 1, "beside_farther": 1,
                     "along_abs_p50_mm": 7.0, "across_p50_mm": 9.5}
    assert summarise(rows[4:], [{4}], 1, 10)["wrong_spear_split"]["along_abs_p50_mm"] is None


def test_a_false_target_on_a_mother_stalk_is_counted_apart_from_its_kind():
    stalk = np.array([[0.30, 0.05, -0.6], [0.32, 0.05, 0.9]])  # 50 mm beside spears 1 and 3, 1.5 m tall
    p = [0.30, 0.052, -0.57]
    assert score_target(p, SPEARS, 0.14).kind == "not_a_spear"
    assert on_mother_stalk(p, [stalk], SPEARS)
    assert not on_mother_stalk([0.30, 0.05, -0.55], [], SPEARS)  # no stalk in the frame
    # between a spear and a stalk, nearer the spear: the spear's
    assert not on_mother_stalk([0.30, 0.02, -0.57], [stalk], SPEARS)
    assert not on_mother_stalk([0.30, 0.10, -0.57], [stalk], SPEARS, tol_m=0.03)  # 48 mm from it
    rows = [{"sequence": 0, "spear_id": None, "kind": "not_a_spear", "error_m": None, "on_mother_stalk": True},
            {"sequence": 0, "spear_id": 2, "kind": "immature", "error_m": 0.01, "on_mother_stalk": True},
            {"sequence": 0, "spear_id": None, "kind": "not_a_spear", "error_m": None, "on_mother_stalk": False},
            {"sequence": 0, "spear_id": 1, "kind": "true", "error_m": 0.002}]
    assert summarise(rows, [{1}], 1, 10)["false_on_mother_stalks"] == 2


def test_the_summary_counts_duplicates_and_false_cuts():
    rows = [{"sequence": 0, "spear_id": 1, "kind": "true", "error_m": 0.002},
            {"sequence": 0, "spear_id": 1, "kind": "true", "error_m": 0.003},  # the same spear again
            {"sequence": 0, "spear_id": None, "kind": "not_a_spear", "error_m": None},
            {"sequence": 1, "spear_id": 1, "kind": "true", "error_m": 0.004}]  # another sequence's spear 1
    s = summarise(rows, [{1, 3}, {1}], 2, 20)
    assert KEYS <= set(s)
    assert s["targets"] == 4 and s["true_targets"] == 3 and s["duplicates"] == 1 and s["not_a_spear"] == 1
    assert s["false_cut_rate"] == 0.5 and s["harvestable"] == 3
    assert s["harvest_recall"] == pytest.approx(2 / 3, abs=1e-4)
    assert s["duplicates_after_missed_cut"] == 0  # the first cut on spear 1 was true: a second cut
    # several seeds: sequences named "SEED/Q", harvestable sets keyed alike, the same figures
    named = [{**r, "sequence": f"77/{r['sequence']}"} for r in rows]
    assert summarise(named, {"77/0": {1, 3}, "77/1": {1}}, 2, 20) == s
    # a target 16 mm off (the cut missed), then a true one on the same spear: still a duplicate and a
    # false cut, counted as a second try
    retry = [{"sequence": 0, "spear_id": 2, "kind": "wrong_spear", "error_m": 0.016},
             {"sequence": 0, "spear_id": 2, "kind": "true", "error_m": 0.003}]
    s = summarise(retry, [{2}], 1, 20)
    assert s["duplicates"] == 1 and s["duplicates_after_missed_cut"] == 1 and s["false_cut_rate"] == 1.0
    # the runtime's verdicts against what each cut did; targets without a verdict are left out
    cuts = [{"sequence": 0, "spear_id": k, "kind": "true", "error_m": 0.002, "verified": v, "cut_spears": c}
            for k, (v, c) in enumerate([(True, [1]), (True, []), (False, [3]), (False, []), (False, []),
                                        (None, [6])])]
    assert summarise(cuts, [set()], 1, 20)["verification_vs_truth"] == {
        "verified_cut": 1, "verified_nothing_cut": 1, "not_verified_cut": 1, "not_verified_nothing_cut": 2}


def test_the_rates_carry_their_95_percent_sampling_interval():
    from ys3am_edge.eval.harvest import wilson_interval

    lo, hi = wilson_interval(205, 243)  # the tuning set's recall: 84.4 %, about +-4.5 points
    assert lo < 205 / 243 < hi and 0.08 < hi - lo < 0.10
    assert wilson_interval(0, 50)[0] == 0.0 and wilson_interval(50, 50)[1] == 1.0
    assert wilson_interval(0, 0) is None
    wide, narrow = wilson_interval(8, 10), wilson_interval(800, 1000)
    assert wide[1] - wide[0] > 5 * (narrow[1] - narrow[0])  # ten targets say little
    rows = [{"sequence": 0, "spear_id": 1, "kind": "true", "error_m": 0.002},
            {"sequence": 0, "spear_id": None, "kind": "not_a_spear", "error_m": None}]
    s = summarise(rows, [{1, 2}], 1, 20)
    assert s["false_cut_rate_ci95"] == wilson_interval(1, 2) and s["harvest_recall_ci95"] == wilson_interval(1, 2)


def test_each_missed_spear_is_put_on_the_stage_that_lost_it():
    seen = {1: {"target": 2}, 2: {"radius_out_of_range": 3, "too_few_depth": 1}, 3: {"not_confirmed": 2,
            "low_score": 5}, 5: {"target": 1}, 7: {"target": 2, "not_confirmed": 1}}
    # 1: a true target (not missed); 2: only single-frame rejections; 3: passed them, never confirmed;
    # 4: never detected; 5: targeted, but not within the tolerance; 6: not harvestable
    got = why_missed(seen, targeted={1, 5}, true_hit={1}, harvestable={1, 2, 3, 4, 5})
    assert got == {"not_confirmed": 1, "not_detected": 1, "off_target": 1, "rejected:radius_out_of_range": 1}
    assert why_missed(seen, {1}, {1}, {1}) == {}
    assert lost_spears(seen, {1, 5}, {1}, {1, 2, 3, 4, 5}) == {
        2: "rejected:radius_out_of_range", 3: "not_confirmed", 4: "not_detected", 5: "off_target"}
    # 7: its instance was sent, but the target was scored on a neighbour (not in `targeted`)
    assert lost_spears(seen, {1}, {1}, {1, 7}) == {7: "target_on_another_spear"}


def test_instances_are_put_on_the_truth_spear_their_box_overlaps_most():
    truth = [{"id": 7, "visible_box": [10, 10, 20, 100]}, {"id": 8, "visible_box": [18, 10, 30, 100]},
             {"id": 9, "visible_box": None}]
    inst = [Instance(1, Detection((11, 12, 21, 98), 0.9)), Instance(2, Detection((19, 10, 30, 90), 0.8)),
            Instance(3, Detection((200, 10, 210, 90), 0.8)), Instance(4, None)]
    assert spear_of_instances(inst, truth) == {1: 7, 2: 8}
    assert spear_of_instances(inst, []) == {} and spear_of_instances([], truth) == {}


@pytest.fixture(scope="module")
def standing_true_masks():
    """One standing sequence (speed 0): the same view every frame, the loop on the truth's masks."""
    return run(Config(), seed=11, sequences=1, frames=8, speed_mps=0.0, true_masks=True)


def test_with_true_masks_a_standing_sequence_gives_targets_within_10_mm_and_no_duplicates(standing_true_masks):
    res, detail = standing_true_masks
    assert KEYS <= set(res) and {"p50", "p95"} <= set(res["cut_error_mm"])
    assert res["targets"] >= 1 and res["duplicates"] == 0
    assert res["true_targets"] == res["targets"] and res["false_cut_rate"] == 0.0
    assert all(t["error_m"] <= 0.010 for t in detail["targets"])
    assert len({t["spear_id"] for t in detail["targets"]}) == res["targets"]
    assert res["verified"] >= 1 and res["not_verified"] == 0  # cut spears are gone in the next frames
    assert res["verification_vs_truth"]["verified_cut"] == res["verified"]  # ... and each did cut its spear
    assert sum(res["missed"].values()) == res["harvestable"] - res["true_targets"]  # every miss has a stage
    assert len(detail["lost"]) == sum(res["missed"].values())
    assert all(t["true_length_m"] is not None for t in detail["targets"])  # a true target is on a spear
    # every rejected stem-frame is put on what it was: a harvestable spear, another spear, or none
    by = res["rejections_by_truth"]
    assert set(by) == set(res["rejections"]) and res["rejections"]
    assert all(sum(by[k].values()) == n for k, n in res["rejections"].items())
    # the truth's masks are all on true spears; too short ones are rejected as such, never as no spear
    assert all(v["no_spear"] == 0 for v in by.values())
    assert by.get("too_short_to_harvest", {}).get("harvestable", 0) == 0
    assert by["too_short_to_harvest"]["cut"] > 0  # the stubs of the spears cut, seen in the frames after


def test_with_true_boxes_the_segmenter_makes_the_masks_from_the_truths_boxes():
    """`true_boxes`: the detector is replaced by the truth's boxes (score 1), the shipped segmenter
    draws the masks: every instance has a box of a true spear and a mask that is not the true one."""
    from ys3am_edge.eval import harvest as H

    seen = []
    real = H.TruthBoxPerception.segment_instances

    def spy(self, rgb, dets):
        labels, inst = real(self, rgb, dets)
        seen.append((self.labels.copy(), labels, dets, inst))
        return labels, inst

    H.TruthBoxPerception.segment_instances = spy
    try:
        res, _ = run(Config(), seed=11, sequences=1, frames=2, speed_mps=0.0, true_boxes=True)
    finally:
        H.TruthBoxPerception.segment_instances = real
    assert res["masks"] == "true-box" and len(seen) == 2
    truth, labels, dets, inst = seen[0]
    assert dets and all(d.score == 1.0 for d in dets)
    boxes = {}
    for k in np.unique(truth[truth > 0]):
        v, u = np.nonzero(truth == k)
        boxes[(float(u.min()), float(v.min()), float(u.max() + 1), float(v.max() + 1))] = int(k)
    assert len({d.box_xyxy for d in dets}) == len(dets) and all(d.box_xyxy in boxes for d in dets)  # true boxes
    assert labels.dtype == np.uint16 and not np.array_equal(labels > 0, truth > 0)  # the segmenter's masks
    assert inst and all(i.detection in dets for i in inst)
    with pytest.raises(ValueError, match="choose one"):
        run(Config(), seed=11, sequences=1, frames=1, true_masks=True, true_boxes=True)


def test_the_cli_prints_the_json_keys_and_writes_the_report(tmp_path):
    out = tmp_path / "rep" / "REPORT.md"
    out.parent.mkdir()
    stale = tmp_path / "rep" / "REPORT-false-7.png"  # an earlier run's picture: not this report's
    stale.write_bytes(b"old")
    keep = tmp_path / "rep" / "OTHER-false-1.png"
    keep.write_bytes(b"another report's")
    r = subprocess.run([sys.executable, "-m", "ys3am_edge", "eval", "harvest", "--seed", "11", "--sequences", "1",
                        "--frames", "5", "--speed", "0", "--true-masks", "--json", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert KEYS <= set(res) and res["masks"] == "true" and res["frames"] == 5
    assert out.exists() and (tmp_path / "rep" / "REPORT-errors.png").stat().st_size > 1000
    text = out.read_text()
    assert "false_cut_rate" in text
    table = text.split("## Every target")[1].split("## False targets")[0]
    assert res["targets"] > 0 and table.count("\n| ") - 1 == res["targets"]  # one row a target, under the header
    assert "| true length (cm) | uncertainty (mm) |" in table
    assert not stale.exists() and keep.exists()
    assert sorted(p.name for p in out.parent.glob("REPORT-false-*.png")) == [
        f"REPORT-false-{i + 1}.png" for i in range(len(res["report"]) - 2)]


def test_bad_arguments_are_one_line_and_status_2():
    r = subprocess.run([sys.executable, "-m", "ys3am_edge", "eval", "harvest", "--grade", "premium"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--grade" in r.stderr
    r = subprocess.run([sys.executable, "-m", "ys3am_edge", "eval", "harvest", "--true-masks", "--true-boxes"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "choose one" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_false_target_picture_shows_the_target_its_detection_and_the_true_cut_points(tmp_path):
    """The overlay a person reads instead of the numbers: the red cross where the target was, the red
    box of the detection it came from with its score, the true cut points in green / yellow."""
    import cv2

    from ys3am_edge.eval.harvest import false_target_png
    from ys3am_edge.types import Intrinsics

    intr = Intrinsics(640, 480, 600.0, 600.0, 320.0, 240.0)
    item = {"color": np.zeros((480, 640, 3), np.uint8), "intrinsics": intr, "rot": np.eye(3),
            "truth_cut_points": [(3, np.array([0.05, 0.0, 0.5]), 0.20), (4, np.array([-0.05, 0.0, 0.5]), 0.08)],
            "position_m": [0.0, 0.0, 0.5], "box": (300.0, 100.0, 340.0, 260.0), "score": 0.68, "length_m": 0.21,
            "kind": "not_a_spear", "duplicate": False, "error_m": None, "spear_id": None, "sequence": 0,
            "frame": 7, "min_length_m": 0.14}
    path = tmp_path / "f.png"
    false_target_png(path, item)
    img = cv2.imread(str(path))  # BGR
    red = (img[:, :, 2] > 200) & (img[:, :, 1] < 60)
    assert red[240, 312:329].any() and red[100, 300:341].sum() > 30  # the cross and the box's top edge
    assert (img[:, :, 1] > 150)[235:246, 375:386].any()  # spear 3's ripe cut point, green, at u = 380
    item["box"] = None  # the detection is not in the frame any more: the picture still draws the rest
    false_target_png(path, item)
    assert not (cv2.imread(str(path))[:, :, 2] > 200)[100, 300:341].any()


def test_several_seeds_sum_as_one_run_and_each_seed_keeps_its_own_figures(tmp_path):
    """`--seeds` counts every target and every harvestable spear once, with the one-run definitions
    (a false cut rate over all targets, duplicates within a sequence), and the report names each
    sequence by its seed."""
    cfg = Config()
    single = [run(cfg, seed=s, sequences=1, frames=5, speed_mps=0.0, true_masks=True)[0] for s in (11, 12)]
    res, detail = run_many(cfg, [(11, 1), (12, 1)], frames=5, speed_mps=0.0, true_masks=True)
    for k in ("targets", "true_targets", "harvestable", "wrong_spear", "immature", "not_a_spear", "duplicates",
              "verified", "not_verified"):
        assert res[k] == sum(r[k] for r in single), k
    assert res["sequences"] == 2 and res["frames"] == 10 and res["seeds"] == "11:1,12:1"
    assert [p["seed"] for p in res["per_seed"]] == [11, 12]
    assert [p["targets"] for p in res["per_seed"]] == [r["targets"] for r in single]
    false = sum(round(r["false_cut_rate"] * r["targets"]) for r in single)
    assert res["false_cut_rate"] == (round(false / res["targets"], 4) if res["targets"] else 0.0)
    assert {t["sequence"] for t in detail["targets"]} <= {"11/0", "12/0"}
    assert res["targets"] > 0
    from ys3am_edge.eval.harvest import write_report
    text = write_report(tmp_path / "R.md", res, detail, "cmd")[0].read_text()
    assert "seeds 11:1,12:1" in text and "## Per seed" in text and "| 12/0 |" in text


def test_a_seed_list_is_read_or_refused_in_one_line():
    assert parse_seeds("78:4, 77 ,5050:12", 3) == [(78, 4), (77, 3), (5050, 12)]
    for bad in ("78:x", "78:0", "-1", "78,78:2", ""):
        with pytest.raises(ValueError):
            parse_seeds(bad, 3)
    r = subprocess.run([sys.executable, "-m", "ys3am_edge", "eval", "harvest", "--seeds", "78:x"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--seeds" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([sys.executable, "-m", "ys3am_edge", "eval", "harvest", "--seeds", "78", "--seed", "1"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "choose one" in r.stderr
