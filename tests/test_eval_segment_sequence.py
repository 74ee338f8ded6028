"""The segmenter on sequences: what the loop reads from a mask (base, tip, width) against the truth,
and how much it jumps between frames."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from ys3am_edge.eval.segment_sequence import MaskReading, read_mask, summarise_readings, text_summary

SEG = Path(__file__).resolve().parents[1] / "models" / "ys3am-seg5-lite0-64-int8.onnx"


def _bar(rows: tuple[int, int], cols: tuple[int, int], shape=(60, 40)) -> np.ndarray:
    m = np.zeros(shape, bool)
    m[rows[0]:rows[1], cols[0]:cols[1]] = True
    return m


def test_a_mask_that_stops_above_the_base_and_is_half_as_wide_reads_so():
    truth = _bar((10, 50), (10, 20))
    mask = _bar((12, 44), (10, 15))  # starts 2 rows below the tip, ends 6 rows above the base
    r = read_mask(mask, truth)
    assert r.base_short_px == 6.0 and r.tip_short_px == 2.0
    assert r.width_ratio == 0.5
    assert abs(r.iou - (32 * 5) / (40 * 10)) < 1e-9


def test_a_mask_that_bleeds_past_both_ends_reads_negative_and_an_empty_one_misses_the_spear():
    truth = _bar((10, 50), (10, 20))
    r = read_mask(_bar((5, 55), (8, 22)), truth)
    assert r.base_short_px == -5.0 and r.tip_short_px == -5.0 and r.width_ratio == 1.4
    empty = read_mask(np.zeros_like(truth), truth)
    assert empty == MaskReading(0.0, 40.0, 40.0, 0.0)
    assert read_mask(truth, np.zeros_like(truth)) is None


def test_jumps_are_taken_between_consecutive_frames_of_one_spear_only():
    a = MaskReading(0.9, 0.0, 0.0, 1.0)
    b = MaskReading(0.8, 4.0, 1.0, 0.8)
    far = MaskReading(0.8, 40.0, 1.0, 0.8)
    res = summarise_readings({(1, 0, 1): [(0, a), (1, b), (5, far)], (1, 0, 2): [(3, b), (4, a)]})
    assert res["spear_frames"] == 5 and res["spears"] == 2
    assert res["jump_pairs"] == 2  # frames 1 -> 5 is no pair
    assert res["jumps"]["base_short_px"]["p50"] == 4.0
    assert abs(res["jumps"]["width_ratio"]["p50"] - 0.2) < 1e-9
    assert res["base_short_over_5px"] == 0.2


def test_the_cli_reads_the_shipped_segmenter_on_a_short_drive():
    out = subprocess.run([sys.executable, "-m", "ys3am_edge", "eval", "segment", "--model", str(SEG),
                          "--sequences", "5050:1", "--frames", "3", "--json"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["spear_frames"] > 0 and res["jump_pairs"] > 0
    text = subprocess.run([sys.executable, "-m", "ys3am_edge", "eval", "segment", "--model", str(SEG),
                           "--sequences", "5050:1", "--frames", "1"], capture_output=True, text=True, timeout=600)
    assert text.returncode == 0 and "true boxes:" in text.stdout and "(0 pairs)" in text.stdout
    # the shipped segmenter on true boxes: most of each spear, about its width
    assert res["mask_miou"] > 0.5
    assert 0.5 < res["width_ratio"]["p50"] < 1.5


def test_the_cli_wants_exactly_one_of_data_or_sequences():
    for extra in ([], ["--data", "x", "--sequences", "5050:1"]):
        out = subprocess.run([sys.executable, "-m", "ys3am_edge", "eval", "segment", "--model", str(SEG), *extra],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 2
        assert "--data" in out.stderr and "--sequences" in out.stderr


def test_the_text_line_says_n_a_where_a_figure_could_not_be_taken():
    one = summarise_readings({(1, 0, 1): [(0, MaskReading(0.9, 1.0, 0.0, float("nan")))]})
    assert one["jumps"]["base_short_px"] is None and one["width_ratio"] is None
    line = text_summary({**one, "boxes": "true"})
    assert "1 spear-frames of 1 spears" in line and "width ratio p10/p50/p90 n/a/n/a/n/a" in line
    assert "(0 pairs): base n/a/n/a px" in line
    none = text_summary({**summarise_readings({}), "boxes": "detected", "boxes_matched": 0.0})
    assert none.startswith("detected boxes (0.0 %") and "no spear-frames" in none


def test_detections_are_matched_to_spears_by_score_each_spear_once():
    from ys3am_edge.eval.segment_sequence import match_boxes

    truth = np.array([[0, 0, 10, 40], [30, 0, 40, 40]], float)
    dets = np.array([[0, 0, 10, 38], [1, 0, 11, 40], [30, 10, 40, 40], [60, 0, 70, 40]], float)
    # the surer of the two boxes on the first spear takes it; the other finds no free spear
    assert match_boxes(dets, np.array([0.6, 0.9, 0.8, 0.7]), truth) == {1: 0, 2: 1}
    assert match_boxes(dets[:0], np.zeros(0), truth) == {}


def test_with_detected_boxes_the_cli_says_what_share_of_the_spears_had_one():
    out = subprocess.run([sys.executable, "-m", "ys3am_edge", "eval", "segment", "--model", str(SEG),
                          "--sequences", "77:1", "--frames", "3", "--detected-boxes", "--json"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["boxes"] == "detected" and 0.0 < res["boxes_matched"] <= 1.0 and res["spear_frames"] > 0
    bad = subprocess.run([sys.executable, "-m", "ys3am_edge", "eval", "segment", "--model", str(SEG), "--data",
                          "x", "--detected-boxes"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_a_bad_seed_list_or_a_missing_model_is_one_line_and_status_2(tmp_path):
    for args, said in ((["--model", str(SEG), "--sequences", "5050:x"], "--sequences"),
                       (["--model", str(SEG), "--sequences", "5050:1,5050:2"], "twice"),
                       (["--model", str(tmp_path / "none.onnx"), "--sequences", "5050:1"], "no such file")):
        out = subprocess.run([sys.executable, "-m", "ys3am_edge", "eval", "segment", *args],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1 and said in out.stderr
