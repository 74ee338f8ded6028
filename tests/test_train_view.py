"""Training for the tiled view: `train detector --view-width` draws part of the samples at the scale
one tile of `models.detector_view_width_px` sees, cropped to the model's size."""

import random

import numpy as np
import pytest

from ys3am_edge.cli import main


def _one_stalk(tmp_path):
    import cv2

    from ys3am_edge.data import read_any

    (tmp_path / "d" / "images").mkdir(parents=True)
    img = np.full((100, 200, 3), 40, np.uint8)
    img[10:90, 100:104] = (0, 250, 0)
    cv2.imwrite(str(tmp_path / "d" / "images" / "a.png"), img)
    samples = read_any(str(tmp_path / "d")).samples
    return samples, {str(samples[0].image): [[0.5, 0.1, 0.52, 0.9]]}


def test_view_canvas_gives_the_tiles_scale():
    pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    from ys3am_edge.perception.postprocess import Tiles
    from ys3am_edge.train.detector import view_canvas

    for h, w in ((480, 640), (640, 480), (720, 1280), (300, 300)):
        canvas = view_canvas(h, w, 480)
        assert canvas / max(h, w) == pytest.approx(Tiles.plan((h, w), 480, 320, None).scale, rel=0.01)


def test_view_samples_are_crops_at_the_views_scale(tmp_path):
    pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    from ys3am_edge.train.detector import TeacherLabels, TrainConfig, _load

    samples, neg = _one_stalk(tmp_path)
    labels = TeacherLabels(negatives=neg)
    # the 80-row stalk of a 200 px wide image: 25.6 rows at the single pass (64 / 200), 38.4 at a view of 96
    heights = {0: [], 96: []}
    for view in heights:
        cfg = TrainConfig(size=64, mosaic=0.0, view_width=view, view_prob=1.0)
        for seed in range(40):
            x, _, _, n, *_ = _load(samples, 0, cfg, random.Random(seed), True, labels)
            assert x.shape == (3, 64, 64)
            for x0, y0, x1, y1 in n:
                if 0.5 < y0 and y1 < 63.5:  # the whole stalk in the crop
                    heights[view].append(y1 - y0)
                    # the box still holds the stalk
                    col = (x[1] - x[0])[int(np.ceil(y0)) + 1:int(y1) - 1, int(np.floor(x0)):int(np.ceil(x1))]
                    assert col.max(axis=1).min() > 0.05  # grey is 0
    assert heights[96] and heights[0]
    assert 38.4 * 0.85 - 0.5 <= min(heights[96]) and max(heights[96]) <= 38.4 * 1.15 + 0.5
    assert max(heights[0]) <= 25.6 * 1.4 + 0.5
    assert np.median(heights[96]) > np.median(heights[0]) * 1.2
    # a share of 0 never draws the view's scale; validation (no augmentation) never does either
    cfg = TrainConfig(size=64, mosaic=0.0, view_width=96, view_prob=0.0)
    for seed in range(10):
        _, _, _, n, *_ = _load(samples, 0, cfg, random.Random(seed), True, labels)
        assert all(y1 - y0 <= 25.6 * 1.4 + 0.5 for _, y0, _, y1 in n)
    cfg = TrainConfig(size=64, mosaic=0.0, view_width=96, view_prob=1.0)
    _, _, _, n, *_ = _load(samples, 0, cfg, random.Random(0), False, labels)
    assert n[0][3] - n[0][1] == pytest.approx(25.6, abs=0.1)


def test_a_view_as_wide_as_the_input_draws_the_single_pass_scale_mildly_zoomed(tmp_path):
    """A single-pass model trained for its own scale (`--size 448 --view-width 448`): the view's
    samples keep the letterbox scale (25.6 rows) within the view's mild zoom, not the 0.6-1.4 range."""
    pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    from ys3am_edge.train.detector import TeacherLabels, TrainConfig, _load

    samples, neg = _one_stalk(tmp_path)
    labels = TeacherLabels(negatives=neg)
    for view, lo, hi in ((64, 0.85, 1.15), (0, 0.6, 1.4)):
        cfg = TrainConfig(size=64, mosaic=0.0, view_width=view, view_prob=1.0)
        heights = []
        for seed in range(60):
            _, _, _, n, *_ = _load(samples, 0, cfg, random.Random(seed), True, labels)
            heights += [y1 - y0 for _, y0, _, y1 in n if 0.5 < y0 and y1 < 63.5]
        assert heights
        assert 25.6 * lo - 0.5 <= min(heights) and max(heights) <= 25.6 * hi + 0.5
        if view:
            assert max(heights) - min(heights) < 25.6 * 0.3 + 1.0
        else:  # the wide zoom is drawn: some samples leave the mild range
            assert min(heights) < 25.6 * 0.85 - 0.5 or max(heights) > 25.6 * 1.15 + 0.5


def test_train_detector_view_width_option_runs_and_refuses_bad_values(tmp_path):
    pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    sim = tmp_path / "sim"
    assert main(["sim", "render", "--count", "2", "--seed", "5", "--out", str(sim), "--workers", "1"]) == 0
    out = tmp_path / "run"
    assert main(["train", "detector", "--data", str(sim / "yolo"), "--epochs", "1", "--out", str(out), "--size", "64",
                 "--batch", "2", "--max-steps", "2", "--view-width", "96", "--view-prob", "1"]) == 0
    assert (out / "last.pt").exists()
    # the export writes the view it was trained for into the card, where the runtime takes it from
    import json

    assert main(["export", "detector", "--checkpoint", str(out / "last.pt"), "--out", str(tmp_path / "m"),
                 "--calib", str(sim / "yolo"), "--calib-images", "2"]) == 0
    card = json.loads((tmp_path / "m-int8.json").read_text())
    assert card["view_width_px"] == 96 and card["input_size"] == 64
    with pytest.raises(SystemExit):
        main(["train", "detector", "--data", str(sim / "yolo"), "--epochs", "1", "--out", str(out),
              "--view-prob", "2"])
    # a view narrower than the input was once silently ignored: now one clear line, before any work
    narrow = out.parent / "narrow"
    assert main(["train", "detector", "--data", str(sim / "yolo"), "--epochs", "1", "--out", str(narrow),
                 "--size", "64", "--view-width", "32", "--max-steps", "1"]) == 2
    assert not (narrow / "last.pt").exists()
