"""Train -> export -> int8 -> runtime -> eval, a few steps on a tiny generated set (needs torch:
`.ci/run` installs it)."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")

from tests.nets import trained_looking_batchnorms  # noqa: E402
from ys3am_edge.cli import main  # noqa: E402
from ys3am_edge.train.model import ExportHead, RepConv, YS3AMLite  # noqa: E402


@pytest.mark.parametrize("act", ["hardswish", "relu6"])
def test_reparameterized_model_computes_the_same(act):
    torch.manual_seed(0)
    m = YS3AMLite(width=0.5, act=act)
    assert any(isinstance(mod, torch.nn.ReLU6 if act == "relu6" else torch.nn.Hardswish) for mod in m.modules())
    trained_looking_batchnorms(m)
    m.eval()
    x = torch.randn(2, 3, 128, 128)
    with torch.no_grad():
        a = ExportHead(m)(x)
        m.reparameterize()
        b = ExportHead(m)(x)
    assert not any(isinstance(mod, RepConv) and mod.main is not None for mod in m.modules())
    assert a.shape == (2, 5, 256) and torch.allclose(a, b, atol=1e-4, rtol=1e-4)


def test_train_export_quantize_run_eval(tmp_path, capsys):
    sim = tmp_path / "sim"
    assert main(["sim", "render", "--count", "6", "--seed", "5", "--out", str(sim), "--workers", "1"]) == 0
    out = tmp_path / "run"
    assert main(["train", "detector", "--data", str(sim / "yolo"), "--epochs", "1", "--out", str(out), "--size", "64",
                 "--batch", "2", "--max-steps", "2"]) == 0
    assert (out / "last.pt").exists() and (out / "train.log").read_text().strip()
    stem = tmp_path / "models" / "tiny"
    assert main(["export", "detector", "--checkpoint", str(out / "best.pt"), "--out", str(stem),
                 "--calib", str(sim / "yolo"), "--calib-images", "4"]) == 0
    for kind in ("fp32", "int8"):
        card = json.loads((tmp_path / "models" / f"tiny-{kind}.json").read_text())
        assert card["input_size"] == 64 and len(card["sha256"]) == 64
    from ys3am_edge.train.qdq import weight_bits

    # 7-bit weights: the int8 sums are exact on CPUs without VNNI too (train/qdq.py)
    assert weight_bits(tmp_path / "models" / "tiny-int8.onnx") == 7 == card["weight_bits"]
    # a rectangular input (a 4:3 camera frame without the square canvas's grey rows)
    assert main(["export", "detector", "--checkpoint", str(out / "best.pt"), "--out", str(tmp_path / "models" / "wide"),
                 "--calib", str(sim / "yolo"), "--calib-images", "4", "--height", "96", "--size", "128"]) == 0
    from ys3am_edge.perception.detector import Detector

    wide = Detector.open(tmp_path / "models" / "wide-int8.onnx")
    assert (wide.height, wide.size) == (96, 128)
    assert json.loads((tmp_path / "models" / "wide-int8.json").read_text())["input_hw"] == [96, 128]
    assert isinstance(wide(np.zeros((480, 640, 3), np.uint8)), list)
    # a free height: each frame letterboxed into the least multiple of 32 that holds it
    assert main(["export", "detector", "--checkpoint", str(out / "best.pt"), "--out", str(tmp_path / "models" / "fit"),
                 "--calib", str(sim / "yolo"), "--calib-images", "4", "--height", "fit", "--size", "128"]) == 0
    from ys3am_edge.perception.session import open_session

    open_session(tmp_path / "models" / "fit-int8.onnx", role="detector")  # the card's ["fit", W] fits the graph
    fit = Detector.open(tmp_path / "models" / "fit-int8.onnx")
    assert fit.height is None and json.loads((tmp_path / "models" / "fit-int8.json").read_text())["input_hw"] == [
        "fit", 128]
    assert fit.input_shape_for((480, 640)) == (1, 3, 96, 128) and fit.input_shape_for((500, 500)) == (1, 3, 128, 128)
    assert isinstance(fit(np.zeros((480, 640, 3), np.uint8)), list) and isinstance(fit(np.zeros((64, 64, 3),
                                                                                              np.uint8)), list)
    # a free width too: a view wider than the training size runs in one pass, not on tiles
    assert main(["export", "detector", "--checkpoint", str(out / "best.pt"), "--out", str(tmp_path / "models" / "fw"),
                 "--calib", str(sim / "yolo"), "--calib-images", "4", "--height", "fit", "--free-width"]) == 0
    open_session(tmp_path / "models" / "fw-int8.onnx", role="detector")
    assert json.loads((tmp_path / "models" / "fw-int8.json").read_text())["input_hw"] == ["fit", "fit"]
    fw = Detector.open(tmp_path / "models" / "fw-fp32.onnx", view_width=128)
    assert fw.free_width and fw.size == 64 and fw.view_width == 128
    assert fw.input_shape_for((480, 640)) == (1, 3, 96, 128) and fw.tiles_for((480, 640)).origins == ((0, 0),)
    rgb = (np.random.default_rng(1).random((480, 640, 3)) * 255).astype(np.uint8)
    fw_one = Detector.open(tmp_path / "models" / "fw-fp32.onnx")  # no view: the training width, one pass
    fit_fp32 = Detector.open(tmp_path / "models" / "tiny-fp32.onnx")
    assert fw_one.input_shape_for((480, 640)) == (1, 3, 64, 64) == fit_fp32.input_shape_for((480, 640))
    a, b = fw_one.detect_all(rgb), fit_fp32.detect_all(rgb)
    assert [round(d.score, 4) for d in a] == [round(d.score, 4) for d in b]
    assert isinstance(fw(rgb), list) and isinstance(Detector.open(tmp_path / "models" / "fw-int8.onnx",
                                                                  view_width=128)(rgb), list)
    assert main(["export", "detector", "--checkpoint", str(out / "best.pt"), "--out", str(tmp_path / "models" / "bad"),
                 "--calib", str(sim / "yolo"), "--free-width"]) == 2
    assert main(["export", "detector", "--checkpoint", str(out / "best.pt"), "--out", str(tmp_path / "models" / "bad"),
                 "--calib", str(sim / "yolo"), "--height", "100"]) == 2
    with pytest.raises(SystemExit) as bad:  # neither a number nor "fit": argparse's own error, status 2
        main(["export", "detector", "--checkpoint", str(out / "best.pt"), "--out", str(tmp_path / "models" / "bad"),
              "--calib", str(sim / "yolo"), "--height", "tall"])
    assert bad.value.code == 2 and "'fit'" in capsys.readouterr().err
    seg_run = tmp_path / "segrun"
    assert main(["train", "segmenter", "--data", str(sim / "yolo"), "--epochs", "1", "--out", str(seg_run),
                 "--batch", "8", "--max-steps", "2"]) == 0
    assert main(["export", "segmenter", "--checkpoint", str(seg_run / "best.pt"), "--out",
                 str(tmp_path / "models" / "tinyseg"), "--calib", str(sim / "yolo"), "--calib-crops", "8"]) == 0
    assert weight_bits(tmp_path / "models" / "tinyseg-int8.onnx") == 7
    capsys.readouterr()
    assert main(["eval", "detect", "--data", str(sim / "yolo"), "--model", str(tmp_path / "models" / "tiny-int8.onnx"),
                 "--segmenter", str(tmp_path / "models" / "tinyseg-int8.onnx"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["images"] == 6 and res["instances"] > 0
    assert {"precision", "recall", "f1", "map50", "map20", "per_conf"} <= set(res)
    assert np.isfinite(res["map50"]) and "mask_miou" in res
    assert main(["eval", "segment", "--data", str(sim / "yolo"), "--model",
                 str(tmp_path / "models" / "tinyseg-int8.onnx"), "--json"]) == 0
    seg = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert seg["instances"] == res["instances"] and 0.0 <= seg["mask_miou"] <= 1.0


def test_resume_refuses_changed_settings(tmp_path):
    from ys3am_edge.errors import UserError
    from ys3am_edge.train.detector import TrainConfig, train_detector

    sim = tmp_path / "sim"
    assert main(["sim", "render", "--count", "3", "--seed", "6", "--out", str(sim), "--workers", "1"]) == 0
    cfg = TrainConfig(size=64, epochs=1, batch=2, max_steps=1)
    train_detector(str(sim / "yolo"), tmp_path / "run", cfg)
    log_lines = (tmp_path / "run" / "train.log").read_text().splitlines()
    train_detector(str(sim / "yolo"), tmp_path / "run", cfg)  # resumes: the only epoch is done
    assert (tmp_path / "run" / "train.log").read_text().splitlines() == log_lines
    with pytest.raises(UserError, match="other settings"):
        train_detector(str(sim / "yolo"), tmp_path / "run", TrainConfig(size=64, epochs=2, batch=2, max_steps=1))


def _randomize_bn(model):
    for mod in model.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)


def test_pretrained_backbone_loads_imagenet_weights():
    from ys3am_edge.train.backbone import EfficientNetLite0, pretrained_weights_path

    m = EfficientNetLite0()
    unused = m.load_pretrained()
    state = torch.load(pretrained_weights_path(), map_location="cpu", weights_only=True)
    assert torch.equal(m._blocks[7]._depthwise_conv.weight, state["_blocks.7._depthwise_conv.weight"])
    assert "_fc.weight" in unused and "_conv_head.weight" in unused
    feats = m.eval()(torch.rand(1, 3, 128, 128))
    assert [tuple(f.shape[1:]) for f in feats] == [(40, 16, 16), (112, 8, 8), (320, 4, 4)]


def test_lite0_export_is_exact_and_int8_keeps_hardswish_quantized(tmp_path):
    """The exported graph (folded input normalisation, re-parameterized neck, HardSwish written as
    Add/Clip/Mul) computes what the trained model computes, and ORT runs its int8 copy without a
    float HardSigmoid island: the HardSwish products become QLinearMul."""
    import onnxruntime as ort

    from ys3am_edge.train.export import export_onnx, quantize_int8
    from ys3am_edge.train.model import build_detector

    torch.manual_seed(0)
    m = build_detector("lite0")
    _randomize_bn(m)
    m.eval()
    x = torch.rand(1, 3, 96, 96)
    with torch.no_grad():
        ref = ExportHead(m)(x).numpy()
    for friendly in (False, True):
        path = export_onnx(m, 96, tmp_path / f"d{int(friendly)}.onnx", int8_friendly=friendly)
        got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"images": x.numpy()})[0]
        assert np.abs(got - ref).max() < 1e-4 * np.abs(ref).max()  # float32 rounding only
    import cv2

    calib = []
    for i in range(3):
        p = tmp_path / f"c{i}.png"
        cv2.imwrite(str(p), (np.random.default_rng(i).random((96, 96, 3)) * 255).astype(np.uint8))
        calib.append(p)
    q = quantize_int8(tmp_path / "d1.onnx", tmp_path / "q.onnx", calib, 96)
    opts = ort.SessionOptions()
    opts.optimized_model_filepath = str(tmp_path / "q-opt.onnx")
    ort.InferenceSession(str(q), opts, providers=["CPUExecutionProvider"])
    import onnx

    nodes = onnx.load(str(tmp_path / "q-opt.onnx")).graph.node
    ops = {n.op_type for n in nodes}
    assert "HardSigmoid" not in ops and "QLinearMul" in ops and "QLinearConv" in ops
    first = [n.op_type for n in nodes if "images" in n.input]
    assert first and set(first) <= {"Pad", "QuantizeLinear"}  # normalisation folded into the stem


def test_ignore_regions_silence_background_loss_only():
    from ys3am_edge.train.detector import build_targets

    gt = [np.array([[8, 8, 24, 60]], np.float32)]
    ign = [np.array([[40, 8, 56, 60], [10, 10, 20, 20]], np.float32)]
    cls_t, _, w = build_targets(gt, 64, ignore=ign)
    cls_t, w = cls_t.reshape(8, 8).numpy(), w.reshape(8, 8).numpy()
    assert w[3, 6] == 0 and cls_t[3, 6] == 0  # inside the unlabelled spear: no loss
    assert (w[cls_t > 0] == 1).all() and cls_t.sum() > 0  # a positive inside an ignore box still counts
    assert w[3, 4] == 1  # between the two: ordinary background


def test_teacher_keeps_only_detections_no_label_explains():
    from ys3am_edge.train.teacher import unexplained

    gt = np.array([[0, 0, 10, 100]], float)
    det = np.array([[1, 2, 10, 98], [50, 0, 60, 100], [2, 10, 9, 40], [5, 0, 30, 100]], float)
    assert unexplained(det, gt).tolist() == [False, True, False, True]
    assert unexplained(det, np.zeros((0, 4))).all()


def test_lite0_segmenter_loads_imagenet_encoder_and_exports_exactly(tmp_path):
    """The pretrained-encoder segmenter starts from the ImageNet stem and blocks, and its ONNX
    export (normalisation folded into the stem) computes what the trained model computes on the
    runtime's five-channel crops."""
    import onnxruntime as ort

    from ys3am_edge.train.backbone import pretrained_weights_path
    from ys3am_edge.train.segmenter import BoxSegmenterLite0, export_segmenter

    torch.manual_seed(0)
    m = BoxSegmenterLite0(cin=5)
    state = torch.load(pretrained_weights_path(), map_location="cpu", weights_only=True)
    assert torch.equal(m.enc._blocks[4]._project_conv.weight, state["_blocks.4._project_conv.weight"])
    assert len(m.enc._blocks) == 5  # the stride-8 stage is the deepest it keeps
    _randomize_bn(m)
    ck = tmp_path / "seg.pt"
    torch.save({"model": m.state_dict(), "config": {"arch": "lite0", "crop": 32, "channels": 16, "context": True}}, ck)
    x = torch.rand(3, 5, 32, 32)
    x[:, 3:] = (x[:, 3:] > 0.5).float()
    m.eval()
    with torch.no_grad():
        ref = torch.sigmoid(m(x)).numpy()
    path = export_segmenter(ck, tmp_path / "seg.onnx")
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"crops": x.numpy()})[0]
    assert got.shape == (3, 1, 32, 32) and np.abs(got - ref).max() < 1e-4


def test_lite0_segmenter_refuses_a_crop_its_encoder_cannot_halve_three_times(tmp_path, capsys):
    sim = tmp_path / "sim"
    assert main(["sim", "render", "--count", "2", "--seed", "5", "--out", str(sim), "--workers", "1"]) == 0
    capsys.readouterr()
    assert main(["train", "segmenter", "--data", str(sim / "yolo"), "--epochs", "1", "--out", str(tmp_path / "r"),
                 "--arch", "lite0", "--crop", "36", "--max-steps", "1"]) == 2
    assert "--arch lite0 needs --crop a multiple of 8" in capsys.readouterr().err
    assert not (tmp_path / "r" / "last.pt").exists()


def test_segmenter_refuses_a_crop_the_unet_cannot_halve_twice(tmp_path, capsys):
    assert main(["train", "segmenter", "--data", str(tmp_path / "none"), "--epochs", "1", "--out",
                 str(tmp_path / "r"), "--crop", "50"]) == 2
    assert "--crop 50 must be a multiple of 4" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # refused before anything is written


def _bar_sample(tmp_path, name, bars):
    """A 200 x 200 image with vertical spears (x0, x1, grey), rows 40-160, and its labelled sample."""
    from types import SimpleNamespace

    import cv2

    img = np.zeros((200, 200, 3), np.uint8)
    insts = []
    for x0, x1, grey in bars:
        img[40:160, x0:x1] = grey
        insts.append(SimpleNamespace(box=np.array([x0, 40, x1, 160]) / 200.0,
                                     polygon=np.array([[x0, 40], [x1, 40], [x1, 160], [x0, 160]], float) / 200.0))
    path = tmp_path / name
    cv2.imwrite(str(path), img)
    return SimpleNamespace(image=path, instances=insts)


def test_base_cut_raises_the_training_box_bottom_but_the_target_keeps_the_whole_spear(tmp_path):
    """`train segmenter --base-cut`: the prompt box stops above the base, as the detector's boxes
    often do, and the target mask still reaches the base inside the crop."""
    import random

    from ys3am_edge.train.segmenter import _instances

    sample = _bar_sample(tmp_path, "spear.png", [(95, 105, 200)])

    def bottoms(base_cut):
        rows = []
        for seed in range(20):
            x, y = next(_instances([sample], random.Random(seed), 0.0, {}, 32, False, 0.15, base_cut))
            box_rows = np.nonzero(x[3].any(axis=1))[0]
            mask_rows = np.nonzero(y[0].any(axis=1))[0]
            rows.append((box_rows[-1], mask_rows[-1]))
        return rows

    plain = bottoms(0.0)
    assert all(b == m for b, m in plain)  # no jitter, no cut: the box ends where the spear does
    cut = bottoms(0.3)
    # the box ends above the spear's last row in the crop: the target goes on past it (to the base,
    # or to the crop's edge where the cut is larger than the crop margin)
    assert all(b <= m for b, m in cut) and sum(b < m - 1 for b, m in cut) >= 10


def test_context_drop_leaves_neighbours_out_of_the_fifth_channel_in_training_only(tmp_path):
    """`train segmenter --context-drop P`: each other box of the frame is left out of the context
    channel with probability P, as the detector's boxes miss neighbours at run time; the target and
    the prompt box stay the same, and with P = 0 every neighbour is in the channel as before."""
    import random

    from ys3am_edge.train.segmenter import _instances

    sample = _bar_sample(tmp_path, "pair.png", [(90, 100, 200), (102, 112, 180)])

    def first_crops(drop):
        out = []
        for seed in range(40):
            x, y = next(_instances([sample], random.Random(seed), 0.0, {}, 32, True, 0.15, 0.0, drop))
            out.append((bool(x[4].any()), x[3].copy(), y.copy()))
        return out

    kept = first_crops(0.0)
    assert all(has for has, _, _ in kept)  # the neighbour is always in the channel
    half = first_crops(0.5)
    n_with = sum(has for has, _, _ in half)
    assert 8 <= n_with <= 32  # left out about half the time
    assert all(np.array_equal(b, kb) and np.array_equal(t, kt) for (_, b, t), (_, kb, kt) in zip(half, kept))
    assert not any(has for has, _, _ in first_crops(1.0))
    # the validation crops keep every neighbour, whatever the drop
    from ys3am_edge.train.segmenter import SegConfig, _batches

    x, _ = next(_batches([sample], SegConfig(crop=32, context=True, context_drop=1.0, batch=2), random.Random(0),
                         False))
    assert bool(x[:, 4].flatten(1).any(1).all())


def test_context_drop_without_context_is_refused_before_anything_is_written(tmp_path, capsys):
    assert main(["train", "segmenter", "--data", str(tmp_path / "none"), "--epochs", "1", "--out",
                 str(tmp_path / "r"), "--context-drop", "0.5"]) == 2
    assert "--context-drop 0.5 needs --context" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_prompt_crops_train_a_short_box_toward_its_whole_spear_and_a_stalk_box_toward_nothing(tmp_path):
    """`train segmenter --prompts`: besides the label boxes, crops around the detector's boxes: one
    matched to a label is trained towards that spear's whole polygon (below the box too), one on no
    spear towards an empty mask, one on an unlabelled spear not at all; the fifth channel holds the
    detector's other boxes; validation reports both."""
    import random

    import torch

    from ys3am_edge.train.prompts import image_key
    from ys3am_edge.train.segmenter import SegConfig, _instances, build_segmenter, validate

    sample = _bar_sample(tmp_path, "one.png", [(90, 100, 200)])
    path = sample.image
    recs = [{"box": [90 / 200, 40 / 200, 100 / 200, 120 / 200], "score": 0.9, "match": 0, "spear_share": 0.9},
            {"box": [101 / 200, 30 / 200, 111 / 200, 150 / 200], "score": 0.8, "match": -1, "spear_share": 0.0},
            {"box": [20 / 200, 20 / 200, 30 / 200, 150 / 200], "score": 0.7, "match": -1, "spear_share": None}]
    prompts = {image_key(path): recs}
    crops = list(_instances([sample], random.Random(0), 0.0, {}, 32, True, 0.15, prompts=prompts))
    assert len(crops) == 3  # the label's crop, then the two trainable detector boxes
    (_, label_t), (short_x, short_t), (stalk_x, stalk_t) = crops
    # the short box's prompt ends two thirds down, its target runs to the crop's bottom (the spear's base)
    rows = np.flatnonzero(short_x[3].any(1))
    assert np.flatnonzero(short_t[0].any(1)).max() == 31 > rows.max() + 1
    assert short_x[4].any()  # the other detector boxes near it are in the context channel
    assert not stalk_t.any() and stalk_x[3].any()
    assert list(_instances([sample], random.Random(0), 0.0, {}, 32, True, 0.15, prompts=prompts,
                           label_crops=False)).__len__() == 2
    # a stalk section cut from the truth is trained as a box on no spear, but never shown as context
    stalk = {"box": [84 / 200, 30 / 200, 88 / 200, 150 / 200], "score": None, "match": -1, "spear_share": 0.0,
             "source": "stalk"}
    with_stalk = list(_instances([sample], random.Random(0), 0.0, {}, 32, True, 0.15, label_crops=False,
                                 prompts={image_key(path): recs + [stalk]}))
    assert len(with_stalk) == 3 and not with_stalk[2][1].any()
    assert np.array_equal(with_stalk[0][0][4], short_x[4])
    as_detector = dict(stalk, source="detector")
    shown = list(_instances([sample], random.Random(0), 0.0, {}, 32, True, 0.15, label_crops=False,
                            prompts={image_key(path): recs + [as_detector]}))
    assert not np.array_equal(shown[0][0][4], short_x[4])  # the same box from the detector is context
    model = build_segmenter("unet", 4, 5)
    with torch.no_grad():
        for prm in model.parameters():
            prm.zero_()
    report = validate(model, [sample], SegConfig(crop=32, context=True, arch="unet", channels=4), prompts)
    assert report["val_prompt_crops"] == 2 and report["val_no_spear_boxes"] == 1
    assert 0.0 <= report["prompt_miou"] <= 1.0 and report["no_spear_emptied"] in (0.0, 1.0)


def test_prompts_for_other_data_are_refused(tmp_path, capsys):
    sim = tmp_path / "sim"
    assert main(["sim", "render", "--count", "1", "--seed", "3", "--out", str(sim), "--workers", "1"]) == 0
    p = tmp_path / "p.json"
    p.write_text(json.dumps({"images": {str(tmp_path / "elsewhere.png"): []}}))
    assert main(["train", "segmenter", "--data", str(sim / "yolo"), "--epochs", "1", "--out", str(tmp_path / "r"),
                 "--prompts", str(p)]) == 2
    assert "none of its images is in --data" in capsys.readouterr().err
