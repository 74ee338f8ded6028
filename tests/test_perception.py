"""ONNX Runtime wrappers on real ONNX files: model-card checks, layouts of external YOLO exports,
letterbox round trip, NMS."""

import json

import numpy as np
import pytest

from ys3am_edge.errors import UserError
from ys3am_edge.perception.detector import Detector
from ys3am_edge.perception.postprocess import decode, detect_layout, letterbox
from ys3am_edge.perception.session import open_session, sha256_of

onnx = pytest.importorskip("onnx", reason="the onnx package (dev extra) builds the test models")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402


def _constant_model(path, out: np.ndarray, size: int = 64, shape: list | None = None):
    """A real ONNX graph: input [1,3,size,size] (or `shape`, symbolic axes allowed) -> a fixed output
    (plus 0 x mean(input))."""
    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, shape or [1, 3, size, size])
    y = helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(out.shape))
    const = numpy_helper.from_array(out.astype(np.float32), "const")
    zero = numpy_helper.from_array(np.zeros((), np.float32), "zero")
    nodes = [helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0),
             helper.make_node("Mul", ["m", "zero"], ["z"]),
             helper.make_node("Add", ["const", "z"], ["output0"])]
    g = helper.make_graph(nodes, "const", [x], [y], initializer=[const, zero])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(m, str(path))
    path.with_suffix(".json").write_text(json.dumps({"sha256": sha256_of(path), "input_size": size}))
    return path


def _boxes_v8(n=50, classes=1):
    out = np.zeros((1, 4 + classes, n), np.float32)
    out[0, :4, 0] = [20, 30, 8, 40]  # cx, cy, w, h in letterbox pixels
    out[0, 4, 0] = 0.9
    out[0, :4, 1] = [21, 31, 8, 40]  # a duplicate: suppressed by NMS
    out[0, 4, 1] = 0.8
    out[0, :4, 2] = [50, 20, 6, 20]
    out[0, 4, 2] = 0.6
    out[0, 4, 3] = 0.1  # below the confidence threshold
    return out


def test_v8_and_v5_layouts_decode_the_same(tmp_path):
    v8 = _boxes_v8()
    assert detect_layout(v8) == "v8"
    rows = v8[0].T
    v5 = np.concatenate([rows[:, :4], np.ones((len(rows), 1), np.float32), rows[:, 4:]], axis=1)[None]
    assert detect_layout(v5) == "v5"
    for out in (v8, v5):
        boxes, scores, cls = decode(out, conf=0.25, iou=0.5)
        assert len(boxes) == 2 and np.allclose(scores, [0.9, 0.6])
        assert np.allclose(boxes[0], [16, 10, 24, 50])
    with pytest.raises(UserError):
        detect_layout(np.zeros((2, 3)))


def test_detector_runs_an_onnx_model_and_maps_boxes_back(tmp_path):
    model = _constant_model(tmp_path / "det.onnx", _boxes_v8())
    det = Detector.open(model, conf=0.25)
    rgb = np.zeros((48, 96, 3), np.uint8)  # letterboxed into 64x64: scale 2/3, pad_y 16
    out = det(rgb)
    assert len(out) == 2
    x0, y0, x1, y1 = out[0].box_xyxy
    assert np.allclose([x0, y0, x1, y1], [24, 0, 36, 48], atol=1e-6)  # clipped to the image


def test_an_export_with_free_height_and_width_runs_at_its_card_size(tmp_path):
    """An external export whose spatial axes are both free: warmed up and run at the card's
    input_size wide, each frame's height fitted (a 48 x 96 image: 32 rows at 64 wide)."""
    model = _constant_model(tmp_path / "free.onnx", _boxes_v8(), shape=["batch", 3, "height", "width"])
    det = Detector.open(model, conf=0.25)
    assert det.session.input_shape == (1, 3, 64, 64) and det.height is None
    assert det.input_shape_for((48, 96)) == (1, 3, 32, 64)
    assert len(det(np.zeros((48, 96, 3), np.uint8))) == 2


def test_letterbox_round_trip():
    rgb = np.zeros((480, 640, 3), np.uint8)
    x, lb = letterbox(rgb, 320)
    assert x.shape == (1, 3, 320, 320) and x.dtype == np.float32
    b = np.array([[lb.pad_x + 10 * lb.scale, lb.pad_y + 20 * lb.scale, lb.pad_x + 110 * lb.scale,
                   lb.pad_y + 220 * lb.scale]])
    assert np.allclose(lb.to_image(b), [[10, 20, 110, 220]])


def test_a_4_3_frame_in_a_320_by_256_canvas_keeps_the_square_canvas_scale():
    rgb = np.full((480, 640, 3), 200, np.uint8)
    x, lb = letterbox(rgb, 320, 256)
    sq, lb_sq = letterbox(rgb, 320)
    assert x.shape == (1, 3, 256, 320) and lb.scale == lb_sq.scale == 0.5 and (lb.pad_x, lb.pad_y) == (0, 8)
    assert np.array_equal(x[0, :, 8:248], sq[0, :, 40:280])  # the same pixels, less grey around them
    assert np.allclose(x[0, :, :8], 114 / 255) and np.allclose(x[0, :, 248:], 114 / 255)
    _, tall = letterbox(np.zeros((640, 640, 3), np.uint8), 320, 256)  # a square photo: the height decides
    assert tall.scale == 0.4 and (tall.pad_x, tall.pad_y) == (32, 0)


def test_model_card_problems_are_one_line(tmp_path):
    model = _constant_model(tmp_path / "det.onnx", _boxes_v8())
    open_session(model)  # fine
    with pytest.raises(UserError, match="no such file"):
        open_session(tmp_path / "missing.onnx")
    data = model.read_bytes()
    model.write_bytes(data[: len(data) // 2])
    with pytest.raises(UserError, match="does not match its card"):
        open_session(model)
    model.write_bytes(data)
    model.with_suffix(".json").unlink()
    with pytest.raises(UserError, match="model card"):
        open_session(model)
    open_session(model, require_card=False)
    with pytest.raises(UserError, match="not available"):
        open_session(model, provider="tensorrt", require_card=False)


def test_models_card_makes_an_external_export_loadable(tmp_path, capsys):
    """An external YOLOv5-layout export without a card: the runtime refuses it, `models card` writes
    one, then it loads and detects through the same Detector."""
    from ys3am_edge.cli import main

    v8 = _boxes_v8()
    rows = v8[0].T
    v5 = np.concatenate([rows[:, :4], np.ones((len(rows), 1), np.float32), rows[:, 4:]], axis=1)[None]
    model = _constant_model(tmp_path / "yolov5-export.onnx", v5)
    model.with_suffix(".json").unlink()
    with pytest.raises(UserError, match="card"):
        Detector.open(model)
    assert main(["models", "card", str(model), "--note", "YOLOv5 export from elsewhere"]) == 0
    card = json.loads(model.with_suffix(".json").read_text())
    assert card["sha256"] == sha256_of(model) and card["outputs"][0]["shape"] == ["1", "50", "6"]
    assert len(Detector.open(model, conf=0.25)(np.zeros((64, 64, 3), np.uint8))) == 2
    assert main(["models", "card", str(tmp_path / "missing.onnx")]) == 2


def test_models_card_keeps_an_existing_card(tmp_path):
    """A shipped card holds the operating threshold and the metrics: `models card` refuses to
    overwrite it, `--update` refreshes only the hash, size and date, `--force` replaces it."""
    from ys3am_edge.cli import main

    model = _constant_model(tmp_path / "det.onnx", _boxes_v8())
    path = model.with_suffix(".json")
    shipped = {"file": model.name, "sha256": "0" * 64, "bytes": 1, "operating_threshold": {"conf": 0.57},
               "metrics": {"real_valid": {"recall": 0.87}}}
    path.write_text(json.dumps(shipped))
    assert main(["models", "card", str(model)]) == 2
    assert json.loads(path.read_text()) == shipped
    assert main(["models", "card", str(model), "--update"]) == 0
    card = json.loads(path.read_text())
    assert card["sha256"] == sha256_of(model) and card["bytes"] == model.stat().st_size
    assert card["operating_threshold"] == {"conf": 0.57} and card["metrics"] == shipped["metrics"]
    assert len(Detector.open(model)(np.zeros((64, 64, 3), np.uint8))) == 2
    assert main(["models", "card", str(model), "--force"]) == 0
    assert "operating_threshold" not in json.loads(path.read_text())
    path.write_text("{not json")  # a damaged card: said so, left as it is, even with --update
    assert main(["models", "card", str(model), "--update"]) == 2
    assert path.read_text() == "{not json"
    assert main(["models", "card", str(model), "--force"]) == 0 and json.loads(path.read_text())["sha256"]


def test_context_channel_marks_the_other_boxes_only():
    """A five-channel segmenter sees its own box in channel 3 and the frame's other boxes in channel 4
    (the neighbours its mask must not bleed into); a box far away leaves channel 4 empty."""
    from ys3am_edge.perception.segmenter import crop_boxes

    rgb = np.zeros((100, 100, 3), np.uint8)
    boxes = np.array([[20, 10, 30, 90], [32, 10, 42, 90], [80, 0, 90, 5]], float)
    x, win = crop_boxes(rgb, boxes, 48, context=True)
    assert x.shape == (3, 5, 48, 48)
    assert x[0, 3].sum() > 0 and x[0, 4].sum() > 0  # spear 1 sees its touching neighbour
    right = x[0, 4, 24, :]
    assert right[-1] == 1 and right[24] == 0  # the neighbour lies right of the own box, not on it
    assert x[2, 4].sum() == 0  # nothing near the third box
    x4, _ = crop_boxes(rgb, boxes, 48)
    assert x4.shape == (3, 4, 48, 48) and np.array_equal(x4, x[:, :4])
