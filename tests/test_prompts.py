"""`train prompts`: the runtime detector's boxes over training images, each with its target
(train/prompts.py). No torch: the detector runs on ONNX Runtime."""

import json

import numpy as np
import pytest

from ys3am_edge.cli import main
from ys3am_edge.errors import UserError
from ys3am_edge.train.prompts import NEGATIVE_SHARE, box_records, image_key, read_prompts, trainable


def test_a_box_on_a_label_is_matched_a_box_on_no_spear_is_a_negative_the_rest_untrained():
    labels = np.zeros((100, 200), np.uint16)
    labels[10:90, 20:30] = 1  # a labelled spear
    labels[10:90, 100:110] = 2  # a spear too hidden to be labelled (in the instance image only)
    label_boxes = np.array([[20, 10, 30, 90]], float)
    boxes = np.array([[19, 12, 31, 85],  # the labelled spear, cut short: IoU > 0.5
                      [150, 5, 170, 95],  # nothing there (a mother stalk)
                      [98, 10, 112, 90]], float)  # the unlabelled spear
    recs = box_records(boxes, np.array([0.9, 0.8, 0.7]), label_boxes, (100, 200), labels)
    assert [r["match"] for r in recs] == [0, -1, -1]
    assert recs[1]["spear_share"] == 0.0 and recs[2]["spear_share"] > 0.5
    assert [trainable(r) for r in recs] == [True, True, False]
    assert recs[0]["box"] == pytest.approx([19 / 200, 12 / 100, 31 / 200, 85 / 100])
    # a photo has no instance image: an unmatched box is never taken for a negative
    photo = box_records(boxes, np.array([0.9, 0.8, 0.7]), label_boxes, (100, 200), None)
    assert [r["spear_share"] for r in photo] == [None] * 3
    assert [trainable(r) for r in photo] == [True, False, False]
    # a stricter match leaves the short box untrained too
    assert box_records(boxes[:1], np.array([0.9]), label_boxes, (100, 200), labels, match_iou=0.95)[0]["match"] == -1
    assert 0 < NEGATIVE_SHARE < 0.5


def test_train_prompts_writes_the_shipped_detectors_boxes_for_simulated_frames(tmp_path, capsys):
    sim = tmp_path / "sim"
    assert main(["sim", "render", "--count", "2", "--seed", "11", "--out", str(sim), "--workers", "1"]) == 0
    out = tmp_path / "prompts.json"
    capsys.readouterr()
    assert main(["train", "prompts", "--data", str(sim / "yolo"), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    data = json.loads(out.read_text())
    assert summary["images"] == 2 == len(data["images"])
    assert data["conf"] == summary["conf"] > 0.3  # the card's operating threshold, as the runtime runs it
    recs = [r for v in data["images"].values() for r in v]
    assert summary["boxes"] == len(recs) > 0
    assert all(r["spear_share"] is not None for r in recs)  # the sim frames' instance images were found
    assert summary["matched"] == sum(r["match"] >= 0 for r in recs)
    for key in data["images"]:
        assert key == image_key(key)  # absolute, so --data may be spelt differently
    assert read_prompts(out).keys() == data["images"].keys()


def test_a_file_that_is_not_prompts_is_refused(tmp_path):
    bad = tmp_path / "x.json"
    bad.write_text(json.dumps({"images": {"a.png": [{"box": [0, 0, 1]}]}}))
    with pytest.raises(UserError, match="not a `train prompts` file"):
        read_prompts(bad)
    with pytest.raises(UserError, match="not a `train prompts` file"):
        read_prompts(tmp_path / "missing.json")


def test_stalk_sections_are_spear_sized_boxes_on_the_stalks_stem_never_on_its_fronds():
    from ys3am_edge.train.prompts import STALK_BOX_PX, stalk_sections

    neg = np.zeros((480, 640), np.uint16)
    neg[200:470, 300:306] = 1  # a stem, 6 px wide
    neg[20:200, 200:420] = 1  # its fronds above, wide
    for y in range(150, 450):  # a leaning stem: a wide box, a stem's width of pixels per row
        neg[y, 400 + (y - 150) // 2: 406 + (y - 150) // 2] = 3
    neg[400:405, 50:52] = 2  # a speck: too few pixels to box
    boxes = stalk_sections(neg, np.random.default_rng(0), 30)
    upright = boxes[boxes[:, 0] < 390]
    leaning = boxes[boxes[:, 0] >= 390]
    assert len(upright) >= 5 and len(leaning) >= 5
    assert (upright[:, 1] >= 120).all()  # the fronds' rows are never boxed whole
    assert (upright[:, 0] >= 300).all() and (upright[:, 2] <= 306).all()
    assert (leaning[:, 2] - leaning[:, 0] > 20).any()  # the leaning stem is boxed as it leans
    assert (boxes[:, 3] - boxes[:, 1] <= STALK_BOX_PX[1]).all()
    assert len(stalk_sections(neg, np.random.default_rng(0), 0)) == 0
