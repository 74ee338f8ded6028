"""`train from-model`: a training checkpoint rebuilt from an exported detector (train/from_onnx.py)
computes what the export computes, trains from there, and exports again (needs torch)."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")
pytest.importorskip("onnx", reason="the onnx package (dev extra) is not installed")

from tests.nets import trained_looking_batchnorms  # noqa: E402
from ys3am_edge.errors import UserError  # noqa: E402
from ys3am_edge.train.detector import TrainConfig  # noqa: E402
from ys3am_edge.train.export import FIT, export_onnx, load_checkpoint, write_card  # noqa: E402
from ys3am_edge.train.from_onnx import checkpoint_from_model, module_path  # noqa: E402
from ys3am_edge.train.model import ExportHead, RepConv, build_detector  # noqa: E402


def test_module_paths_follow_the_exporter_scopes():
    assert module_path("/model/fuse/fuse.0/dw/fused/Conv") == "fuse.0.dw.fused"
    assert module_path("/model/backbone/_blocks.11/_expand_conv/Conv") == "backbone._blocks.11._expand_conv"
    assert module_path("/model/ca/conv/conv.0/Conv") == "ca.conv.0"
    assert module_path("/model/cls/Conv") == "cls"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A lite0 detector with trained-looking BatchNorms and RepConv branches, exported as the shipped
    one is (re-parameterized, input normalization folded, HardSwish as Add/Clip/Mul, free height)."""
    d = tmp_path_factory.mktemp("fm")
    torch.manual_seed(0)
    cfg = asdict(TrainConfig(size=64, arch="lite0", width=0.5))
    model = build_detector("lite0", 0.5, pretrained=False)
    trained_looking_batchnorms(model)
    model.eval()
    path = d / "det-fp32.onnx"
    export_onnx(model, 64, path, int8_friendly=True, height=FIT)
    write_card(path, precision="fp32", input_size=64, input_hw=[FIT, 64], classes=["asparagus_spear"],
               training={"config": cfg})
    rng = np.random.default_rng(0)
    images = []
    for k in range(6):
        img = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
        p = d / f"calib{k}.png"
        import cv2

        cv2.imwrite(str(p), img)
        images.append(p)
    return model, path, images, d


def test_the_rebuilt_checkpoint_computes_what_the_export_computes(exported):
    model, path, images, d = exported
    out = d / "rebuilt.pt"
    cfg = checkpoint_from_model(path, out, images)
    assert "rebuilt by train from-model" in cfg["init"] and cfg["width"] == 0.5
    rebuilt, _ = load_checkpoint(out)
    assert any(isinstance(m, RepConv) and m.main is not None for m in rebuilt.modules())  # the training form
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        want = ExportHead(model.eval())(x)
        got = ExportHead(rebuilt.eval())(x)
    assert torch.allclose(got, want, atol=1e-3, rtol=1e-3), float((got - want).abs().max())
    # the BatchNorms' running statistics are the convolutions' own: a training-mode pass on such
    # images stays near the export instead of re-normalising every channel
    import cv2

    from ys3am_edge.perception.postprocess import letterbox

    batch = torch.from_numpy(np.concatenate([letterbox(cv2.imread(str(p))[..., ::-1].copy(), 64)[0] for p in images]))
    with torch.no_grad():
        rebuilt.eval()
        eval_logits, eval_ltrb = rebuilt(batch)
        rebuilt.train()
        train_logits, train_ltrb = rebuilt(batch)
    change = float((train_ltrb - eval_ltrb).abs().mean() / eval_ltrb.abs().mean())
    assert change < 0.05, change  # BatchNorms left as "add the bias" (no statistics): 0.26


def test_an_int8_export_rebuilds_too_and_a_mismatched_one_is_refused(exported):
    from ys3am_edge.train.export import quantize_int8

    model, path, images, d = exported
    int8 = d / "det-int8.onnx"
    quantize_int8(path, int8, images, 64, height=FIT)
    card = json.loads(path.with_suffix(".json").read_text())
    write_card(int8, precision="int8", input_size=64, input_hw=[FIT, 64], classes=card["classes"],
               training=card["training"])
    checkpoint_from_model(int8, d / "r8.pt", images)
    rebuilt, _ = load_checkpoint(d / "r8.pt")
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        want = ExportHead(model.eval())(x)[:, 4]
        got = ExportHead(rebuilt.eval())(x)[:, 4]
    assert float((got - want).abs().max()) < 0.1  # the weights on the int8 grid
    wrong = dict(card["training"]["config"], width=1.0)  # another neck width: the convolutions do not fit
    with pytest.raises(UserError, match="has weights"):
        checkpoint_from_model(path, d / "bad.pt", images, config=wrong)


def test_a_lite0_segmenter_rebuilds_from_its_export_and_computes_the_same(tmp_path, capsys):
    """`train from-model` on an exported segmenter (its stem folded, BatchNorms folded): the rebuilt
    checkpoint loads as `train segmenter --init` takes it and computes the export's masks."""
    from ys3am_edge.cli import main
    from ys3am_edge.train.segmenter import SegConfig, build_segmenter, export_segmenter

    torch.manual_seed(0)
    cfg = asdict(SegConfig(arch="lite0", crop=32, channels=8, context=True))
    model = build_segmenter("lite0", 8, 5, pretrained=False)
    trained_looking_batchnorms(model)
    ck = tmp_path / "seg.pt"
    torch.save({"model": model.state_dict(), "config": cfg}, ck)
    onnx_path = export_segmenter(ck, tmp_path / "seg-fp32.onnx")
    write_card(onnx_path, precision="fp32", input_size=32, crop_margin=0.15, training_config=cfg)
    sim = tmp_path / "sim"
    assert main(["sim", "render", "--count", "2", "--seed", "5", "--out", str(sim), "--workers", "1"]) == 0
    out = tmp_path / "rebuilt.pt"
    assert main(["train", "from-model", "--model", str(onnx_path), "--calib", str(sim / "yolo"), "--out",
                 str(out), "--calib-images", "2"]) == 0
    assert "rebuilt by train from-model" in json.loads(capsys.readouterr().out.strip().splitlines()[-1])["init"]
    rebuilt = build_segmenter("lite0", 8, 5, pretrained=False)
    rebuilt.load_state_dict(torch.load(out, weights_only=False)["model"])
    x = torch.rand(3, 5, 32, 32)
    with torch.no_grad():
        want = torch.sigmoid(model.eval()(x))
        got = torch.sigmoid(rebuilt.eval()(x))
    assert torch.allclose(got, want, atol=1e-4), float((got - want).abs().max())
    # a card that does not fit the graph is refused
    write_card(onnx_path, precision="fp32", input_size=32, training_config=dict(cfg, channels=16))
    assert main(["train", "from-model", "--model", str(onnx_path), "--calib", str(sim / "yolo"), "--out",
                 str(tmp_path / "bad.pt")]) == 2


def test_a_missing_model_is_refused_with_its_name(tmp_path, capsys):
    from ys3am_edge.cli import main

    assert main(["train", "from-model", "--model", str(tmp_path / "gone.onnx"), "--calib", str(tmp_path),
                 "--out", str(tmp_path / "r.pt")]) == 2
    assert "gone.onnx: no such file" in capsys.readouterr().err
    assert not (tmp_path / "r.pt").exists()
