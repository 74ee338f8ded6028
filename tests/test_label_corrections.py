"""Label-corrected precision: reviewed false positives that are unlabelled spears count as correct,
unreviewed ones stay errors; the review file is checked."""

import json
from pathlib import Path

import numpy as np
import pytest

from ys3am_edge.data import Dataset, Sample
from ys3am_edge.errors import UserError
from ys3am_edge.eval.corrections import corrected_precision, false_positive_list, read_corrections
from ys3am_edge.eval.detect import DetectRun, ImageResult


def _run():
    ds = Dataset([Sample(Path("a.jpg")), Sample(Path("b.jpg"))], [], "test")
    gt = np.array([[10, 10, 20, 90]], float)
    boxes = np.array([[10, 10, 20, 90], [40, 10, 50, 90], [70, 10, 80, 90]], float)  # one TP, two FP
    a = ImageResult(0, 100, 100, boxes, np.array([0.9, 0.8, 0.7]), gt)
    b = ImageResult(1, 100, 100, np.array([[0, 0, 5, 5]], float), np.array([0.6]), np.zeros((0, 4)))
    return DetectRun(ds, [a, b])


def test_listed_false_positives_are_reviewable_and_counted():
    run = _run()
    fps = false_positive_list(run, 0.5, 0.5)
    assert [(f["image"], f["verdict"]) for f in fps] == [("a.jpg", None), ("a.jpg", None), ("b.jpg", None)]
    fps[0]["verdict"] = "spear"  # the box at x 40..50 is an unlabelled spear
    fps[1]["verdict"] = "not_spear"
    res = corrected_precision(run, fps, 0.5, 0.5)
    assert res["fp_unlabelled_spears"] == 1 and res["fp_remaining"] == 2 and res["detections"] == 4
    assert res["corrected_precision"] == pytest.approx(2 / 4)
    only_a = [f for f in fps if f["image"] == "a.jpg"]
    assert corrected_precision(run, only_a, 0.5, 0.5)["fp_in_unreviewed_images"] == 1  # b.jpg not reviewed
    # A higher threshold drops the unlabelled-spear detection (0.8) and the rest: 1 of 1 correct.
    assert corrected_precision(run, fps, 0.5, 0.85)["corrected_precision"] == 1.0


def test_bad_corrections_file_is_one_clear_error(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"false_positives": [{"image": "a.jpg", "box": [0, 0, 1], "verdict": "spear"}]}))
    with pytest.raises(UserError, match="entry 0"):
        read_corrections(p)
    p.write_text("[1, 2]")
    with pytest.raises(UserError, match="expected"):
        read_corrections(p)


def test_review_sheets_number_every_listed_false_positive(tmp_path):
    import cv2

    from ys3am_edge.cli import main

    (tmp_path / "d" / "images").mkdir(parents=True)
    (tmp_path / "d" / "labels").mkdir()
    cv2.imwrite(str(tmp_path / "d" / "images" / "a.jpg"), np.full((100, 100, 3), 200, np.uint8))
    (tmp_path / "d" / "labels" / "a.txt").write_text("0 0.1 0.1 0.2 0.1 0.2 0.9 0.1 0.9\n")
    fps = [{"image": "a.jpg", "box": [0.4, 0.1, 0.5, 0.9], "score": 0.6, "verdict": None}] * 25
    (tmp_path / "fp.json").write_text(json.dumps({"false_positives": fps}))
    assert main(["eval", "review", "--fps", str(tmp_path / "fp.json"), "--data", str(tmp_path / "d"),
                 "--out", str(tmp_path / "rev")]) == 0
    sheets = sorted((tmp_path / "rev").glob("review-*.png"))
    assert len(sheets) == 2  # 24 per sheet: 25 entries need two
    first = cv2.imread(str(sheets[0]))
    assert first.shape == (3 * 240, 8 * 160, 3)
    b, g, r = first[..., 0].astype(int), first[..., 1].astype(int), first[..., 2].astype(int)
    assert ((b < 40) & (abs(g - 191) < 30) & (r > 220)).any()  # the amber detection box is drawn
    assert ((b > 220) & (g < 40) & (r > 220)).any()  # and the magenta label
    (tmp_path / "bad.json").write_text("{}")
    assert main(["eval", "review", "--fps", str(tmp_path / "bad.json"), "--data", str(tmp_path / "d"),
                 "--out", str(tmp_path / "rev2")]) == 2


def test_missing_teacher_is_one_line_exit_2(tmp_path, capsys):
    from ys3am_edge.cli import main

    assert main(["train", "ignore-regions", "--teacher", str(tmp_path / "none.onnx"), "--data", str(tmp_path),
                 "--out", str(tmp_path / "o.json")]) == 2
    assert "--teacher" in capsys.readouterr().err


def test_bad_ignore_file_is_a_clear_error(tmp_path):
    pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    from ys3am_edge.train.detector import read_ignore

    p = tmp_path / "ign.json"
    p.write_text("not json")
    with pytest.raises(UserError, match="not a readable JSON"):
        read_ignore(str(p))
    p.write_text(json.dumps({"regions": [1, 2]}))
    with pytest.raises(UserError, match="expected"):
        read_ignore(str(p))
    p.write_text(json.dumps({"regions": {}, "pseudo": [[0.1, 0.1, 0.2, 0.9]]}))  # pseudo labels not per image
    with pytest.raises(UserError, match="expected"):
        read_ignore(str(p))
    assert read_ignore("").regions == {} and read_ignore("").pseudo == {}


def test_teacher_splits_unexplained_detections_into_pseudo_labels_and_ignore_regions(tmp_path, frames):
    """The shipped detector as teacher on unlabelled frames: every detection it makes at --conf is
    unexplained; the surest become pseudo labels, the rest ignore regions, and the trainer's loader
    trains the pseudo ones as spears and the rest as no-loss boxes."""
    pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    import cv2

    from ys3am_edge.data import read_any
    from ys3am_edge.perception.detector import Detector
    from ys3am_edge.train.detector import _one, read_ignore
    from ys3am_edge.train.teacher import ignore_regions

    (tmp_path / "d" / "images").mkdir(parents=True)
    for i, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / "d" / "images" / f"{i}.png"), cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR))
    model = Path(__file__).parents[1] / "models" / "ys3am-lite0-320-int8.onnx"
    det = Detector.open(model, conf=0.3, require_card=False)
    scores = {str(tmp_path / "d" / "images" / f"{i}.png"): sorted(d.score for d in det(f.color))
              for i, f in enumerate(frames)}
    n_sure = sum(s >= 0.6 for v in scores.values() for s in v)
    n_all = sum(len(v) for v in scores.values())
    assert 0 < n_sure < n_all  # the frames give both kinds
    with pytest.raises(UserError, match="below --conf"):
        ignore_regions(str(tmp_path / "d"), model, tmp_path / "t.json", conf=0.3, pseudo_conf=0.2)
    summary = ignore_regions(str(tmp_path / "d"), model, tmp_path / "t.json", conf=0.3, pseudo_conf=0.6)
    assert summary["pseudo_labels"] == n_sure and summary["ignore_regions"] == n_all - n_sure
    labels = read_ignore(str(tmp_path / "t.json"))
    assert sum(map(len, labels.pseudo.values())) == n_sure
    plain = ignore_regions(str(tmp_path / "d"), model, tmp_path / "p.json", conf=0.3)
    assert plain["pseudo_labels"] == 0 and plain["ignore_regions"] == n_all
    import random

    for s in read_any(str(tmp_path / "d")).samples:
        _, boxes, ign, *_ = _one(s, 320, random.Random(0), False, labels)
        assert len(boxes) == len(labels.pseudo.get(str(s.image), []))  # no label of its own: only pseudo
        assert len(ign) == len(labels.regions.get(str(s.image), []))
