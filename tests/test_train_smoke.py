"""Train -> export -> int8 -> runtime -> eval, a few steps on a tiny generated set (needs torch:
`.ci/run` installs it)."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")

from ys3am_edge.cli import main  # noqa: E402
from ys3am_edge.train.model import ExportHead, RepConv, YS3AMLite  # noqa: E402


@pytest.mark.parametrize("act", ["hardswish", "relu6"])
def test_reparameterized_model_computes_the_same(act):
    torch.manual_seed(0)
    m = YS3AMLite(width=0.5, act=act)
    assert any(isinstance(mod, torch.nn.ReLU6 if act == "relu6" else torch.nn.Hardswish) for mod in m.modules())
    for mod in m.modules():  # non-trivial BN statistics, so folding is really exercised
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.2, 0.2)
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
    seg_run = tmp_path / "segrun"
    assert main(["train", "segmenter", "--data", str(sim / "yolo"), "--epochs", "1", "--out", str(seg_run),
                 "--batch", "8", "--max-steps", "2"]) == 0
    assert main(["export", "segmenter", "--checkpoint", str(seg_run / "best.pt"), "--out",
                 str(tmp_path / "models" / "tinyseg"), "--calib", str(sim / "yolo"), "--calib-crops", "8"]) == 0
    capsys.readouterr()
    assert main(["eval", "detect", "--data", str(sim / "yolo"), "--model", str(tmp_path / "models" / "tiny-int8.onnx"),
                 "--segmenter", str(tmp_path / "models" / "tinyseg-int8.onnx"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["images"] == 6 and res["instances"] > 0
    assert {"precision", "recall", "f1", "map50", "map20", "per_conf"} <= set(res)
    assert np.isfinite(res["map50"]) and "mask_miou" in res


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
