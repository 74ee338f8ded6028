"""The detector's operating threshold: chosen on labelled images by `models threshold`, written into
the model card, and the default of models.confidence and harvest.min_confidence at run time."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from ys3am_edge.cli import main
from ys3am_edge.config import HarvestConfig, ModelsConfig, load_config, parse_config, render_toml
from ys3am_edge.errors import UserError
from ys3am_edge.eval.threshold import choose, parse_rule
from ys3am_edge.harvest.select import SelectionRules
from ys3am_edge.perception.operating import effective_thresholds
from ys3am_edge.perception.session import sha256_of
from ys3am_edge.runtime.perception import Perception

MODELS = Path(__file__).resolve().parents[1] / "models"
DET = MODELS / "ys3am-lite0-320-int8.onnx"
SEG = MODELS / "ys3am-seg5-lite0-64-int8.onnx"


# --- choosing -----------------------------------------------------------------------------------
def test_rules_pick_the_stated_point():
    # five labelled spears; detections by score, hit or not
    scores = np.array([0.95, 0.875, 0.75, 0.625, 0.5, 0.375, 0.25])
    hits = np.array([1, 1, 0, 1, 1, 0, 0], bool)
    # cumulative P/R: 1/.2, 1/.4, .67/.4, .75/.6, .8/.8, .67/.8, .57/.8 -> best F1 0.8 at 0.5
    assert choose(scores, hits, 5, *parse_rule("best-f1")) == 0.5
    assert choose(scores, hits, 5, *parse_rule("precision>=0.75")) == 0.5
    assert choose(scores, hits, 5, *parse_rule("precision>=1")) == 0.87  # 0.875 shortened, still above 0.75
    assert choose(scores, hits, 5, *parse_rule("recall>=0.6")) == 0.62
    with pytest.raises(UserError, match="recall 0.9"):
        choose(scores, hits, 5, *parse_rule("recall>=0.9"))
    with pytest.raises(UserError, match="--rule"):
        parse_rule("precision>=2")
    with pytest.raises(UserError, match="no labelled"):
        choose(scores, hits, 0, "best-f1", None)


def test_shortened_value_keeps_the_same_detections():
    scores = np.array([0.6213, 0.6205, 0.1])
    hits = np.array([1, 0, 0], bool)
    c = choose(scores, hits, 1, "best-f1", None)
    assert 0.6205 < c <= 0.6213  # 0.62 would also keep the false positive at 0.6205


# --- the command on a constant model ------------------------------------------------------------
onnx = pytest.importorskip("onnx", reason="the onnx package (dev extra) builds the test model")


def _constant_detector(path: Path, size: int = 64) -> Path:
    """A real ONNX graph giving fixed YOLOv8-layout boxes whatever the input (plus 0 x mean(input))."""
    from onnx import TensorProto, helper, numpy_helper

    out = np.zeros((1, 5, 16), np.float32)
    # cx, cy, w, h (letterbox pixels = image pixels for a 64 x 64 image), score
    out[0, :, 0] = [15, 20, 10, 20, 0.875]  # on label A
    out[0, :, 1] = [45, 20, 10, 20, 0.625]  # on label B
    out[0, :, 2] = [30, 52, 10, 10, 0.375]  # on nothing
    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, size, size])
    y = helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(out.shape))
    nodes = [helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0),
             helper.make_node("Mul", ["m", "zero"], ["z"]), helper.make_node("Add", ["const", "z"], ["output0"])]
    g = helper.make_graph(nodes, "const", [x], [y], initializer=[numpy_helper.from_array(out, "const"),
                                                                  numpy_helper.from_array(np.zeros((), np.float32),
                                                                                          "zero")])
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    path.with_suffix(".json").write_text(json.dumps({"file": path.name, "sha256": sha256_of(path),
                                                     "model": "constant test detector", "input_size": size,
                                                     "metrics": {"x": [1, 2]}}, indent=2) + "\n")
    return path


def _dataset(root: Path, n: int = 2) -> Path:
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"f{i}.png"), np.full((64, 64, 3), 100, np.uint8))
        lines = []
        for x0, y0, x1, y1 in ((10, 10, 20, 30), (40, 10, 50, 30)):  # labels A and B
            a, b, c, d = x0 / 64, y0 / 64, x1 / 64, y1 / 64
            lines.append(f"0 {a} {b} {c} {b} {c} {d} {a} {d}")
        (root / "labels" / f"f{i}.txt").write_text("\n".join(lines) + "\n")
    return root


def test_models_threshold_writes_the_card_and_eval_uses_it(tmp_path, capsys):
    model = _constant_detector(tmp_path / "const.onnx")
    data = _dataset(tmp_path / "ds")
    before = json.loads(model.with_suffix(".json").read_text())
    capsys.readouterr()
    assert main(["models", "threshold", "--model", str(model), "--data", str(data), "--json"]) == 0
    ot = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # per image: 0.875 TP, 0.625 TP, 0.375 FP -> best F1 (1.0) keeping the two hits
    assert ot["conf"] == 0.62 and ot["precision"] == 1.0 and ot["recall"] == 1.0 and ot["tp"] == 4
    assert ot["view_width"] == 64  # no view_width_px in the card: one pass at the model's width
    assert main(["models", "threshold", "--model", str(model), "--data", str(data), "--view-width", "128",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["view_width"] == 128
    assert "operating_threshold" not in json.loads(model.with_suffix(".json").read_text())  # no --write

    assert main(["models", "threshold", "--model", str(model), "--data", str(data), "--rule", "recall>=0.5",
                 "--write"]) == 0
    card = json.loads(model.with_suffix(".json").read_text())
    assert card["operating_threshold"]["conf"] == 0.87 and card["operating_threshold"]["recall"] == 0.5
    ot = card["operating_threshold"]
    assert "recall >= 0.5" in ot["rule"] and str(data) in ot["chosen_on"]
    assert {k: v for k, v in card.items() if k != "operating_threshold"} == before

    capsys.readouterr()
    assert main(["eval", "detect", "--data", str(data), "--model", str(model), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["conf"] == 0.87 and "operating_threshold" in res["conf_source"]
    assert (res["tp"], res["fp"], res["fn"]) == (2, 0, 2)
    assert main(["eval", "detect", "--data", str(data), "--model", str(model), "--conf", "0.3", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["conf"] == 0.3 and (res["tp"], res["fp"], res["fn"]) == (4, 2, 0)


def test_models_threshold_bad_input_is_one_line(tmp_path, capsys):
    model = _constant_detector(tmp_path / "const.onnx")
    data = _dataset(tmp_path / "ds")
    for argv, needle in ((["--rule", "precision>=7"], "--rule"), (["--rule", "precision>=1.0"], None)):
        capsys.readouterr()
        rc = main(["models", "threshold", "--model", str(model), "--data", str(data), *argv])
        err = [x for x in capsys.readouterr().err.strip().splitlines() if not x.startswith("eval detect ")]
        if needle:
            assert rc == 2 and len(err) == 1 and needle in err[0]
        else:
            assert rc == 0  # precision 1.0 is reached (at 0.62)
    model.with_suffix(".json").unlink()
    assert main(["models", "threshold", "--model", str(model), "--data", str(data), "--write"]) == 2
    assert "model card" in capsys.readouterr().err


# --- the runtime ------------------------------------------------------------------------------
@pytest.fixture()
def carded(tmp_path):
    """The shipped int8 detector with a card that carries operating_threshold 0.37."""
    m = tmp_path / DET.name
    shutil.copy(DET, m)
    card = json.loads(DET.with_suffix(".json").read_text())
    card["operating_threshold"] = {"conf": 0.37, "rule": "best F1 at IoU 0.5", "chosen_on": "test"}
    m.with_suffix(".json").write_text(json.dumps(card, indent=2))
    return m


def test_config_leaves_the_confidences_unset_unless_given():
    cfg = parse_config({})
    assert cfg.models.confidence is None and cfg.harvest.min_confidence is None
    cfg = parse_config({"models": {"confidence": 0.6}, "harvest": {"min_confidence": 0.0}})
    assert cfg.models.confidence == 0.6 and cfg.harvest.min_confidence == 0.0
    with pytest.raises(UserError, match="models.confidence"):
        parse_config({"models": {"confidence": 1.5}})


def test_card_threshold_is_the_default_and_the_config_wins(carded, tmp_path):
    p = Perception.from_config(ModelsConfig(detector=str(carded), segmenter=str(SEG)))
    assert p.detector.conf == 0.37 and "operating_threshold" in p.confidence_source
    assert SelectionRules.from_config(HarvestConfig(), p.card).min_confidence == 0.37

    p = Perception.from_config(ModelsConfig(detector=str(carded), segmenter=str(SEG), confidence=0.6))
    assert p.detector.conf == 0.6 and p.confidence_source == "config"
    assert SelectionRules.from_config(HarvestConfig(min_confidence=0.5), p.card).min_confidence == 0.5

    # the shipped card carries its operating threshold
    shipped = json.loads(DET.with_suffix(".json").read_text())["operating_threshold"]["conf"]
    p = Perception.from_config(ModelsConfig(detector=str(DET), segmenter=str(SEG)))
    assert p.detector.conf == shipped and "operating_threshold" in p.confidence_source

    # a card without one: the built-in fallbacks
    bare = tmp_path / "bare" / DET.name
    bare.parent.mkdir()
    bare.write_bytes(DET.read_bytes())
    card = json.loads(DET.with_suffix(".json").read_text())
    del card["operating_threshold"]
    bare.with_suffix(".json").write_text(json.dumps(card))
    p = Perception.from_config(ModelsConfig(detector=str(bare), segmenter=str(SEG)))
    assert p.detector.conf == 0.3 and "built-in" in p.confidence_source
    assert SelectionRules.from_config(HarvestConfig(), p.card).min_confidence == 0.4
    assert SelectionRules.from_config(HarvestConfig()).min_confidence == 0.4


def test_a_bad_card_threshold_is_one_line(carded):
    card = json.loads(carded.with_suffix(".json").read_text())
    card["operating_threshold"]["conf"] = "0.37"
    carded.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(UserError, match="operating_threshold.conf"):
        Perception.from_config(ModelsConfig(detector=str(carded), segmenter=str(SEG)))
    # set in the config, the card's value is not needed
    assert Perception.from_config(ModelsConfig(detector=str(carded), segmenter=str(SEG),
                                               confidence=0.5)).detector.conf == 0.5


def test_config_show_says_where_the_value_comes_from(carded, tmp_path, capsys):
    f = tmp_path / "c.toml"
    f.write_text(f'[models]\ndetector = "{carded}"\n[harvest]\nmin_confidence = 0.55\n')
    capsys.readouterr()
    assert main(["config", "show", str(f)]) == 0
    out = capsys.readouterr().out
    assert "# confidence is not set: 0.37 from the detector model card" in out
    assert "min_confidence = 0.55\n# (set here" in out
    assert load_config(f).models.confidence is None  # show does not pin the value into the config
    eff = effective_thresholds(load_config(f).models, load_config(f).harvest,
                               json.loads(carded.with_suffix(".json").read_text()))
    assert eff["models.confidence"]["value"] == 0.37 and eff["harvest.min_confidence"] == {"value": 0.55,
                                                                                          "source": "config"}
    shown = tmp_path / "shown.toml"
    shown.write_text(render_toml(load_config(f), comments=False))
    assert load_config(shown) == load_config(f)
