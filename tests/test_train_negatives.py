"""Explicit negatives: the simulator's mother stalks become strip boxes, travel through the
trainer's loader with the labels, and weight the background loss on their cells only."""

import json
import random

import numpy as np
import pytest

from ys3am_edge.cli import main
from ys3am_edge.errors import UserError
from ys3am_edge.train.negatives import collect_negatives, negative_strips, read_negatives


def test_strips_follow_a_leaning_stalk_and_keep_stalks_apart():
    neg = np.zeros((64, 64), np.uint16)
    for y in range(0, 48):  # stalk 1 leans: x from 10 to 33 over 48 rows, 2 px wide
        x = 10 + y // 2
        neg[y, x:x + 2] = 1
    neg[40:64, 50:53] = 2  # stalk 2: upright, rows 40-63
    neg[0, 60] = 2  # a stray pixel of stalk 2 far above it: too few for a strip, dropped
    b = negative_strips(neg, strip=16, min_pixels=8)
    one, two = b[:3], b[3:]
    assert len(one) == 3 and len(two) == 2  # stalk 2's rows 40-63 span strips 2 and 3
    assert one[0].tolist() == [10, 0, 19, 16] and one[2].tolist() == [26, 32, 35, 48]
    # each strip box is narrow (the stalk's own width plus its lean), not the stalk's whole box
    assert (one[:, 2] - one[:, 0]).max() <= 10
    assert two[0].tolist() == [50, 40, 53, 48] and two[1].tolist() == [50, 48, 53, 64]
    assert negative_strips(np.zeros((8, 8), np.uint16)).shape == (0, 4)


def test_collects_the_rendered_stalks_keyed_like_the_loader(tmp_path):
    sim = tmp_path / "sim"
    assert main(["sim", "render", "--count", "3", "--seed", "5", "--out", str(sim), "--workers", "1"]) == 0
    truths = [json.loads(p.read_text()) for p in sorted((sim / "frames").glob("*.json"))]
    summary = collect_negatives(str(sim / "yolo"), tmp_path / "n.json")
    assert summary["images"] == 3 and summary["simulated_frames"] == 3
    negs = read_negatives(str(tmp_path / "n.json"))
    from ys3am_edge.data import read_any

    keys = {str(s.image) for s in read_any(str(sim / "yolo")).samples}
    assert set(negs) <= keys
    with_stalks = sum(bool(t["negatives"]) and any(n["visible_pixels"] >= 8 for n in t["negatives"]) for t in truths)
    assert len(negs) == with_stalks > 0  # the field simulator puts stalks in most frames
    for boxes in negs.values():
        b = np.array(boxes)
        assert ((b >= 0) & (b <= 1)).all() and (b[:, 2] > b[:, 0]).all() and (b[:, 3] > b[:, 1]).all()
    # every strip lies inside some stalk's visible box in the truth
    t = truths[int(next(iter(negs)).rsplit("/", 1)[1][:6])]
    w, h = map(int, t["resolution"].split("x"))
    vis = np.array([n["visible_box"] for n in t["negatives"] if n["visible_pixels"]])
    for x0, y0, x1, y1 in np.array(next(iter(negs.values()))) * [w, h, w, h]:
        assert ((vis[:, 0] <= x0 + 1) & (vis[:, 1] <= y0 + 1) & (vis[:, 2] >= x1 - 2) & (vis[:, 3] >= y1 - 2)).any()


def test_a_negatives_file_that_is_not_one_is_a_clear_error(tmp_path):
    (tmp_path / "x.json").write_text('{"regions": {}}')
    with pytest.raises(UserError, match="train negatives"):
        read_negatives(str(tmp_path / "x.json"))
    (tmp_path / "y.json").write_text("not json")
    with pytest.raises(UserError, match="not a readable JSON"):
        read_negatives(str(tmp_path / "y.json"))
    assert read_negatives("") == {}


def test_negatives_weight_background_cells_only():
    pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    from ys3am_edge.train.detector import build_targets

    gt = [np.array([[8, 8, 24, 60]], np.float32)]
    ign = [np.array([[40, 8, 56, 30]], np.float32)]
    neg = [np.array([[40, 20, 56, 60], [8, 8, 24, 60]], np.float32)]  # the second covers the spear itself
    cls_t, _, w = build_targets(gt, 64, ignore=ign, negatives=neg, negative_weight=4.0)
    cls_t, w = cls_t.reshape(8, 8).numpy(), w.reshape(8, 8).numpy()
    assert w[5, 6] == 4 and cls_t[5, 6] == 0  # on the stalk: background, weighted
    assert w[3, 6] == 4  # where a teacher's ignore box overlaps the stalk, the truth wins
    assert w[1, 6] == 0  # ignore box beyond the stalk: still no loss
    assert (w[cls_t > 0] == 1).all() and cls_t.sum() > 0  # a spear in a negative box stays a positive
    assert w[5, 4] == 1  # between: ordinary background
    _, _, plain = build_targets(gt, 64, ignore=ign)
    assert (plain.numpy() <= 1).all()


def test_loader_carries_negatives_through_flip_zoom_and_mosaic(tmp_path):
    pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    import cv2

    from ys3am_edge.data import read_any
    from ys3am_edge.train.detector import TeacherLabels, TrainConfig, _load

    (tmp_path / "d" / "images").mkdir(parents=True)
    img = np.full((100, 200, 3), 40, np.uint8)
    img[10:90, 100:104] = (0, 250, 0)  # the "stalk": the only green (HSV jitter keeps it greener than red)
    cv2.imwrite(str(tmp_path / "d" / "images" / "a.png"), img)
    samples = read_any(str(tmp_path / "d")).samples
    key = str(samples[0].image)
    labels = TeacherLabels(negatives={key: [[0.5, 0.1, 0.52, 0.9]]})
    cfg = TrainConfig(size=64, mosaic=0.0)
    x, b, g, n, *_ = _load(samples, 0, cfg, random.Random(0), False, labels)
    assert len(b) == 0 and len(g) == 0 and len(n) == 1
    # letterboxed: 200 px -> 64, the stalk at x 100-104 -> ~32-33, rows 10-90 -> 16+3.2 .. 16+28.8
    assert n[0] == pytest.approx([32, 19.2, 33.28, 44.8], abs=0.1)
    green = x[1] - x[0]
    col = green[:, int(n[0][0]):int(np.ceil(n[0][2]))]  # the box holds the stalk
    assert col[int(n[0][1]) + 1:int(n[0][3]) - 1].max(axis=1).min() > 0.9  # in every row
    for seed in range(20):  # augmented (flip, zoom) and mosaic views keep the box on the stalk
        cfg = TrainConfig(size=64, mosaic=0.5)
        x, b, g, n, *_ = _load(samples, 0, cfg, random.Random(seed), True, labels)
        for x0, y0, x1, y1 in n:
            xi0, xi1 = int(np.floor(x0)), int(np.ceil(x1))
            yi0, yi1 = int(np.ceil(y0)), int(np.floor(y1))
            if xi1 - xi0 >= 1 and yi1 - yi0 >= 3:
                assert (x[1] - x[0])[yi0 + 1:yi1 - 1, xi0:xi1].max() > 0.05  # grey is 0


def test_train_negatives_cli_and_training_with_them(tmp_path, capsys):
    pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    sim = tmp_path / "sim"
    assert main(["sim", "render", "--count", "4", "--seed", "5", "--out", str(sim), "--workers", "1"]) == 0
    assert main(["train", "negatives", "--data", str(sim / "yolo"), "--out", str(tmp_path / "n.json")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["boxes"] > 0
    out = tmp_path / "run"
    assert main(["train", "detector", "--data", str(sim / "yolo"), "--epochs", "1", "--out", str(out), "--size", "64",
                 "--batch", "2", "--max-steps", "2", "--negatives", str(tmp_path / "n.json")]) == 0
    assert (out / "last.pt").exists()
    other = tmp_path / "other"
    (other / "images").mkdir(parents=True)
    import shutil

    shutil.copy(sim / "yolo" / "images" / "000000.png", other / "images" / "x.png")
    capsys.readouterr()
    assert main(["train", "detector", "--data", str(other), "--epochs", "1", "--out", str(tmp_path / "r2"),
                 "--size", "64", "--max-steps", "1", "--negatives", str(tmp_path / "n.json")]) == 2
    assert "names no image" in capsys.readouterr().err


def test_a_paste_folder_whose_manifest_is_damaged_is_a_clear_error(tmp_path):
    (tmp_path / "p" / "images").mkdir(parents=True)
    import cv2

    cv2.imwrite(str(tmp_path / "p" / "images" / "000000.png"), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "p" / "manifest.json").write_text("{ half a manifest")
    with pytest.raises(UserError, match="manifest.json: not a readable JSON"):
        collect_negatives(str(tmp_path / "p"), tmp_path / "n.json")
    (tmp_path / "p" / "manifest.json").write_text('{"generator": "something else"}')  # not a paste output
    assert collect_negatives(str(tmp_path / "p"), tmp_path / "n.json")["with_negatives"] == 0


def test_stalk_class_targets_are_the_negatives_and_unknown_on_real_photos():
    pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    from ys3am_edge.train.detector import build_targets

    gt = [np.array([[8, 8, 24, 60]], np.float32), np.array([[8, 8, 24, 60]], np.float32)]
    neg = [np.array([[40, 20, 56, 60]], np.float32), np.zeros((0, 4), np.float32)]
    unknown = [np.zeros((0, 4), np.float32), np.array([[0, 0, 64, 64]], np.float32)]  # image 2: a real photo
    cls_t, box_t, w = build_targets(gt, 64, negatives=neg, negative_weight=1.0, stalk_class=True,
                                    stalk_unknown=unknown)
    assert cls_t.shape == (2, 2, 64) and w.shape == (2, 2, 64)
    c, ww = cls_t.numpy().reshape(2, 2, 8, 8), w.numpy().reshape(2, 2, 8, 8)
    assert c[0, 1, 5, 6] == 1 and c[0, 0, 5, 6] == 0  # on the stalk: a stalk, not a spear
    assert c[0, 0, 4, 2] == 1 and c[0, 1, 4, 2] == 0  # on the spear: a spear, not a stalk
    assert box_t.numpy().reshape(2, 8, 8, 4)[0, 5, 6].tolist() == [40, 20, 56, 60]  # the stalk's box
    assert ww[0, 0, 5, 6] == 1  # weight 1: the spear channel sees the stalk as plain background
    assert (ww[1, 1] == 0).all() and (ww[1, 0] == 1).all()  # nobody marked the real photo's stalks
    assert (ww[0, 1] == 1).all()
    one, _, _ = build_targets(gt, 64, negatives=neg)  # without the class: one channel, as before
    assert one.shape == (2, 1, 64) and (one.numpy()[:, 0] == c[:, 0].reshape(2, 64)).all()


def test_stalk_positives_do_not_dilute_the_spear_loss():
    torch = pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    from ys3am_edge.train.detector import build_targets, detector_loss

    gt = [np.array([[8, 8, 24, 60]], np.float32)]
    many = [np.array([[x, y, x + 4, y + 8] for x in range(32, 64, 8) for y in range(0, 64, 8)], np.float32)]
    cls2, box2, w2 = build_targets(gt, 64, negatives=many, negative_weight=1.0, stalk_class=True)
    cls1, box1, w1 = build_targets(gt, 64, negatives=many, negative_weight=1.0)
    assert cls2[:, 1].sum() >= 3 * cls2[:, 0].sum()  # far more stalk cells than spear cells
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(1, 2, 8, 8, generator=g)
    ltrb = torch.rand(1, 4, 8, 8, generator=g) * 20 + 1
    w2[:, 1] = 0  # the stalk channel silenced: the spear's share must be what a 1-class head gets
    _, lc2, _ = detector_loss(logits, ltrb, cls2, box2, w2)
    _, lc1, _ = detector_loss(logits[:, :1], ltrb, cls1, box1, w1)
    assert lc2 == pytest.approx(lc1, rel=1e-6)


def test_a_spear_checkpoint_grows_a_stalk_class_keeping_its_spear_row():
    torch = pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    from ys3am_edge.train.model import build_detector, load_head_weights

    one = build_detector("lite", 0.25)
    two = build_detector("lite", 0.25, num_classes=2)
    fresh_row = two.cls.weight[1].detach().clone()
    load_head_weights(two, one.state_dict())
    assert torch.equal(two.cls.weight[0], one.cls.weight[0]) and torch.equal(two.cls.bias[:1], one.cls.bias)
    assert torch.equal(two.cls.weight[1], fresh_row)
    assert torch.equal(two.box.weight, one.box.weight)


def test_loader_marks_stalks_unknown_only_on_images_without_negatives(tmp_path):
    pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    import cv2

    from ys3am_edge.data import read_any
    from ys3am_edge.train.detector import TeacherLabels, TrainConfig, _load

    (tmp_path / "d" / "images").mkdir(parents=True)
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / "d" / "images" / name), np.full((100, 200, 3), 40, np.uint8))
    samples = read_any(str(tmp_path / "d")).samples
    labels = TeacherLabels(negatives={str(samples[0].image): [[0.5, 0.1, 0.52, 0.9]]})
    cfg = TrainConfig(size=64, mosaic=0.0)
    assert len(_load(samples, 0, cfg, random.Random(0), False, labels)[4]) == 0
    u = _load(samples, 1, cfg, random.Random(0), False, labels)[4]
    assert u.tolist() == [[0, 16, 64, 48]]  # the whole picture, letterboxed (200 x 100 -> 64 x 32)


def test_stalk_class_trains_exports_and_the_runtime_returns_spears_only(tmp_path, capsys):
    pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
    import cv2

    from ys3am_edge.perception.detector import Detector

    sim = tmp_path / "sim"
    assert main(["sim", "render", "--count", "3", "--seed", "6", "--out", str(sim), "--workers", "1"]) == 0
    assert main(["train", "negatives", "--data", str(sim / "yolo"), "--out", str(tmp_path / "n.json")]) == 0
    out = tmp_path / "run"
    capsys.readouterr()
    assert main(["train", "detector", "--data", str(sim / "yolo"), "--epochs", "1", "--out", str(out), "--size", "64",
                 "--max-steps", "1", "--stalk-class"]) == 2
    assert "--stalk-class needs --negatives" in capsys.readouterr().err
    assert main(["train", "detector", "--data", str(sim / "yolo"), "--epochs", "1", "--out", str(out), "--size", "64",
                 "--arch", "lite", "--batch", "2", "--max-steps", "1", "--negatives", str(tmp_path / "n.json"),
                 "--stalk-class"]) == 0
    import torch

    ck = torch.load(out / "best.pt", weights_only=False)
    ck["model"]["cls.bias"][:] = -1.0  # one training step scores little: make both classes show
    torch.save(ck, out / "best.pt")
    stem = tmp_path / "m" / "two"
    assert main(["export", "detector", "--checkpoint", str(out / "best.pt"), "--out", str(stem),
                 "--calib", str(sim / "yolo"), "--calib-images", "2"]) == 0
    card = json.loads((tmp_path / "m" / "two-int8.json").read_text())
    assert card["classes"] == ["asparagus_spear", "mother_stalk"]
    det = Detector.open(tmp_path / "m" / "two-fp32.onnx", conf=1e-4)
    rgb = cv2.cvtColor(cv2.imread(str(sim / "yolo" / "images" / "000000.png")), cv2.COLOR_BGR2RGB)
    every = det.detect_all(rgb)
    assert {d.class_id for d in every} == {0, 1}
    spears = det(rgb)
    assert spears and all(d.class_id == 0 for d in spears)
    assert len(spears) == sum(d.class_id == 0 for d in every)
    # `process` with that detector: stalk boxes come out apart from the spears, in the JSON and the picture
    toml = tmp_path / "two.toml"
    toml.write_text(f'[models]\ndetector = "{tmp_path / "m" / "two-int8.onnx"}"\nconfidence = 0.01\n')
    over = tmp_path / "over.png"
    capsys.readouterr()
    f = sim / "frames"
    assert main(["process", "--color", str(f / "000000.color.png"), "--depth", str(f / "000000.depth.png"),
                 "--intrinsics", str(sim / "intrinsics.json"), "--config", str(toml), "--json",
                 "--overlay", str(over)]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["not_spears"] and all(d["class"] == "mother_stalk" for d in res["not_spears"])
    assert all(i["class_id"] == 0 for i in res["instances"] if i.get("class_id") is not None)
    picture = cv2.imread(str(over))
    magenta = (picture[..., 0] > 240) & (picture[..., 1] < 15) & (picture[..., 2] > 240)
    assert magenta.sum() > 50
