"""int8 models rewritten without retraining (ys3am_edge/train/qdq.py): 7-bit weights, whose sums ONNX
Runtime computes exactly on CPUs without VNNI too, and the float model an int8 one stands for.

Real ORT sessions on real quantized graphs: a tiny network quantized here by onnxruntime.quantization,
and the shipped models."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason="the onnx package (dev extra) is not installed")
import onnxruntime as ort  # noqa: E402
from onnx import TensorProto  # noqa: E402
from onnx import helper as oh  # noqa: E402
from onnx import numpy_helper as nh  # noqa: E402

from ys3am_edge.perception.session import int8_dot_product  # noqa: E402
from ys3am_edge.train.qdq import float_from_qdq, narrow_int8_weights, weight_bits  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "models"
CLI = [sys.executable, "-m", "ys3am_edge.cli"]


def _session(model, optimized: bool = True):
    opts = ort.SessionOptions()
    opts.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimized
                                     else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    data = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])


def _one_conv(weights: np.ndarray, out_scale: float) -> bytes:
    """x (uint8 grid, scale 1) -> 1x1 conv with these int8 weights (scale 1) -> uint8 output."""
    c_out = weights.shape[0]
    inits = [nh.from_array(np.array(1.0, np.float32), "xs"), nh.from_array(np.array(0, np.uint8), "xz"),
             nh.from_array(weights, "wq"), nh.from_array(np.ones(c_out, np.float32), "ws"),
             nh.from_array(np.zeros(c_out, np.int8), "wz"),
             nh.from_array(np.array(out_scale, np.float32), "ys"), nh.from_array(np.array(128, np.uint8), "yz")]
    nodes = [oh.make_node("QuantizeLinear", ["x", "xs", "xz"], ["xq"]),
             oh.make_node("DequantizeLinear", ["xq", "xs", "xz"], ["xd"]),
             oh.make_node("DequantizeLinear", ["wq", "ws", "wz"], ["wd"], axis=0),
             oh.make_node("Conv", ["xd", "wd"], ["y"]),
             oh.make_node("QuantizeLinear", ["y", "ys", "yz"], ["yq"]),
             oh.make_node("DequantizeLinear", ["yq", "ys", "yz"], ["out"])]
    x = oh.make_tensor_value_info("x", TensorProto.FLOAT, [1, weights.shape[1], 4, 4])
    g = oh.make_graph(nodes, "one_conv", [x], [oh.make_tensor_value_info("out", TensorProto.FLOAT, None)], inits)
    return oh.make_model(g, opset_imports=[oh.make_opsetid("", 17)]).SerializeToString()


def _worst_error_in_output_steps(weights: np.ndarray) -> float:
    x = np.random.default_rng(0).integers(200, 256, (1, weights.shape[1], 4, 4)).astype(np.float32)
    exact = np.einsum("oi,bihw->bohw", weights[:, :, 0, 0].astype(np.int64), x.astype(np.int64)).astype(np.float64)
    scale = float(np.abs(exact).max()) / 100.0  # no output clipping: only the sums are compared
    got = _session(_one_conv(weights, scale)).run(None, {"x": x})[0]
    return float(np.abs(got - exact).max() / scale)


def test_7_bit_weights_sum_exactly_on_this_cpu_and_8_bit_ones_only_with_vnni():
    """Large activations times the largest weights: every pair of products beyond 32767 saturates
    without VNNI. 7-bit weights stay exact on any CPU; 8-bit ones are off by many output steps on an
    AVX2-only x86 (the cause of docs/perception-field.md §23)."""
    rng = np.random.default_rng(1)
    w7 = rng.choice(np.array([-64, 63], np.int8), (8, 8, 1, 1))
    w8 = rng.choice(np.array([-128, 127], np.int8), (8, 8, 1, 1))
    assert _worst_error_in_output_steps(w7) <= 1.0  # at most a rounding step
    err8 = _worst_error_in_output_steps(w8)
    if int8_dot_product() == "avx2":
        assert err8 > 5.0
    elif int8_dot_product() == "vnni":
        assert err8 <= 1.0


@pytest.fixture(scope="module")
def tiny_int8(tmp_path_factory) -> tuple[Path, Path]:
    """A float conv net (3x3 conv, HardSwish as x * clip(x + 3, 0, 6) / 6, 1x1 conv) and its int8 QDQ
    copy with 8-bit weights, quantized by onnxruntime.quantization on random images."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    d = tmp_path_factory.mktemp("qdq")
    rng = np.random.default_rng(2)
    w1 = (rng.standard_normal((16, 3, 3, 3)) * 0.5).astype(np.float32)
    w1[3] = 0.0  # a dead channel with a bias: its bias must still fit int32 after narrowing
    b1 = (rng.standard_normal(16) * 0.2).astype(np.float32)
    w2 = (rng.standard_normal((4, 16, 1, 1)) * 0.3).astype(np.float32)
    b2 = (rng.standard_normal(4) * 0.1).astype(np.float32)
    inits = [nh.from_array(w1, "w1"), nh.from_array(b1, "b1"), nh.from_array(w2, "w2"), nh.from_array(b2, "b2"),
             nh.from_array(np.array(3.0, np.float32), "three"), nh.from_array(np.array(0.0, np.float32), "zero"),
             nh.from_array(np.array(6.0, np.float32), "six"), nh.from_array(np.array(1 / 6, np.float32), "sixth")]
    nodes = [oh.make_node("Conv", ["x", "w1", "b1"], ["c1"], pads=[1, 1, 1, 1]),
             oh.make_node("Add", ["c1", "three"], ["a"]), oh.make_node("Clip", ["a", "zero", "six"], ["cl"]),
             oh.make_node("Mul", ["c1", "cl"], ["m"]), oh.make_node("Mul", ["m", "sixth"], ["h"]),
             oh.make_node("Conv", ["h", "w2", "b2"], ["y"])]
    g = oh.make_graph(nodes, "tiny", [oh.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 16, 16])],
                      [oh.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, 16, 16])], inits)
    fp32, int8 = d / "tiny-fp32.onnx", d / "tiny-int8.onnx"
    onnx.save(oh.make_model(g, opset_imports=[oh.make_opsetid("", 17)]), str(fp32))

    class Reader:
        def __init__(self):
            # the test input among them: no activation beyond its calibrated range
            self.batches = iter([{"x": _x()}] + [{"x": rng.random((1, 3, 16, 16), np.float32)} for _ in range(8)])

        def get_next(self):
            return next(self.batches, None)

    quantize_static(str(fp32), str(int8), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax)
    return fp32, int8


def _x(seed: int = 3) -> np.ndarray:
    return np.random.default_rng(seed).random((1, 3, 16, 16), np.float32)


def test_narrowing_keeps_the_calibration_and_the_function(tiny_int8, tmp_path):
    fp32, int8 = tiny_int8
    assert weight_bits(int8) == 8
    out = tmp_path / "tiny-w7.onnx"
    assert narrow_int8_weights(int8, out, bits=7) == 2
    assert weight_bits(out) == 7
    src, new = onnx.load(str(int8)), onnx.load(str(out))
    s_init = {i.name: nh.to_array(i) for i in src.graph.initializer}
    n_init = {i.name: nh.to_array(i) for i in new.graph.initializer}
    producer = {o: n for n in new.graph.node for o in n.output}
    rewritten = {i for conv in new.graph.node if conv.op_type == "Conv" for k in (1, 2)
                 for i in producer[conv.input[k]].input[:2]}  # weights and biases with their scales
    assert rewritten and all(np.array_equal(a, n_init[name]) for name, a in s_init.items() if name not in rewritten)
    # each bias scale is still input scale x weight scale (the dead channel's bias kept)
    for conv in (n for n in new.graph.node if n.op_type == "Conv"):
        wdq, bdq, xdq = producer[conv.input[1]], producer[conv.input[2]], producer[conv.input[0]]
        x_scale = float(n_init[xdq.input[1]]) if xdq.input[1] in n_init else None
        if x_scale is not None:
            np.testing.assert_allclose(n_init[bdq.input[1]], x_scale * n_init[wdq.input[1]], rtol=1e-6)
    ref8 = _session(int8, optimized=False).run(None, {"x": _x()})[0]
    ref7 = _session(out, optimized=False).run(None, {"x": _x()})[0]
    full = _session(fp32).run(None, {"x": _x()})[0]
    span = float(np.abs(full).max())
    assert np.abs(ref7 - full).max() < 0.05 * span  # one weight bit fewer: a few per cent at worst
    assert np.abs(ref7 - ref8).max() < 0.05 * span
    # and optimized ORT (QLinearConv) computes the narrowed model as its float reference does
    got = _session(out).run(None, {"x": _x()})[0]
    assert np.abs(got - ref7).max() < 0.005 * span  # measured: equal on an AVX2-only CPU (8-bit there: 9 %)


def test_the_float_model_of_an_int8_one_computes_what_the_int8_one_approximates(tiny_int8, tmp_path):
    fp32, int8 = tiny_int8
    out = tmp_path / "tiny-deq.onnx"
    clips = float_from_qdq(int8, out)
    g = onnx.load(str(out)).graph
    assert clips > 0 and not any(n.op_type in ("QuantizeLinear", "DequantizeLinear") for n in g.node)
    assert sum(n.op_type == "Clip" for n in g.node) >= clips  # the ranges, where the quantizer folded a clip
    deq = _session(out).run(None, {"x": _x()})[0]
    full = _session(fp32).run(None, {"x": _x()})[0]
    ref8 = _session(int8, optimized=False).run(None, {"x": _x()})[0]
    span = float(np.abs(full).max())
    assert np.abs(deq - full).max() < 0.015 * span  # weights on the int8 grid: close to the original
    assert np.abs(deq - ref8).max() < 0.05 * span  # the int8 model is this one with rounded activations


def test_the_shipped_int8_models_have_7_bit_weights():
    """Re-exported or replaced with 8-bit weights, they would give other detections on CPUs without
    VNNI than those their figures come from."""
    for name in ("ys3am-lite0-320-int8", "ys3am-seg5-lite0-64-int8"):
        assert weight_bits(MODELS / f"{name}.onnx") == 7, name
        assert json.loads((MODELS / f"{name}.json").read_text())["weight_bits"] == 7, name


def test_models_requantize_and_dequantize_write_a_derived_card(tiny_int8, tmp_path):
    fp32, int8 = tiny_int8
    r = subprocess.run([*CLI, "models", "card", str(int8), "--note", "tiny test net"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    src_card = json.loads(int8.with_suffix(".json").read_text())
    out = tmp_path / "w7.onnx"
    r = subprocess.run([*CLI, "models", "requantize", str(int8), "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["weight_bits"] == 7 and card["derived_from"] == {"file": int8.name, "sha256": src_card["sha256"]}
    assert "weights narrowed to 7 bits" in card["precision"] and card["file"] == "w7.onnx"
    from ys3am_edge.perception.session import load_card

    assert load_card(out)["sha256"] == card["sha256"]  # the runtime accepts it
    deq = tmp_path / "deq.onnx"
    r = subprocess.run([*CLI, "models", "dequantize", str(int8), "--out", str(deq)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "weight_bits" not in json.loads(deq.with_suffix(".json").read_text())


@pytest.mark.parametrize("case", ["float_model", "no_card", "same_file"])
def test_models_requantize_refuses_what_it_cannot_rewrite_in_one_line(tiny_int8, tmp_path, case):
    fp32, int8 = tiny_int8
    if case == "float_model":
        src = tmp_path / "f.onnx"
        src.write_bytes(fp32.read_bytes())
        assert subprocess.run([*CLI, "models", "card", str(src)], capture_output=True).returncode == 0
        args, want = [str(src), "--out", str(tmp_path / "o.onnx")], "not an int8 QDQ model"
    elif case == "no_card":
        src = tmp_path / "n.onnx"
        src.write_bytes(int8.read_bytes())
        args, want = [str(src), "--out", str(tmp_path / "o.onnx")], "model card"
    else:
        src = tmp_path / "s.onnx"
        src.write_bytes(int8.read_bytes())
        assert subprocess.run([*CLI, "models", "card", str(src)], capture_output=True).returncode == 0
        args, want = [str(src), "--out", str(src)], "must not be the source"
    r = subprocess.run([*CLI, "models", "requantize", *args], capture_output=True, text=True)
    assert r.returncode == 2 and want in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not (tmp_path / "o.onnx").exists()
